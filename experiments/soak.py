"""Soak: many consecutive MPC steps with one Runner; resident memory, recompilations and log completeness.

    python -m experiments.soak --ckpt CKPT_DIR --steps 2000 --out experiments/results/soak_cpu.json

An MPC step is one iteration of the closed loop: render, encode, plan, execute ``--execute`` env actions. Episodes
(``--episode-steps`` env steps each) run back to back until ``--steps`` MPC steps have run. Reported: RSS after the
first episode (warm-up: compilation, first allocations) and at the end (from /proc/self/status), the compiled-program
count of the MPC step (1 means no recompilation), per-step wall time, and whether every episode's MCAP log reads
back whole with as many steps as were executed.
"""
from __future__ import annotations

import argparse
import tempfile
import time

import jax
import numpy as np

import envs
from experiments.common import provenance, write_json
from jvf import logs, mpc


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def _compiled(runner) -> dict[str, int]:
    """Programs compiled so far by the runner's jitted reset and MPC step."""
    return {"reset": runner._reset._cache_size(), "mpc_step": runner._step._cache_size()}


def soak(ckpt: str, env_name: str = "drawer", *, steps: int, K: int = 4, execute: int = 2,
         episode_steps: int | None = None, log_dir: str | None = None, runner=None, verbose: bool = True) -> dict:
    """Run ``steps`` MPC steps, episode after episode, on one Runner (built here unless given). -> the report."""
    if runner is None:
        agent = mpc.load_agent(ckpt, "select", K=K)
        env = envs.make(env_name) if episode_steps is None else envs.make(env_name, episode_steps=episode_steps)
        runner = mpc.Runner(env, agent, mpc.MPCConfig(execute=execute, image_size=agent.encoder.cfg.image_size))
    execute = runner.cfg.execute
    rng = np.random.default_rng(0)

    def embed(texts):  # random unit vectors: the soak measures the machinery, not the language grounding
        v = rng.standard_normal((len(texts), 384)).astype(np.float32)
        return v / np.linalg.norm(v, axis=1, keepdims=True)

    log_dir = log_dir or tempfile.mkdtemp(prefix="jvf-soak-")
    mpc_steps = env_steps = episodes = 0
    rss, step_s = [], []
    complete = True
    t_start = time.perf_counter()
    while mpc_steps < steps:
        res = runner.run(jax.random.key(episodes), 1, text_embed=embed)
        n = int(res["steps"][0])
        path = mpc.write_episode_logs(res, log_dir, env_name=env_name, split="train", planner="select",
                                      execute=execute, image_size=runner.cfg.image_size, start_index=episodes)[0]
        ep = logs.read_log(path)
        complete &= ep.error is None and ep.num_steps == n + 1 and bool(np.isfinite(ep.actions()).all())
        mpc_steps += len(res["records"])
        env_steps += n
        if episodes:  # the first episode includes compilation
            step_s.extend(res["iteration_seconds"])
        else:
            compiled_after_first = _compiled(runner)
        episodes += 1
        rss.append(rss_mb())
        if verbose:
            print(f"[soak] {mpc_steps}/{steps} MPC steps, {env_steps} env steps, {episodes} episodes, "
                  f"RSS {rss[-1]:.0f} MB", flush=True)
    warm = rss[0]
    return {"mpc_steps": mpc_steps, "env_steps": env_steps, "episodes": episodes,
            "rss_mb_after_warmup": warm, "rss_mb_end": rss[-1], "rss_mb_max": max(rss),
            "rss_growth": max(rss) / warm - 1.0, "mpc_programs_compiled": runner._step._cache_size(),
            "compiled_after_first_episode": compiled_after_first, "compiled_at_end": _compiled(runner),
            "recompilations_after_first_episode": sum(_compiled(runner).values())
            - sum(compiled_after_first.values()),
            "logs_complete": bool(complete), "log_dir": log_dir, "K": int(getattr(runner.agent.planner_cfg, "K", K)),
            "planner": runner.agent.name, "execute": execute, "seconds": time.perf_counter() - t_start,
            "mpc_step_ms_median_after_warmup": float(np.median(step_s) * 1e3) if step_s else None}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.soak", description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt", required=True)
    ap.add_argument("--env", default="drawer")
    ap.add_argument("--steps", type=int, default=2000, help="MPC steps (plan + execute) to run")
    ap.add_argument("--K", type=int, default=4)
    ap.add_argument("--execute", type=int, default=2)
    ap.add_argument("--episode-steps", type=int, default=None, help="env steps per episode (default: the task's)")
    ap.add_argument("--log-dir", default=None, help="where the episode logs go (default: a new temp dir)")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    result = soak(args.ckpt, args.env, steps=args.steps, K=args.K, execute=args.execute,
                  episode_steps=args.episode_steps, log_dir=args.log_dir)
    write_json(args.out, {"provenance": provenance(), **result})
    return 0


if __name__ == "__main__":
    import jvf

    jvf.enable_compilation_cache()
    raise SystemExit(main())
