"""Shared test setup: CPU, the persistent compilation cache, and session-scoped env programs (compiled once per
pytest process: once, or once per xdist worker under `make test`; the persistent cache lets a worker reuse what the
other wrote)."""

from __future__ import annotations

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "egl")

import jax  # noqa: E402
import pytest  # noqa: E402
from hypothesis import settings  # noqa: E402

# Property tests draw the same examples on every run, so a CI run that fails can be rerun and fails again; the
# "explore" profile (HYPOTHESIS_PROFILE=explore) draws fresh random examples on each run, to look for new failures.
settings.register_profile("jvf", derandomize=True, database=None, print_blob=True)
settings.register_profile("explore", derandomize=False, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "jvf"))

_CACHE = os.environ.get("JAX_COMPILATION_CACHE_DIR", os.path.expanduser("~/.cache/jvf/jax"))
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


@pytest.fixture(scope="session")
def env_factory():
    """envs.make, imported once. All envs share one MJX model and one compiled reset/step program."""
    import envs

    made = {}

    def get(task="drawer", split="train"):
        if (task, split) not in made:
            made[(task, split)] = envs.make(task, split=split)
        return made[(task, split)]

    return get


@pytest.fixture(scope="session")
def reset_step(env_factory):
    """A reset state and one stepped state of the drawer/train env (compiles the shared reset and step)."""
    import jax.numpy as jnp

    env = env_factory("drawer", "train")
    print("\n[jvf tests] compiling the MJX reset and step programs (once per session)...", flush=True)
    s0 = env.reset(jax.random.PRNGKey(0))
    s1 = env.step(s0, jnp.zeros(7, jnp.float32))
    jax.block_until_ready(s1.obs)
    return env, s0, s1


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    """A tiny-config training run of every pipeline stage on a synthetic 16 px drawer dataset (8 episodes).
    -> (dataset dir, checkpoint dir <root>/drawer, PipelineConfig, manifest)."""
    from synth_data import synthetic

    from jvf import pipeline

    root = tmp_path_factory.mktemp("pipeline")
    ds = synthetic(root / "data", T=10, E=4, shards=2, hw=16, env="drawer")
    out = root / "ckpt" / "drawer"
    cfg = pipeline.get_config("tiny")
    manifest = pipeline.run("drawer", ds, out, cfg, progress=False, command="test")
    return ds, out, cfg, manifest


@pytest.fixture(scope="session")
def tiny_runner(tiny_run):
    """The closed-loop runner on the tiny checkpoints: drawer episodes of 6 env steps, K=4 select, 4 actions per plan.
    One episode, K=4, 4 actions per plan is also the plan-CLI test's program, so the compilation cache serves both."""
    import envs
    from jvf import mpc

    _, ckpt, _, _ = tiny_run
    agent = mpc.load_agent(ckpt, "select", K=4)
    env = envs.make("drawer", episode_steps=6)  # short episodes: ends inside the second MPC iteration of 4 actions
    print("\n[jvf tests] compiling the MPC program (render + encode + plan + 4 env steps)...", flush=True)
    return mpc.Runner(env, agent, mpc.MPCConfig(execute=4, image_size=agent.encoder.cfg.image_size))
