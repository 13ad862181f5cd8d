"""Soak: many consecutive MPC steps with one Runner; resident memory, recompilations and log completeness.

    python -m experiments.soak --ckpt CKPT_DIR --steps 2000 --out experiments/results/soak_cpu.json

Episodes are re-run back to back (each MPC iteration runs ``--execute`` env steps) until ``--steps`` env steps have
run. Reported: RSS after warm-up and at the end (from /proc/self/status), the compiled-program count of the MPC step
(1 means no recompilation), and whether every episode's MCAP log reads back whole with as many steps as were run.
"""
from __future__ import annotations

import argparse
import tempfile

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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.soak", description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt", required=True)
    ap.add_argument("--env", default="drawer")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--K", type=int, default=4)
    ap.add_argument("--execute", type=int, default=2)
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    agent = mpc.load_agent(args.ckpt, "select", K=args.K)
    env = envs.make(args.env)
    runner = mpc.Runner(env, agent, mpc.MPCConfig(execute=args.execute, image_size=agent.encoder.cfg.image_size))
    rng = np.random.default_rng(0)
    embed = lambda t: (lambda v: v / np.linalg.norm(v, axis=1, keepdims=True))(  # noqa: E731
        rng.standard_normal((len(t), 384)).astype(np.float32))
    log_dir = tempfile.mkdtemp(prefix="jvf-soak-")
    steps = episodes = 0
    rss = []
    complete = True
    while steps < args.steps:
        res = runner.run(jax.random.key(episodes), 1, text_embed=embed)
        n = int(res["steps"][0])
        path = mpc.write_episode_logs(res, log_dir, env_name=args.env, split="train", planner="select",
                                      execute=args.execute, image_size=runner.cfg.image_size,
                                      start_index=episodes)[0]
        ep = logs.read_log(path)
        complete &= ep.error is None and ep.num_steps == n + 1
        steps += n
        episodes += 1
        rss.append(rss_mb())
        print(f"[soak] {steps}/{args.steps} env steps, {episodes} episodes, RSS {rss[-1]:.0f} MB", flush=True)
    warm = rss[min(1, len(rss) - 1)]
    write_json(args.out, {"provenance": provenance(), "env_steps": steps, "episodes": episodes,
                          "mpc_iterations_per_episode": -(-env.episode_steps // args.execute),
                          "rss_mb_after_warmup": warm, "rss_mb_end": rss[-1], "rss_growth": rss[-1] / warm - 1.0,
                          "mpc_programs_compiled": runner._step._cache_size(), "logs_complete": bool(complete),
                          "K": args.K, "execute": args.execute})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
