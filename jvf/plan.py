"""``python -m jvf.plan --env drawer``: closed-loop language-conditioned planning with the shipped checkpoints.

Each episode: reset the MJX scene, then repeat { render the camera, encode it with the frozen encoder, propose K
action chunks with the flow prior, imagine each with the world model, score the futures with the language-conditioned
value, run the first ``--h`` actions of the best chunk } until the instruction is met or time runs out. Every episode
is logged to MCAP (camera, state, action, plan info, success), which ``python -m jvf.replay`` reads.

Without ``--instruction`` the episode's own sampled instruction is used, phrased with a held-out paraphrase. With
``--instruction TEXT``, the value function is conditioned on TEXT, and success is judged against the scene instruction
TEXT is closest to (MiniLM cosine over the episode's 16 scene instructions); both are printed.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

# jvf.mpc.PLANNERS, kept here so --help needs no jax import
PLANNERS = ("select", "guided", "cem", "cem-image", "cem-lang", "bc")
GUIDE_SCORES = ("logit", "log_prob")  # jvf.planners.guided.GUIDE_SCORES, kept here so --help needs no jax import
EXIT_USAGE, EXIT_MISSING = 2, 2
CHECKPOINT_ROOT = Path(__file__).resolve().parent.parent / "checkpoints"


class PlanError(Exception):
    """Bad input or a missing artefact; the message says what to do."""


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m jvf.plan", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="drawer", help="drawer | pick | place | stack")
    ap.add_argument("--instruction", default=None, help="any text (default: the episode's own instruction)")
    ap.add_argument("--planner", default="select", help="|".join(PLANNERS))
    ap.add_argument("--episodes", type=int, default=1)
    ap.add_argument("--split", default="train", help="scene split")
    ap.add_argument("--language-split", default="heldout_paraphrase", help="train | heldout_paraphrase")
    ap.add_argument("--K", type=int, default=None, help="candidates per plan (default 64 on GPU, 16 on CPU)")
    ap.add_argument("--h", type=int, default=2, help="actions of each chunk executed before re-planning")
    ap.add_argument("--guidance", type=float, default=None,
                    help="guided planner's alpha scale in raw action units (default jvf.mpc.GUIDE_ALPHA, with "
                         "jvf.mpc.GUIDE_SCHEDULE's ramp over the flow)")
    ap.add_argument("--guide-score", default=None, choices=GUIDE_SCORES,
                    help="guided planner: guide with the value logit or with log sigmoid(logit), the "
                         "log-probability of success (default jvf.mpc.GUIDE_SCORE)")
    ap.add_argument("--max-steps", type=int, default=None,
                    help="end each episode after this many env steps, rounded up to whole re-plans (default: the env's "
                         "episode length)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--checkpoints", default=None, help="folder holding <env>/ (default: the shipped checkpoints/)")
    ap.add_argument("--log", default=None,
                    help="MCAP log path for one episode, or a folder for several (default: runs/plan-<env>-<seed>/)")
    ap.add_argument("--video", default=None, help="also export episode 0's camera stream (.gif or .mp4)")
    ap.add_argument("--force", action="store_true", help="overwrite existing logs / video")
    return ap


def validate(args) -> None:
    import envs
    from envs import splits

    if args.env not in envs.ENV_NAMES:
        raise PlanError(f"unknown env {args.env!r}; known envs: {', '.join(envs.ENV_NAMES)}")
    if args.planner not in PLANNERS:
        raise PlanError(f"unknown planner {args.planner!r}; known planners: {', '.join(PLANNERS)}")
    if args.split not in splits.SPLITS:
        raise PlanError(f"unknown split {args.split!r}; known splits: {', '.join(splits.SPLITS)}")
    if args.language_split not in ("train", "heldout_paraphrase"):
        raise PlanError(f"unknown --language-split {args.language_split!r}; use train or heldout_paraphrase")
    for name, lo in (("episodes", 1), ("K", 1), ("h", 1), ("max_steps", 1)):
        v = getattr(args, name)
        if v is not None and v < lo:
            raise PlanError(f"--{name.replace('_', '-')} must be >= {lo}, got {v}")
    if args.instruction is not None:
        from jvf.language import InstructionError, validate_instruction

        try:
            args.instruction = validate_instruction(args.instruction)
        except InstructionError as e:
            raise PlanError(f"bad --instruction: {e}") from None
    for what, path in (("log", args.log), ("video", args.video)):
        if path is not None and os.path.isfile(path) and not args.force:
            raise PlanError(f"{what} {path} already exists; pass --force to overwrite it")
    if args.video is not None and not args.video.endswith((".gif", ".mp4")):
        raise PlanError(f"--video must end in .gif or .mp4, got {args.video!r}")


def find_checkpoints(args) -> Path:
    root = Path(args.checkpoints) if args.checkpoints else CHECKPOINT_ROOT
    d = root / args.env
    if not (d / "manifest.json").is_file():
        raise PlanError(
            f"no checkpoints for env {args.env!r} in {d} (expected manifest.json and the encoder, world_model, "
            f"prior and value checkpoints that `make train-all ENV={args.env}` writes)")
    return d


def _log_paths(args, episodes: int) -> list[Path]:
    from jvf import logs

    if args.log is not None and episodes == 1 and args.log.endswith(".mcap"):
        return [Path(args.log)]
    root = Path(args.log) if args.log else Path("runs") / f"plan-{args.env}-seed{args.seed}"
    paths = [logs.episode_path(root, source="plan", env=args.env, split=args.split, index=e) for e in range(episodes)]
    existing = [p for p in paths if p.exists()]
    if existing and not args.force:
        raise PlanError(f"log {existing[0]} already exists; pass --force to overwrite it, or choose --log / --seed")
    return paths


def _match_spec(instruction: str, scene_texts: list[str], embed) -> int:
    import numpy as np

    v = embed([instruction] + scene_texts)
    return int(np.argmax(v[1:] @ v[0]))


def run_cli(args) -> int:
    import jax
    import numpy as np

    import envs
    from envs.tasks import ALL_SPECS
    from jvf import checkpoint, language, mpc

    ckpt = find_checkpoints(args)
    K = args.K or (64 if jax.default_backend() == "gpu" else 16)
    paths = _log_paths(args, args.episodes)
    print(f"[jvf] loading checkpoints from {ckpt} (planner {args.planner}, K={K}, h={args.h}, "
          f"device {jax.devices()[0]})", flush=True)
    try:
        kw = {}
        if args.planner == "guided":
            kw = {k: v for k, v in (("guidance", args.guidance), ("guide_score", args.guide_score)) if v is not None}
        agent = mpc.load_agent(ckpt, args.planner, K=K, **kw)
    except (checkpoint.CheckpointError, mpc.AgentError) as e:
        raise PlanError(f"checkpoint problem in {ckpt}: {e}") from None
    if args.h > agent.H:
        raise PlanError(f"--h ({args.h}) cannot exceed the checkpoints' chunk horizon H={agent.H}")
    env = envs.make(args.env, args.split)
    print(f"[jvf] camera {agent.camera!r} (the camera the checkpoints were trained on)", flush=True)
    runner = mpc.Runner(env, agent, mpc.MPCConfig(execute=args.h, image_size=agent.encoder.cfg.image_size))
    key = jax.random.key(args.seed)
    texts = specs = None
    if args.instruction is not None:
        # Judge success against the scene instruction the text means (nearest of the 16, phrased with template 0).
        st = jax.device_get(runner.reset(jax.random.split(key, 3)[0], args.episodes).info)
        texts, specs = [], []
        for e in range(args.episodes):
            scene = [mpc.instruction_text(sp, st["scene"]["block_color"][e], st["scene"]["bowl_color"][e], 0, "train")
                     for sp in ALL_SPECS]
            j = _match_spec(args.instruction, scene, language.embed)
            print(f"[jvf] episode {e}: instruction {args.instruction!r} is judged as scene instruction "
                  f"{scene[j]!r}", flush=True)
            texts.append(args.instruction)
            specs.append(ALL_SPECS[j])
    T = env.episode_steps
    if args.max_steps is not None:
        T = min(T, args.max_steps)
        print(f"[jvf] --max-steps: each episode ends after {-(-T // args.h) * args.h} steps at most (a whole number "
              f"of re-plans of {args.h} actions)", flush=True)
    print(f"[jvf] compiling the MPC program (render + encode + plan + {args.h} env steps, vmapped over "
          f"{args.episodes} episode(s)); on a CPU this takes a few minutes the first time, then it is cached", flush=True)
    t_start = time.perf_counter()

    what = "chosen score (-L1 to the goal latent)" if runner.image_goal else "chosen value"

    def on_step(i, rec, dt):
        t = i * args.h
        msg = f"  t={t:3d}/{T}  {dt * 1e3:7.0f} ms  {what} {float(np.max(rec['scores'][0])):+.3f}"
        if i == 0:
            msg += "  (includes compilation)"
        print(msg, flush=True)

    res = runner.run(key, args.episodes, language_split=args.language_split, texts=texts, specs=specs,
                     on_step=on_step, max_replans=-(-T // args.h))  # T: the env's length or --max-steps
    for e in range(args.episodes):
        if "goal" in res and res["goal"].get("source") == "language":  # B2
            print(f"[jvf] episode {e}: goal latent aligned from the instruction and the reset frame (jvf.align)",
                  flush=True)
        elif "goal" in res:  # B1 plans to a goal image, not to the text
            g = res["goal"]
            print(f"[jvf] episode {e}: goal image from the scripted expert, which "
                  f"{'reached the instruction' if g['reached'][e] else 'did NOT reach the instruction'} in "
                  f"{int(g['steps'][e])} steps", flush=True)
        print(f"[jvf] episode {e}: {'SUCCESS' if res['success'][e] else 'failure'} after {int(res['steps'][e])} steps"
              f"  instruction: {res['texts'][e]!r}", flush=True)
    for p in paths:
        p.parent.mkdir(parents=True, exist_ok=True)
    written = mpc.write_episode_logs(res, paths[0].parent, env_name=args.env, split=args.split, planner=args.planner,
                                     execute=args.h, image_size=runner.cfg.image_size, force=args.force, paths=paths)
    print(f"[jvf] wrote {len(written)} MCAP log(s): {written[0]}{' ...' if len(written) > 1 else ''}"
          f"  (replay: python -m jvf.replay {written[0]})", flush=True)
    if args.video:
        import imageio.v2 as imageio

        frames = [r["frames"][0] for r in res["records"] if not r["done_before"][0]]
        tmp = args.video + ".tmp" + os.path.splitext(args.video)[1]
        imageio.mimsave(tmp, frames, duration=0.1 * args.h) if args.video.endswith(".gif") else \
            imageio.mimsave(tmp, frames, fps=max(1, int(round(10 / args.h))))
        os.replace(tmp, args.video)
        print(f"[jvf] wrote {args.video} ({len(frames)} frames)", flush=True)
    k = int(np.sum(res["success"]))
    print(f"[jvf] success {k}/{args.episodes}; {time.perf_counter() - t_start:.1f} s", flush=True)
    return 0


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    try:
        validate(args)
        find_checkpoints(args)
        return run_cli(args)
    except PlanError as e:
        print(f"jvf.plan: error: {e}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    import jvf

    jvf.enable_compilation_cache()
    sys.exit(main())
