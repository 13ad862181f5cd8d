"""Shared by the B2 and B3 tests: a baseline model trained into a copy of the tiny pipeline run's checkpoints, and a
one-episode closed loop with it (the shapes of the B1 and CLI tests: K = 4, 4 actions per plan, 6-step episodes)."""
from __future__ import annotations

import shutil


def trained_copy(tiny_run, tmp_path_factory, name: str, train_fn, tcfg):
    """-> (checkpoint dir <tmp>/drawer with the trained baseline model, its metrics)."""
    ds, ckpt, _, _ = tiny_run
    ck = tmp_path_factory.mktemp(name) / "drawer"
    shutil.copytree(ckpt, ck, ignore=shutil.ignore_patterns("train_state"))
    return ck, train_fn(ck, ds, tcfg=tcfg, progress=False, command="test")


def one_episode(ck, planner: str, what: str):
    """-> (Runner, Runner.run result) of one drawer episode with ``planner`` on the checkpoints in ``ck``."""
    import jax

    import envs
    from jvf import mpc

    agent = mpc.load_agent(ck, planner, K=4)
    env = envs.make("drawer", episode_steps=6)
    print(f"\n[jvf tests] compiling the {what} programs...", flush=True)
    runner = mpc.Runner(env, agent, mpc.MPCConfig(execute=4, image_size=agent.encoder.cfg.image_size))
    return runner, runner.run(jax.random.key(3), 1)
