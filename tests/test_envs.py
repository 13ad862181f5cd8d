"""envs: registry errors, jitted reset/step for every env and split, determinism, no recompilation, divergence,
and MJX physics against MuJoCo C."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from envs import language, scene, splits, tasks


def test_unknown_env_lists_known_names():
    with pytest.raises(envs.EnvError) as e:
        envs.make("drawr")
    for name in envs.ENV_NAMES:
        assert name in str(e.value)


def test_unknown_split_lists_known_splits():
    with pytest.raises(envs.EnvError) as e:
        envs.make("drawer", split="test")
    assert "heldout_color" in str(e.value) and "train" in str(e.value)


@pytest.mark.parametrize("task", envs.ENV_NAMES)
@pytest.mark.parametrize("split", envs.SCENE_SPLITS)
def test_reset_step_every_env_and_split(reset_step, env_factory, task, split):
    env = env_factory(task, split)
    s0 = env.reset(jax.random.PRNGKey(7))
    s1 = env.step(s0, jnp.array([0.01, -0.01, 0.0, 0.0, 0.0, 0.0, -0.5], jnp.float32))
    for s in (s0, s1):
        assert s.obs.shape == (envs.STATE_DIM,) and s.obs.dtype == jnp.float32
        assert bool(jnp.all(jnp.isfinite(s.obs)))
        assert bool(jnp.all(jnp.isfinite(s.pipeline_state.qpos)))
    # The instruction belongs to the env's task, colours come from the split's palette.
    spec = np.asarray(s0.info["spec"])
    assert tasks.TASK_NAMES[spec[0]] == task
    sp = splits.get_split(split)
    assert set(np.asarray(s0.info["scene"]["block_color"]).tolist()) <= set(sp.colors)
    assert len(set(np.asarray(s0.info["scene"]["block_color"]).tolist())) == scene.NUM_BLOCKS
    # Layout: blocks on the split's side of the table, bowls on the other.
    by = np.asarray(s0.info["scene"]["block_xy"])[:, 1]
    wy = np.asarray(s0.info["scene"]["bowl_xy"])[:, 1]
    if sp.blocks_left:
        assert (by < 0).all() and (wy > 0).all()
    else:
        assert (by > 0).all() and (wy < 0).all()
    assert int(s1.info["step"]) == 1 and not bool(s1.info["diverged"])


def test_programs_compile_once(reset_step, env_factory):
    """Every task and split runs through the SAME compiled reset and step (other test modules may have added
    programs for other argument types before this one runs, so count growth, not absolute size)."""
    env, _, _ = reset_step
    core = env.core
    s = env.reset(jax.random.PRNGKey(1))
    env.step(s, jnp.zeros(7, jnp.float32))
    n_reset, n_step = core.reset._cache_size(), core.step._cache_size()
    for task in envs.ENV_NAMES:
        for split in envs.SCENE_SPLITS:
            e = env_factory(task, split)
            s = e.reset(jax.random.PRNGKey(3))
            e.step(s, jnp.zeros(7, jnp.float32))
    assert core.reset._cache_size() == n_reset
    assert core.step._cache_size() == n_step


def test_determinism(reset_step):
    env, _, _ = reset_step
    a = jnp.array([0.02, 0.0, -0.02, 0.0, 0.0, 0.1, -1.0], jnp.float32)
    s0 = env.reset(jax.random.PRNGKey(11))
    s0b = env.reset(jax.random.PRNGKey(11))
    s1, s1b = env.step(s0, a), env.step(s0b, a)
    for x, y in zip(jax.tree_util.tree_leaves(s1), jax.tree_util.tree_leaves(s1b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    s_other = env.reset(jax.random.PRNGKey(12))
    assert not np.array_equal(np.asarray(s_other.info["scene"]["block_xy"]), np.asarray(s0.info["scene"]["block_xy"]))


def test_action_shape_and_dtype_errors(reset_step):
    env, s0, _ = reset_step
    with pytest.raises(envs.EnvError, match=r"shape \(7,\)"):
        env.step(s0, jnp.zeros(6))
    with pytest.raises(envs.EnvError, match="vmap"):
        env.step(s0, jnp.zeros((2, 7)))
    with pytest.raises(envs.EnvError, match="float"):
        env.step(s0, jnp.zeros(7, jnp.int32))


def test_nonfinite_action_sets_diverged_and_nan_never_spreads(reset_step):
    env, s0, _ = reset_step
    s1 = env.step(s0, jnp.array([jnp.nan, 0, 0, 0, 0, 0, 0], jnp.float32))
    assert bool(s1.info["diverged"]) and bool(s1.done)
    assert not bool(s1.info["success"])
    assert bool(jnp.all(jnp.isfinite(s1.obs))) and bool(jnp.all(jnp.isfinite(s1.pipeline_state.qpos)))
    s2 = env.step(s1, jnp.array([0, 0, jnp.inf, 0, 0, 0, 0], jnp.float32))
    assert bool(s2.info["diverged"]) and bool(jnp.all(jnp.isfinite(s2.obs)))


def test_action_moves_end_effector_as_commanded(reset_step):
    """Differential IK: a +x / -z delta moves the ee that way. The joint position servos do not fully reach the
    target within one 0.1 s period (the Panda's joint damping), so at least half of the commanded motion shows
    up per step, and none of it off-axis."""
    env, s0, _ = reset_step
    a = jnp.array([0.03, 0.0, -0.03, 0.0, 0.0, 0.0, 0.0], jnp.float32)
    s = s0
    for _ in range(3):
        s = env.step(s, a)
    moved = np.asarray(s.obs[:3] - s0.obs[:3])
    assert 0.045 <= moved[0] <= 0.10 and -0.10 <= moved[2] <= -0.045, moved
    assert abs(moved[1]) < 0.01, moved
    assert abs(float(s.obs[5] - s0.obs[5])) < 0.05  # orientation held


def test_mjx_physics_matches_mujoco_c(reset_step):
    """Oracle: the same control from the same state, 20 substeps in MuJoCo C vs MJX."""
    env, s0, s1 = reset_step
    m = env.mj_model
    d = mujoco.MjData(m)
    d0 = s0.pipeline_state
    d.qpos[:] = np.asarray(d0.qpos)
    d.qvel[:] = np.asarray(d0.qvel)
    d.mocap_pos[:] = np.asarray(d0.mocap_pos)
    d.ctrl[:] = np.asarray(s1.pipeline_state.ctrl)
    for _ in range(env.n_substeps):
        mujoco.mj_step(m, d)
    arm = env.core.arm_q
    np.testing.assert_allclose(np.asarray(s1.pipeline_state.qpos)[arm], d.qpos[arm], atol=2e-4)
    blocks = np.concatenate([np.arange(a, a + 3) for a in env.core.block_q])
    np.testing.assert_allclose(np.asarray(s1.pipeline_state.qpos)[blocks], d.qpos[blocks], atol=1e-3)


def test_brax_and_gymnasium_interfaces(reset_step):
    from brax.envs.base import Env

    env, _, _ = reset_step
    assert isinstance(env, Env) and env.action_size == 7 and env.observation_size == 7
    import gymnasium

    envs.register_gymnasium()
    assert "jvf/Drawer-v0" in gymnasium.registry and "jvf/Stack-v0" in gymnasium.registry


def test_language_templates_and_split():
    for task in language.TASKS:
        assert len(language.TEMPLATES[task]) >= 6
        assert len(language.PARAPHRASES[task]) >= 20
        train = set(language.phrasings(task, "train"))
        held = set(language.phrasings(task, "heldout_paraphrase"))
        assert len(held) >= 6 and not (train & held)
    text = language.render_text("place", 0, 2, phrasing=0)
    assert text == "put the red block in the blue bowl"
    with pytest.raises(ValueError, match="known tasks"):
        language.phrasings("fold", "train")


def test_bench_env_refuses_unknown_modes(capsys):
    """experiments.bench_env --modes: an unknown mode is an argparse error (exit 2) before anything compiles."""
    from experiments import bench_env

    with pytest.raises(SystemExit) as e:
        bench_env.main(["--modes", "state,teleport", "--out", "/nonexistent/never_written.json"])
    assert e.value.code == 2 and "--modes takes state, render and render_only" in capsys.readouterr().err
