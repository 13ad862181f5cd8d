"""Bad input, fuzzed with hypothesis: every case ends in a clear error (a named exception / exit code 2 with a
message) or a documented recovery, never a hang, a bare traceback or a NaN in the state.

MCAP files (truncation and bit flips) are fuzzed in tests/test_logs.py; here: instructions, action arrays, names,
and bit-flipped or truncated checkpoints and dataset shards.
"""
from __future__ import annotations

import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

import envs
from jvf import checkpoint, data, language, pipeline, plan

FAST = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])

texts = st.one_of(
    st.text(max_size=64),
    st.text(alphabet=st.characters(categories=("Cc", "Zs")), max_size=32),  # control characters and spaces only
    st.builds(lambda n, c: c * n, st.integers(5000, 10000), st.sampled_from(["a", "é", "抽", " ", "\x00"])),
    st.lists(st.sampled_from(["open", "the", "drawer", "пожалуйста", "引き出し", "🙂", "\t", "\u200b"]),
             max_size=20).map(" ".join),
)


@FAST
@given(text=texts)
def test_instruction_validation_total(text):
    try:
        cleaned = language.validate_instruction(text)
    except language.InstructionError as e:
        assert "instruction" in str(e)
        return
    assert cleaned and cleaned == cleaned.strip()
    assert not any(ord(ch) < 32 and ch not in "\t\n\r" for ch in cleaned)


@FAST
@given(text=st.text(alphabet=st.characters(categories=("Cc", "Zs")), max_size=16))
def test_cli_rejects_blank_instructions(text, capsys):
    assert plan.main(["--instruction", text, "--checkpoints", "/nonexistent"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("jvf.plan: error:") and "Traceback" not in err


def test_long_and_mixed_script_instructions_embed_to_unit_vectors():
    enc = language.default_encoder()
    with pytest.warns(UserWarning, match="truncated"):
        v = enc.embed(["open the drawer " * 700, "引き出しを開けて 🙂 пожалуйста"])
    assert np.isfinite(v).all() and np.allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-5)


@FAST
@given(name=st.text(max_size=12))
@example(name="train")  # a split, not an env: found by CI's run of stop 43
@example(name="drawer")  # an env, not a split
@example(name="select")  # a planner
def test_unknown_names_are_clear_errors(name, capsys):
    # each registry is checked only against names it does not hold ("train" is a split, "drawer" an env)
    if name not in envs.ENV_NAMES:
        with pytest.raises(envs.EnvError, match="known envs"):
            envs.make(name)
    if name not in data.splits():
        with pytest.raises(data.DataError, match="known splits"):
            data.GenerateConfig(env="drawer", split=name)
    if name not in plan.PLANNERS and not name.startswith("-"):
        assert plan.main(["--planner", name]) == 2
        assert "known planners" in capsys.readouterr().err


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(shape=st.sampled_from([(6,), (8,), (1, 7), (7, 1), ()]))
def test_wrong_action_shapes_are_refused(reset_step, env_factory, shape):
    env = env_factory("drawer", "train")
    _, s0, _ = reset_step
    with pytest.raises(envs.EnvError, match="shape"):
        env.step(s0, jnp.zeros(shape, jnp.float32))


def test_integer_actions_are_refused(reset_step, env_factory):
    env = env_factory("drawer", "train")
    _, s0, _ = reset_step
    with pytest.raises(envs.EnvError, match="float"):
        env.step(s0, jnp.zeros(7, jnp.int32))


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(bad=st.sampled_from([np.nan, np.inf, -np.inf]), where=st.integers(0, 6))
def test_non_finite_actions_end_the_episode_without_nans(reset_step, env_factory, bad, where):
    env = env_factory("drawer", "train")
    _, s0, _ = reset_step
    a = np.zeros(7, np.float32)
    a[where] = bad
    s1 = env.step(s0, jnp.asarray(a))
    assert bool(s1.info["diverged"]) and float(s1.done) == 1.0
    assert np.isfinite(np.asarray(s1.obs)).all()
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree_util.tree_leaves(s1.pipeline_state)
               if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(frac=st.floats(0.0, 1.0, exclude_max=True), bit=st.integers(0, 7), truncate=st.booleans(),
       target=st.sampled_from(["params.safetensors", "meta.json", "latest"]))
def test_damaged_checkpoints_never_load_silently(tiny_run, tmp_path_factory, frac, bit, truncate, target):
    _, ckpt, _, _ = tiny_run
    root = tmp_path_factory.mktemp("dmg") / "drawer"
    shutil.copytree(ckpt / "world_model", root / "world_model")
    step = (root / "world_model" / "latest").read_text().strip()
    f = root / "world_model" / (target if target == "latest" else f"{step}/{target}")
    raw = bytearray(f.read_bytes())
    if truncate:
        raw = raw[: int(frac * len(raw))]
    else:
        raw[int(frac * len(raw))] ^= 1 << bit
    f.write_bytes(bytes(raw))
    ref, _ = pipeline.load_stage(ckpt, "world_model")
    try:
        got, _ = pipeline.load_stage(root, "world_model")
    except checkpoint.CheckpointError as e:
        assert str(e)  # a message naming what is wrong
        return
    # Documented recovery: a flip that leaves the content intact (e.g. JSON whitespace) loads the same weights.
    for a, b in zip(jax.tree_util.tree_leaves(ref), jax.tree_util.tree_leaves(got)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(frac=st.floats(0.0, 1.0, exclude_max=True), bit=st.integers(0, 7),
       field=st.sampled_from(["images", "states", "actions", "success"]))
def test_damaged_dataset_shards_are_named(tiny_run, tmp_path_factory, frac, bit, field):
    ds_dir, _, _, _ = tiny_run
    root = tmp_path_factory.mktemp("dsdmg") / "ds"
    shutil.copytree(ds_dir, root)
    shard = sorted(p for p in root.iterdir() if p.is_dir())[0]
    f = shard / f"{field}.npy"
    raw = bytearray(f.read_bytes())
    raw[int(frac * len(raw))] ^= 1 << bit
    f.write_bytes(bytes(raw))
    with pytest.raises(data.DataError, match=f"{field}.npy"):
        data.Dataset(root)
