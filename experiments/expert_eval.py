"""Scripted-expert success per task over B vmapped episodes (issue acceptance: >= 95% at nominal noise on train),
plus the same at high noise (which must produce genuine failures).

    python -m experiments.expert_eval --episodes 256 --out experiments/results/expert_success.json
"""

from __future__ import annotations

import argparse
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

import envs
from envs import experts
from experiments.common import provenance, write_json


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    den = 1 + z * z / n
    c = (p + z * z / (2 * n)) / den
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, c - h), min(1.0, c + h))


def make_rollout(env, steps):
    """One jitted program for every task and noise level: the task lives in ``params`` (env.params), the noise
    knobs are traced scalars, and the expert reads the task from the state."""
    core = env.core

    def episode(params, key, waypoint_noise, action_noise):
        cfg = experts.ExpertConfig(waypoint_noise=waypoint_noise, action_noise=action_noise)
        k0, k1, k2 = jax.random.split(key, 3)
        s = core.reset(params, k0)
        ps = experts.expert_init(k1, cfg)

        def body(c, k):
            s, ps = c
            a, ps = experts.expert_act(env, s, ps, k, cfg)
            return (core.step(s, a), ps), None

        (s, ps), _ = jax.lax.scan(body, (s, ps), jax.random.split(k2, steps))
        return s.info["success"], s.info["diverged"], ps["phase"]

    return jax.jit(jax.vmap(episode, in_axes=(None, 0, None, None)))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--episodes", type=int, default=256)
    ap.add_argument("--split", default="train")
    ap.add_argument("--tasks", default=",".join(envs.ENV_NAMES))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--configs", default="nominal,noisy", help="expert noise settings to run")
    ap.add_argument("--timestep", type=float, default=None,
                    help="physics step in s (default: the env's 0.005); it must divide the 0.1 s control period")
    ap.add_argument("--out", default="experiments/results/expert_success.json")
    args = ap.parse_args(argv)
    results = {}
    fn = None
    for task in args.tasks.split(","):
        env = envs.make(task, split=args.split, **({} if args.timestep is None else {"timestep": args.timestep}))
        if fn is None:
            fn = make_rollout(env, max(envs.core.EPISODE_STEPS.values()))
        for label in args.configs.split(","):
            cfg = {"nominal": experts.NOMINAL, "noisy": experts.NOISY}[label]
            keys = jax.random.split(jax.random.PRNGKey(args.seed), args.episodes)
            t0 = time.time()
            print(f"[expert_eval] {task}/{label}: compiling + running {args.episodes} episodes", flush=True)
            succ, div, phase = (np.asarray(x) for x in fn(env.params, keys, jnp.float32(cfg.waypoint_noise),
                                                            jnp.float32(cfg.action_noise)))
            k = int(succ.sum())
            lo, hi = wilson(k, args.episodes)
            results[f"{task}/{label}"] = {
                "task": task, "noise": label, "episodes": args.episodes, "successes": k,
                "success_rate": k / args.episodes, "wilson95": [lo, hi], "diverged": int(div.sum()),
                "final_phase_hist": np.bincount(phase, minlength=experts.MAX_PHASES).tolist(),
                "seconds_incl_compile": round(time.time() - t0, 2), "episode_steps": env.episode_steps,
                "timestep": env.timestep, "substeps_per_control_step": env.n_substeps,
                "expert_config": vars(cfg) if hasattr(cfg, "__dict__") else str(cfg),
            }
            print(f"[expert_eval] {task}/{label}: {k}/{args.episodes} = {k / args.episodes:.3f} "
                  f"(95% CI {lo:.3f}-{hi:.3f}), diverged {int(div.sum())}", flush=True)
            write_json(args.out, {"provenance": provenance(), "split": args.split, "results": results})
    write_json(args.out, {"provenance": provenance(), "split": args.split, "results": results})


if __name__ == "__main__":
    main()
