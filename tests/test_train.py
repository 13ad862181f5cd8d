"""Training helpers: schedule, train step (dtype, keys, no recompiles) and bit-identical save/resume."""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jvf import checkpoint
from jvf import train
from jvf import world_model as wm

# Teacher forcing only: the rollout term (still reported in metrics) would add its scan gradient to the compile.
WM = wm.WorldModelConfig(grid=(2, 2), embed_dim=8, width=12, depth=1, heads=2, max_steps=4, rollout_steps=2,
                         rollout_loss=False)
OPT = train.OptimConfig(lr=1e-3, warmup_steps=2, constant_steps=1, decay_steps=10)
init_state_jit = train.init_world_model_state_jit  # the loop uses the same compiled init


def _batch(i, B=2, T=2):
    rng = np.random.default_rng(100 + i)
    N, D = WM.num_patches, WM.embed_dim
    f32 = np.float32
    return {"z": rng.standard_normal((B, T + 1, N, D)).astype(f32),
            "s": rng.standard_normal((B, T + 1, 7)).astype(f32), "a": rng.standard_normal((B, T, 7)).astype(f32)}


BATCHES = [_batch(i) for i in range(4)]


def _leaves(state):
    params, opt, step, key = state
    return [np.asarray(x) for x in jax.tree_util.tree_leaves((params, opt, step))] + [
        np.asarray(jax.random.key_data(key))]


def _assert_states_identical(a, b):
    la, lb = _leaves(a), _leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        assert x.dtype == y.dtype and x.shape == y.shape
        assert x.tobytes() == y.tobytes()


@pytest.fixture(scope="module")
def step_fn():
    return train.world_model_train_step(WM, OPT, "float32")


@pytest.fixture(scope="module")
def uninterrupted(step_fn):
    state = init_state_jit(jax.random.key(0), WM, OPT)
    losses = []
    for b in BATCHES:
        state, m = step_fn(state, b)
        losses.append(float(m["loss"]))
    return state, losses


def test_schedule_warmup_constant_decay():
    cfg = train.OptimConfig(lr=1.0, warmup_steps=4, constant_steps=2, decay_steps=4, final_lr_scale=0.1)
    steps = jnp.arange(12)
    cos = np.asarray(jax.jit(jax.vmap(train.make_schedule(cfg)))(steps))
    np.testing.assert_allclose(cos[[0, 2, 4, 5, 6]], [0.0, 0.5, 1.0, 1.0, 1.0], atol=1e-6)
    np.testing.assert_allclose(cos[8], 0.1 + 0.9 * 0.5, atol=1e-6)  # cosine half-way
    np.testing.assert_allclose(cos[10:], 0.1, atol=1e-6)
    lin_cfg = train.OptimConfig(lr=1.0, warmup_steps=4, constant_steps=2, decay_steps=4, final_lr_scale=0.1,
                                decay="linear")
    lin = np.asarray(jax.jit(jax.vmap(train.make_schedule(lin_cfg)))(steps))
    np.testing.assert_allclose(lin[[6, 8, 10, 11]], [1.0, 0.55, 0.1, 0.1], atol=1e-6)
    with pytest.raises(ValueError):
        train.OptimConfig(decay="step")


