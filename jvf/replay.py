"""Replay an episode log: ``python -m jvf.replay FILE.mcap [--video OUT.gif|OUT.mp4] [--frame N] [--resim]``.

Prints an episode summary (env, split, instruction, steps, success, return, topics with message counts), and
optionally:

* ``--video OUT.gif`` / ``OUT.mp4`` exports the camera stream at 1/dt frames per second. GIF needs only imageio and
  pillow; MP4 needs the ``imageio-ffmpeg`` package (without it the command says so and exits 1).
* ``--frame N`` saves camera frame N (0-based) as a PNG (``--frame-out``, default ``<log stem>_frame<N>.png``).
* ``--resim`` re-executes the logged actions in MJX from the logged reset key and reports the maximum deviation of
  the re-simulated s_t from the logged one (euler angles compared modulo 2 pi). Exit code 3 when it exceeds
  ``--tol``.

Exit codes: 0 success; 1 a request cannot be met (frame out of range, no camera frames, unsupported video format,
missing imageio-ffmpeg, resim impossible); 2 the file is missing, not an MCAP file, or truncated / damaged (the
summary of what was recovered is still printed, then one paragraph saying where the file breaks; ``--allow-partial``
runs the exports on the recovered part anyway); 3 resim deviation above ``--tol``.

Library use: :func:`summary` (a dict), :func:`format_summary`, :func:`export_video`, :func:`save_frame`,
:func:`resim` (takes ``make_env`` so tests can inject a small fake env with the envs API), :func:`main`.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from jvf.logs import DEFAULT_DT, EpisodeLog, LogError, read_log

EXIT_OK, EXIT_REQUEST, EXIT_FILE, EXIT_RESIM = 0, 1, 2, 3


class ReplayError(Exception):
    """A replay request cannot be met; the message says why and what to do."""


# ----------------------------------------------------------------------------------------------------------------
# Summary
# ----------------------------------------------------------------------------------------------------------------


def summary(log: EpisodeLog) -> dict[str, Any]:
    """The facts the CLI prints, as a dict."""
    info = log.info or {}
    ret = None
    for topic in ("/state", "/success"):
        for m in log.topic(topic):
            if "reward" in m.data:
                ret = (ret or 0.0) + float(m.data["reward"])
    plans = log.topic("/plan")
    latencies = [float(m.data["latency_ms"]) for m in plans if "latency_ms" in m.data]
    return {
        "path": log.path,
        "env": info.get("env"),
        "split": info.get("split"),
        "source": info.get("source"),
        "reset_key": info.get("reset_key"),
        "dt": info.get("dt"),
        "git_rev": info.get("git_rev"),
        "instruction": (log.instruction or {}).get("text"),
        "steps": log.num_steps,
        "frames": len(log.topic("/camera/image")),
        "success": log.success,
        "return": ret,
        "planner": plans[0].data.get("planner") if plans else None,
        "mean_latency_ms": float(np.mean(latencies)) if latencies else None,
        "warnings": [m.data.get("message") for m in log.topic("/warning")],
        "goal_image": bool(log.topic("/goal/image")),
        "goal_reached": info.get("goal_reached"),  # B1: the scripted expert reached the instruction in the goal image
        "diverged": any(bool(m.data.get("diverged")) for m in log.topic("/state")),
        "topics": log.topic_counts(),
        "schemas": {t: c.schema_name for t, c in log.channels.items()},
        "complete": log.complete,
        "error": log.error,
    }


def format_summary(s: dict[str, Any]) -> str:
    def show(v: Any) -> str:
        return "n/a" if v is None else str(v)

    dt = s["dt"]
    sim = f", {s['steps'] * dt:.2f} s simulated" if dt else ""
    lines = [
        f"episode log:  {s['path']}",
        f"env:          {show(s['env'])}   split: {show(s['split'])}   source: {show(s['source'])}",
        f"reset key:    {show(s['reset_key'])}   dt: {show(dt)} s   git: {show(s['git_rev'])}",
        f"instruction:  {repr(s['instruction']) if s['instruction'] is not None else 'n/a'}",
        f"steps:        {s['steps']} ({s['frames']} camera frames{sim})",
        f"success:      {show(s['success'])}",
        f"return:       {'n/a (no reward field logged)' if s['return'] is None else format(s['return'], '.6g')}",
    ]
    if s["planner"] is not None:
        lat = "n/a" if s["mean_latency_ms"] is None else f"{s['mean_latency_ms']:.1f} ms"
        lines.append(f"planner:      {s['planner']} (mean latency {lat})")
    if s.get("goal_image"):
        reached = {True: "reached", False: "did NOT reach", None: "n/a"}[s.get("goal_reached")]
        lines.append(f"goal image:   yes, on /goal/image (the scripted expert {reached} the instruction in it)")
    if s["diverged"]:
        lines.append("diverged:     yes (a State message has diverged=true)")
    if s["warnings"]:
        lines.append(f"warnings:     {len(s['warnings'])} (first: {s['warnings'][0]!r})")
    lines.append("topics:")
    width = max((len(t) for t in s["topics"]), default=0)
    for topic, count in s["topics"].items():
        lines.append(f"  {topic:<{width}}  {count:>6}  {s['schemas'].get(topic, '')}")
    lines.append(f"status:       {'complete' if s['complete'] else 'INCOMPLETE (see below)'}")
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------------------------
# Frames and video
# ----------------------------------------------------------------------------------------------------------------


def _frames(log: EpisodeLog) -> np.ndarray:
    frames = log.images()  # [N, H, W, 3] uint8
    if len(frames) == 0:
        raise ReplayError(f"{log.path!r} has no camera frames on /camera/image")
    return frames


def save_frame(log: EpisodeLog, index: int, out: str | Path) -> Path:
    """Saves camera frame ``index`` (0-based) as a PNG."""
    from PIL import Image

    frames = _frames(log)
    n = len(frames)
    if not 0 <= index < n:
        raise ReplayError(f"frame {index} is out of range: {log.path!r} has {n} camera frames (valid: 0..{n - 1})")
    out = Path(out)
    Image.fromarray(frames[index]).save(out, format="PNG")
    return out


def save_goal_image(log: EpisodeLog, out: str | Path) -> Path:
    """Saves the goal image of an image-goal (B1, cem-image) episode as a PNG."""
    from PIL import Image

    goal = log.goal_image()
    if goal is None:
        raise ReplayError(f"{log.path!r} has no goal image on /goal/image (only cem-image episodes have one)")
    out = Path(out)
    Image.fromarray(goal).save(out, format="PNG")
    return out


def export_video(log: EpisodeLog, out: str | Path) -> Path:
    """Writes the camera stream to ``out`` (.gif or .mp4) at 1/dt frames per second."""
    out = Path(out)
    ext = out.suffix.lower()
    dt = float((log.info or {}).get("dt") or DEFAULT_DT)
    if ext not in (".gif", ".mp4"):
        raise ReplayError(f"cannot write video {str(out)!r}: use a .gif or .mp4 file name")
    if ext == ".mp4" and importlib.util.find_spec("imageio_ffmpeg") is None:
        raise ReplayError(
            f"cannot write {str(out)!r}: MP4 export needs the 'imageio-ffmpeg' package, which is not installed. "
            f"Export a .gif instead (works with imageio + pillow), or install imageio-ffmpeg."
        )
    frames = _frames(log)
    import imageio.v3 as iio

    if ext == ".gif":
        iio.imwrite(out, frames, extension=".gif", duration=int(round(dt * 1000)), loop=0)
    else:
        iio.imwrite(out, frames, extension=".mp4", plugin="FFMPEG", fps=1.0 / dt, macro_block_size=1)
    return out


# ----------------------------------------------------------------------------------------------------------------
# Re-simulation
# ----------------------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ResimResult:
    max_deviation: float  # max over compared steps and the 7 dims of |s_resim - s_logged| (euler wrapped)
    per_dim: np.ndarray  # [7] max deviation per dim
    worst_step: int  # the t of the largest deviation
    steps_compared: int  # states compared (reset state included)
    resim_states: np.ndarray  # [steps_compared, 7] re-simulated s_t
    logged_states: np.ndarray  # [steps_compared, 7]


def _deviation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = np.abs(a.astype(np.float64) - b.astype(np.float64))
    ang = d[..., 3:6]
    d[..., 3:6] = np.minimum(ang % (2 * np.pi), (-ang) % (2 * np.pi))  # euler angles: distance on the circle
    return d


def _default_make_env(name: str, split: str):
    try:
        import envs
    except ImportError as e:
        raise ReplayError(f"--resim needs the 'envs' package, which cannot be imported ({e})") from e
    if not hasattr(envs, "make"):
        raise ReplayError("--resim needs envs.make(name, split=...), which this version of envs does not provide")
    return envs.make(name, split=split)


def resim(log: EpisodeLog, make_env: Callable[..., Any] | None = None) -> ResimResult:
    """Re-executes the logged actions from the logged reset key and compares the states.

    Uses ``env = make_env(info['env'], split=info['split'])``, ``env.reset(key_u32)``, ``env.step(state, a)`` and
    ``state.obs`` (the 7-D s_t); the whole rollout is one jitted ``lax.scan``. State t+1 is compared with the result
    of applying the action logged at step t. Only the contiguous prefix t = 0, 1, ... of states and actions is used.
    """
    import jax
    import jax.numpy as jnp

    info = log.info
    if info is None:
        raise ReplayError(f"{log.path!r} has no /episode info, so the reset key is unknown")
    state_t = log.steps("/state")
    if not state_t or state_t[0] != 0:
        raise ReplayError(f"{log.path!r} has no logged state at t=0 to compare the reset with")
    states = dict(zip(state_t, log.states()))
    actions = dict(zip(log.steps("/action"), log.actions()))
    n = 0  # number of actions a_0..a_{n-1} with logged s_1..s_n
    while n in actions and (n + 1) in states:
        n += 1
    logged = np.stack([states[t] for t in range(n + 1)])  # [n+1, 7]
    acts = np.stack([actions[t] for t in range(n)]) if n else np.zeros((0, 7), np.float32)  # [n, 7]

    env = (make_env or _default_make_env)(info["env"], split=info["split"])

    def rollout(key, actions):  # key [2] uint32, actions [n, 7] -> ([7], [n, 7])
        s0 = env.reset(key)

        def body(s, a):
            s = env.step(s, a)
            return s, s.obs

        _, obs = jax.lax.scan(body, s0, actions)
        return s0.obs, obs

    obs0, obs = jax.jit(rollout)(jnp.asarray(info["reset_key"], jnp.uint32), jnp.asarray(acts, jnp.float32))
    sim = np.concatenate([np.asarray(obs0)[None], np.asarray(obs).reshape(n, -1)], axis=0)  # [n+1, 7]
    dev = _deviation(sim, logged)  # [n+1, 7]
    worst = np.unravel_index(int(np.argmax(dev)), dev.shape)
    return ResimResult(max_deviation=float(dev.max()), per_dim=dev.max(axis=0), worst_step=int(worst[0]),
                       steps_compared=n + 1, resim_states=sim, logged_states=logged)


# ----------------------------------------------------------------------------------------------------------------
# CLI
# ----------------------------------------------------------------------------------------------------------------


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m jvf.replay", description="Summarise, export and re-simulate a jvf "
                                "episode log (MCAP).")
    p.add_argument("file", help="episode log (.mcap)")
    p.add_argument("--video", metavar="OUT", help="export the camera stream to OUT.gif or OUT.mp4")
    p.add_argument("--frame", metavar="N", type=int, help="save camera frame N (0-based) as a PNG")
    p.add_argument("--frame-out", metavar="PNG", help="where --frame writes (default <log stem>_frame<N>.png)")
    p.add_argument("--goal-image", metavar="PNG", help="save the goal image of a cem-image (B1) episode as a PNG")
    p.add_argument("--resim", action="store_true", help="re-execute the logged actions in MJX and compare states")
    p.add_argument("--tol", type=float, default=1e-3, help="--resim deviation above which the exit code is 3")
    p.add_argument("--allow-partial", action="store_true",
                   help="run --video/--frame/--resim on what a truncated or damaged file still holds")
    return p


def main(argv: Sequence[str] | None = None, *, make_env: Callable[..., Any] | None = None) -> int:
    args = _parser().parse_args(argv)
    out, err = sys.stdout, sys.stderr
    try:
        log = read_log(args.file)
    except LogError as e:
        print(f"error: cannot replay: {e}. Nothing was recovered; check the path, or that the file is an episode "
              f"log written by jvf.logs.", file=err)
        return EXIT_FILE

    print(format_summary(summary(log)), file=out)
    damaged = not log.complete
    if damaged:
        print(
            f"\nerror: the episode log is truncated or damaged. {log.error}. Every complete message before the break "
            f"was recovered and is summarised above (the file is valid up to byte {log.valid_until} of "
            f"{log.file_size}). A writer that was killed leaves such a file; its last, unfinished step is lost."
            + ("" if args.allow_partial else " Pass --allow-partial to export or re-simulate the recovered part."),
            file=err,
        )
        if not args.allow_partial:
            return EXIT_FILE

    code = EXIT_OK
    try:
        if args.frame is not None:
            target = args.frame_out or f"{Path(args.file).stem}_frame{args.frame}.png"
            print(f"frame {args.frame} -> {save_frame(log, args.frame, target)}", file=out)
        if args.goal_image:
            print(f"goal image -> {save_goal_image(log, args.goal_image)}", file=out)
        if args.video:
            path = export_video(log, args.video)
            print(f"video ({len(log.topic('/camera/image'))} frames) -> {path}", file=out)
        if args.resim:
            try:
                r = resim(log, make_env=make_env)
            except ReplayError:
                raise
            except Exception as e:  # the env may fail in its own ways; say so in one line
                raise ReplayError(f"--resim failed: {type(e).__name__}: {e}") from e
            verdict = "OK" if r.max_deviation <= args.tol else "MISMATCH"
            print(f"resim: {r.steps_compared} states compared, max deviation {r.max_deviation:.3g} at t={r.worst_step} "
                  f"(per dim: {np.array2string(r.per_dim, precision=3)}), tol {args.tol:g}: {verdict}", file=out)
            if verdict != "OK":
                code = EXIT_RESIM
    except ReplayError as e:
        print(f"error: {e}", file=err)
        return EXIT_REQUEST
    except OSError as e:
        print(f"error: cannot write {e.filename or 'the output'!s}: {e.strerror or e}", file=err)
        return EXIT_REQUEST
    return code


if __name__ == "__main__":
    import jvf

    jvf.enable_compilation_cache()
    sys.exit(main())
