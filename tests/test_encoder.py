"""Encoder (ViT, FrozenEncoder interface) and JEPA pre-training."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from jvf import encoder as enc
from jvf import jepa
from jvf import nn

ECFG = enc.EncoderConfig(image_size=16, patch=4, width=24, depth=1, heads=2)  # 4x4 grid, N = 16
JCFG = jepa.JEPAConfig(encoder=ECFG, pred_width=24, pred_depth=1, pred_heads=2, num_blocks=2, block_size=(2, 2),
                       ema=0.9)
encode_jit = jax.jit(enc.encode, static_argnums=1)


def moving_squares(n_frames, size=16, seed=0):
    """Frames [n, size, size, 3] uint8 with two coloured squares moving on a grey background."""
    rng = np.random.default_rng(seed)
    frames = np.full((n_frames, size, size, 3), 90, np.uint8)
    for i in range(n_frames):
        for colour in ([230, 40, 40], [40, 200, 60]):
            r, c = rng.integers(0, size - 5, 2)
            frames[i, r : r + 5, c : c + 5] = colour
    return frames


@pytest.fixture(scope="module")
def params():
    return jax.jit(enc.init, static_argnums=1)(jax.random.key(0), ECFG)


def test_default_grid_is_8x8_at_64px():
    cfg = enc.EncoderConfig()
    assert cfg.grid == (8, 8) and cfg.num_tokens == 64 and cfg.dim == cfg.width
    with pytest.raises(ValueError):
        enc.EncoderConfig(image_size=60, patch=8)


def test_encode_shapes_normalisation_and_input_types(params):
    frame = moving_squares(1)[0]
    z = np.asarray(encode_jit(params, ECFG, frame))
    assert z.shape == (ECFG.num_tokens, ECFG.width)
    np.testing.assert_allclose(z.mean(-1), 0.0, atol=1e-5)  # affine-free layer norm on the output
    np.testing.assert_allclose(z.var(-1), 1.0, atol=1e-3)
    z_float = np.asarray(encode_jit(params, ECFG, frame.astype(np.float32) / 255.0))
    np.testing.assert_allclose(z_float, z, atol=1e-5)
    assert np.abs(z - np.asarray(encode_jit(params, ECFG, moving_squares(1, seed=1)[0]))).max() > 1e-2
    with pytest.raises(ValueError, match="shape"):
        enc.encode(params, ECFG, np.zeros((8, 8, 3), np.uint8))


def test_patchify_row_major():
    x = np.arange(16 * 16 * 3, dtype=np.float32).reshape(16, 16, 3)
    p = np.asarray(enc.patchify(ECFG, x))
    np.testing.assert_array_equal(p[1].reshape(4, 4, 3), x[0:4, 4:8])  # token 1 = row 0, col 1
    np.testing.assert_array_equal(p[4].reshape(4, 4, 3), x[4:8, 0:4])  # token 4 = row 1, col 0


def test_keep_mask_equals_encoding_the_visible_tokens_alone(params):
    """The JEPA context encoder's key mask must equal dropping the hidden tokens."""
    frame = moving_squares(1, seed=2)[0]
    keep = np.ones(ECFG.num_tokens, bool)
    keep[[1, 2, 5, 6, 15]] = False

    @jax.jit
    def both(params, frame):
        tokens = enc.embed_patches(params, ECFG, frame)
        masked = enc.encode_tokens(params, ECFG, tokens, keep=keep)
        idx = np.flatnonzero(keep)
        x = tokens[idx]
        rope = nn.make_rope(enc.patch_positions(ECFG)[idx], ECFG.width // ECFG.heads)
        for bp in params["blocks"]:
            x = nn.block(bp, x, num_heads=ECFG.heads, rope=rope)
        return masked[idx], nn.layer_norm(None, x), enc.encode_tokens(params, ECFG, tokens)[idx]

    masked, alone, full = map(np.asarray, both(params, frame))
    np.testing.assert_allclose(masked, alone, atol=1e-5)
    assert np.abs(full - alone).max() > 1e-3  # without the mask the hidden tokens would leak in


def test_frozen_encoder_interface(params):
    fe = enc.frozen(params, ECFG)
    assert fe.num_tokens == 16 and fe.dim == 24
    frames = moving_squares(6).reshape(2, 3, 16, 16, 3)

    @jax.jit
    def run(fe, frames):  # a FrozenEncoder passes through jit as a pytree
        return fe.encode_batch(frames), jax.grad(lambda p: jnp.sum(dataclasses.replace(fe, params=p).encode(
            frames[0, 0])))(fe.params)

    z, grads = run(fe, frames)
    assert z.shape == (2, 3, 16, 24)
    np.testing.assert_allclose(np.asarray(z[1, 2]), np.asarray(encode_jit(params, ECFG, frames[1, 2])), atol=1e-5)
    assert all(float(jnp.abs(g).max()) == 0.0 for g in jax.tree_util.tree_leaves(grads))  # frozen: no gradient


def test_determinism(params):
    again = jax.jit(enc.init, static_argnums=1)(jax.random.key(0), ECFG)
    for a, b in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(again)):
        assert np.asarray(a).tobytes() == np.asarray(b).tobytes()