def test_generic_step_dtypes_keys_and_learning():
    """bf16 compute sees bf16 params and batch but keeps f32 params; the step key is fold_in(key, step)."""
    rng = np.random.default_rng(0)
    x = rng.standard_normal((16, 3)).astype(np.float32)
    batch = {"x": x, "y": x @ np.asarray([1.0, -2.0, 0.5], np.float32)}

    def loss_fn(params, batch, key):
        pred = batch["x"] @ params["w"]
        value = jnp.mean((pred.astype(jnp.float32) - batch["y"].astype(jnp.float32)) ** 2)
        return value, {"param_bf16": jnp.float32(params["w"].dtype == jnp.bfloat16),
                       "batch_bf16": jnp.float32(batch["x"].dtype == jnp.bfloat16),
                       "draw": jax.random.uniform(key)}

    opt_cfg = train.OptimConfig(lr=0.05, warmup_steps=0, decay_steps=100, weight_decay=0.0)
    step = train.make_train_step(loss_fn, train.make_optimizer(opt_cfg), compute_dtype=jnp.bfloat16)
    base = jax.random.key(3)
    state = train.init_train_state(base, {"w": jnp.zeros(3)}, train.make_optimizer(opt_cfg))
    losses, draws = [], []
    for _ in range(30):
        state, m = step(state, batch)
        losses.append(float(m["loss"]))
        draws.append(float(m["draw"]))
        assert float(m["param_bf16"]) == 1.0 and float(m["batch_bf16"]) == 1.0
    assert state.params["w"].dtype == jnp.float32 and int(state.step) == 30
    assert losses[-1] < 0.2 * losses[0]
    base = jax.random.key(3)  # the state's copy was donated to the step
    expected = [float(jax.random.uniform(jax.random.fold_in(base, i))) for i in (0, 1, 29)]
    np.testing.assert_allclose([draws[0], draws[1], draws[29]], expected, rtol=1e-6)
    assert len(set(draws)) == len(draws)
    assert step._cache_size() == 1


def test_save_resume_is_bit_identical(tmp_path, step_fn, uninterrupted):
    full, full_losses = uninterrupted
    state = init_state_jit(jax.random.key(0), WM, OPT)
    for b in BATCHES[:2]:
        state, _ = step_fn(state, b)
    ckpt_dir = str(tmp_path / "ck")
    train.save_state(ckpt_dir, state, WM)
    del state
    like = init_state_jit(jax.random.key(99), WM, OPT)
    resumed, cfg, meta = train.load_state(ckpt_dir, like, cfg_cls=wm.WorldModelConfig, expected_cfg=WM)
    assert cfg == WM and meta["step"] == 2 and int(resumed.step) == 2
    losses = []
    for b in BATCHES[2:]:
        resumed, m = step_fn(resumed, b)
        losses.append(float(m["loss"]))
    assert losses == full_losses[2:]
    _assert_states_identical(resumed, full)
    assert step_fn._cache_size() == 1  # fresh, resumed and loaded states all hit one compiled program
    assert full_losses[-1] != full_losses[0]  # training actually moved


def test_resume_rejects_other_config(tmp_path, step_fn):
    state = init_state_jit(jax.random.key(0), WM, OPT)
    train.save_state(str(tmp_path), state, WM)
    other = WM.__class__(**{**WM.__dict__, "rollout_steps": 1})  # differs in one field
    with pytest.raises(checkpoint.CheckpointError, match="rollout_steps"):
        train.load_state(str(tmp_path), state, cfg_cls=wm.WorldModelConfig, expected_cfg=other)


def test_world_model_loop_logs_checkpoints_and_resumes(tmp_path, uninterrupted):
    full, _ = uninterrupted
    out = str(tmp_path / "run")
    state = train.train_world_model(WM, OPT, iter(BATCHES[:3]), num_steps=3, key=jax.random.key(0), out_dir=out,
                                    ckpt_every=2, log_every=1, progress=False)
    assert int(state.step) == 3
    history = json.load(open(os.path.join(out, "metrics.json")))
    assert [h["step"] for h in history] == [1, 2, 3]
    assert {"loss", "tf_loss", "rollout_loss", "grad_norm", "lr"} <= set(history[0])
    assert open(os.path.join(out, "loss.png"), "rb").read(8) == b"\x89PNG\r\n\x1a\n"
    assert checkpoint.list_steps(os.path.join(out, "ckpt")) == [2, 3]
    # resume from step 3; the iterator runs dry after one batch, so the loop stops, logs and checkpoints step 4:
    # the same state as the uninterrupted 4-step run
    state = train.train_world_model(WM, OPT, iter(BATCHES[3:]), num_steps=10, key=jax.random.key(0), out_dir=out,
                                    ckpt_every=5, log_every=5, progress=False)
    _assert_states_identical(state, full)
    history = json.load(open(os.path.join(out, "metrics.json")))
    assert [h["step"] for h in history] == [1, 2, 3, 4]
    assert checkpoint.list_steps(os.path.join(out, "ckpt")) == [2, 3, 4]