# ---------------------------------------------------------------------------------------------------------------------
# JEPA
# ---------------------------------------------------------------------------------------------------------------------
def test_block_masks():
    one = dataclasses.replace(JCFG, num_blocks=1, block_size=(2, 3))
    masks = np.asarray(jax.jit(jax.vmap(lambda k: jepa.sample_block_mask(k, one)))(
        jax.random.split(jax.random.key(1), 20)))
    assert masks.shape == (20, 16)
    for m in masks:
        grid = m.reshape(4, 4)
        rows, cols = np.nonzero(grid)
        assert m.sum() == 6 and rows.max() - rows.min() == 1 and cols.max() - cols.min() == 2  # one 2x3 rectangle
    assert len({m.tobytes() for m in masks}) > 1  # positions vary with the key
    with pytest.raises(ValueError):
        dataclasses.replace(JCFG, num_blocks=4, block_size=(2, 2))  # could cover the whole 4x4 grid


def test_ema_update_hand_computed():
    target = {"a": np.asarray([1.0, 2.0], np.float32), "b": [np.asarray(4.0, np.float32)]}
    online = {"a": np.asarray([3.0, -2.0], np.float32), "b": [np.asarray(0.0, np.float32)]}
    out = jepa.ema_update(target, online, 0.75)
    np.testing.assert_allclose(np.asarray(out["a"]), [1.5, 1.0])  # 0.75 * 1 + 0.25 * 3, 0.75 * 2 + 0.25 * -2
    np.testing.assert_allclose(np.asarray(out["b"][0]), 3.0)


def test_jepa_loss_decreases_and_target_tracks_ema():
    opt = optax.adamw(3e-3, weight_decay=0.0)
    step = jepa.make_train_step(JCFG, opt)
    state = jax.jit(jepa.init_state, static_argnums=(1, 2))(jax.random.key(2), JCFG, opt)
    np.testing.assert_array_equal(np.asarray(state.target["patch"]["w"]), np.asarray(state.params["encoder"]["patch"]["w"]))
    frames = moving_squares(8 * 30, seed=3).reshape(30, 8, 16, 16, 3)
    losses, stds = [], []
    prev_target = prev_online = None
    for i in range(30):
        if i == 29:
            prev_target = np.asarray(state.target["patch"]["w"])
        state, m = step(state, frames[i])
        losses.append(float(m["loss"]))
        stds.append(float(m["target_std_mean"]))
        if i == 29:
            prev_online = np.asarray(state.params["encoder"]["patch"]["w"])
    assert np.mean(losses[-5:]) < 0.7 * np.mean(losses[:5]), losses
    assert all(np.isfinite(stds)) and min(stds) > 0.0
    # the last step's target = 0.9 * previous target + 0.1 * the updated online encoder
    np.testing.assert_allclose(np.asarray(state.target["patch"]["w"]), 0.9 * prev_target + 0.1 * prev_online,
                               rtol=1e-5, atol=1e-6)
    assert step._cache_size() == 1
    fe = jepa.frozen_encoder(state, JCFG)
    assert fe.params is state.target and fe.cfg == ECFG and fe.num_tokens == 16
