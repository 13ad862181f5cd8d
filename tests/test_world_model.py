"""World model (V-JEPA 2-AC style predictor): mask, RoPE, loss, rollout, compile and determinism checks."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jvf import nn
from jvf import world_model as wm

# state_head on, with a non-zero head (set in the fixture), so one compiled program covers the learned-state path too.
CFG = wm.WorldModelConfig(grid=(2, 2), embed_dim=8, width=24, depth=2, heads=2, max_steps=6, rollout_steps=2,
                          state_head=True)
H = 3
init_jit = jax.jit(wm.init, static_argnums=1)
rope_jit = jax.jit(nn.rope_nd)


def _rand(seed, *shape):
    """Test data from numpy (no XLA compile per eager op)."""
    return np.random.default_rng(seed).standard_normal(shape).astype(np.float32)


@pytest.fixture(scope="module")
def params():
    p = init_jit(jax.random.key(0), CFG)
    np.testing.assert_array_equal(np.asarray(p["state_head"]["w"]), 0.0)  # starts as the analytic rule
    return dict(p, state_head={"w": 0.3 * _rand(7, CFG.width, CFG.state_dim),
                               "b": np.zeros((CFG.state_dim,), np.float32)})


def _analytic(p):
    """The same params with the learned state head zeroed: s_{t+1} = s_t + a_t exactly."""
    return dict(p, state_head=jax.tree_util.tree_map(np.zeros_like, p["state_head"]))


@pytest.fixture(scope="module")
def predict_jit():
    return jax.jit(wm.predict_full, static_argnums=1)


@pytest.fixture(scope="module")
def rollout_jit():
    return jax.jit(wm.rollout_with_states, static_argnums=1)


@pytest.fixture(scope="module")
def seq():
    N, D = CFG.num_patches, CFG.embed_dim
    return _rand(1, H, N, D), _rand(2, H, CFG.state_dim), _rand(3, H, CFG.action_dim)


# ---------------------------------------------------------------------------------------------------------------------
# Block-causal mask
# ---------------------------------------------------------------------------------------------------------------------
def test_mask_matrix_is_block_causal():
    m = np.asarray(wm.block_causal_mask(CFG, 3))
    L = CFG.tokens_per_step
    assert m.shape == (3 * L, 3 * L)
    for qi in range(3 * L):
        for ki in range(3 * L):
            assert m[qi, ki] == (qi // L >= ki // L)


@pytest.mark.parametrize("field", ["z", "s", "a"])
def test_future_tokens_do_not_change_past_outputs(params, predict_jit, seq, field):
    z, s, a = seq
    base_z, base_s = map(np.asarray, predict_jit(params, CFG, z, s, a))
    t = 0  # perturb step t+1 = 1; outputs at steps <= t must not move, step t+1 must
    idx = {"z": 0, "s": 1, "a": 2}[field]
    arrays = [z.copy(), s.copy(), a.copy()]
    arrays[idx][t + 1] += 3.0
    new_z, new_s = map(np.asarray, predict_jit(params, CFG, *arrays))
    np.testing.assert_array_equal(np.asarray(new_z[: t + 1]), np.asarray(base_z[: t + 1]))
    np.testing.assert_array_equal(np.asarray(new_s[: t + 1]), np.asarray(base_s[: t + 1]))
    assert np.abs(np.asarray(new_z[t + 1] - base_z[t + 1])).max() > 1e-4


def test_predict_shapes_and_limits(params, predict_jit, seq):
    z, s, a = seq
    z_next, s_next = map(np.asarray, predict_jit(_analytic(params), CFG, z, s, a))
    assert z_next.shape == (H, CFG.num_patches, CFG.embed_dim) and z_next.dtype == jnp.float32
    assert s_next.shape == (H, CFG.state_dim)
    np.testing.assert_allclose(np.asarray(s_next), np.asarray(s + a), rtol=0, atol=1e-6)  # analytic state
    # normalize_output: each predicted token is layer-normed (mean 0, var 1)
    np.testing.assert_allclose(np.asarray(z_next.mean(-1)), 0.0, atol=1e-5)
    np.testing.assert_allclose(np.asarray(z_next.var(-1)), 1.0, atol=1e-3)
    too_long = CFG.max_steps + 1
    with pytest.raises(ValueError, match="max_steps"):
        wm.predict(params, CFG, np.zeros((too_long, 4, 8)), np.zeros((too_long, 7)), np.zeros((too_long, 7)))


# ---------------------------------------------------------------------------------------------------------------------
# RoPE
# ---------------------------------------------------------------------------------------------------------------------
def test_rope_shapes_norms_and_untouched_channels():
    dh = 14  # band = 4 per axis, 2 leftover channels
    x = _rand(2, 5, 3, dh)
    pos = np.random.default_rng(3).uniform(0, 9, (5, 3)).astype(np.float32)
    y = np.asarray(rope_jit(x, pos))
    assert y.shape == x.shape and y.dtype == x.dtype
    np.testing.assert_allclose(np.linalg.norm(y, axis=-1), np.linalg.norm(x, axis=-1), rtol=1e-5)
    np.testing.assert_array_equal(np.asarray(y[..., 12:]), np.asarray(x[..., 12:]))  # leftover not rotated
    # position (t, 0, 0): only the temporal band turns
    pos_t = pos.copy()
    pos_t[:, 1:] = 0.0
    y0 = np.asarray(rope_jit(x, pos_t))
    np.testing.assert_allclose(np.asarray(y0[..., 4:]), np.asarray(x[..., 4:]), atol=1e-6)
    assert np.abs(np.asarray(y0[..., :4] - x[..., :4])).max() > 1e-2
    np.testing.assert_array_equal(np.asarray(rope_jit(x, np.zeros((5, 3), np.float32))), np.asarray(x))


def test_rope_scores_depend_only_on_position_differences():
    dh = 12
    q = _rand(4, 6, 2, dh)
    k = _rand(5, 6, 2, dh)
    pq = np.random.default_rng(6).integers(0, 8, (6, 3)).astype(np.float32)
    pk = pq[::-1].copy()

    @jax.jit
    def scores(pos_q, pos_k):
        return jnp.einsum("lhd,shd->hls", nn.rope_nd(q, pos_q), nn.rope_nd(k, pos_k))

    base = np.asarray(scores(pq, pk))
    shift = np.asarray([[3.0, -2.0, 5.0]], np.float32)
    np.testing.assert_allclose(np.asarray(scores(pq + shift, pk + shift)), np.asarray(base), atol=1e-4)
    # shifting only the queries changes the relative positions, hence the scores
    assert np.abs(np.asarray(scores(pq + shift, pk)) - base).max() > 1e-2


# ---------------------------------------------------------------------------------------------------------------------
# Loss
# ---------------------------------------------------------------------------------------------------------------------
def _layer_norm_np(x, eps=1e-6):
    mu = x.mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(((x - mu) ** 2).mean(-1, keepdims=True) + eps)


@pytest.fixture(scope="module")
def batch():
    B, T, N, D = 2, 3, CFG.num_patches, CFG.embed_dim
    return {"z": _rand(8, B, T + 1, N, D), "s": _rand(9, B, T + 1, 7), "a": _rand(10, B, T, 7)}


def test_loss_hand_computed_with_zero_output_projection(params, batch):
    """proj.w = 0 -> every prediction is LN(proj.b) (normalize_output) -> L1 terms are known in closed form."""
    bias = np.linspace(-1.0, 2.0, CFG.embed_dim).astype(np.float32)
    p = dict(_analytic(params), proj={"w": np.zeros(params["proj"]["w"].shape, np.float32), "b": bias})
    value, metrics = jax.jit(wm.loss, static_argnums=1)(p, CFG, batch)
    pred = _layer_norm_np(bias)
    z = np.asarray(batch["z"])
    tf = np.abs(z[:, 1:] - pred).mean()
    ro = np.abs(z[:, 1 : CFG.rollout_steps + 1] - pred).mean()
    np.testing.assert_allclose(float(metrics["tf_loss"]), tf, rtol=1e-5)
    np.testing.assert_allclose(float(metrics["rollout_loss"]), ro, rtol=1e-5)
    s_data, a_data = np.asarray(batch["s"]), np.asarray(batch["a"])
    st = np.abs(s_data[:, :-1] + a_data - s_data[:, 1:]).mean()
    np.testing.assert_allclose(float(metrics["state_loss"]), st, rtol=1e-5)
    np.testing.assert_allclose(float(value), tf + ro + CFG.state_loss_weight * st, rtol=1e-5)
    std = z[:, 1:].reshape(-1, CFG.embed_dim).std(0)
    np.testing.assert_allclose(float(metrics["target_std_min"]), std.min(), rtol=1e-4)


def test_loss_switches_for_ablation(params, batch):
    cfg_tf = dataclasses.replace(CFG, rollout_loss=False)
    value, metrics = jax.jit(wm.loss, static_argnums=1)(params, cfg_tf, batch)
    np.testing.assert_allclose(float(value), float(metrics["tf_loss"] + metrics["state_loss"]), rtol=1e-6)
    assert float(metrics["rollout_loss"]) > 0  # still reported, not trained on
    with pytest.raises(ValueError):
        dataclasses.replace(CFG, teacher_forcing=False, rollout_loss=False)


# ---------------------------------------------------------------------------------------------------------------------
# Rollout
# ---------------------------------------------------------------------------------------------------------------------
def _iterated_predict(predict_fn, params, cfg, z0, s0, u):
    zs, ss = [z0], [s0]
    for i in range(u.shape[0]):
        z_next, s_next = predict_fn(params, cfg, np.stack(zs), np.stack(ss), u[: i + 1])
        zs.append(np.asarray(z_next[-1]))
        ss.append(np.asarray(s_next[-1]))
    return np.stack(zs[1:]), np.stack(ss[1:])


def test_rollout_equals_iterated_predict(params, predict_jit, rollout_jit, seq):
    z, s, u = seq
    z_hat, s_hat = map(np.asarray, rollout_jit(params, CFG, z[0], s[0], u))
    assert z_hat.shape == (H, CFG.num_patches, CFG.embed_dim) and s_hat.shape == (H, CFG.state_dim)
    z_ref, s_ref = _iterated_predict(predict_jit, params, CFG, z[0], s[0], u)
    np.testing.assert_allclose(np.asarray(z_hat), np.asarray(z_ref), atol=2e-5)
    np.testing.assert_allclose(np.asarray(s_hat), np.asarray(s_ref), atol=1e-5)
    assert np.abs(np.asarray(s_hat - (s[0] + np.cumsum(u, 0)))).max() > 1e-3  # the learned head is in use
    z_an, s_an = map(np.asarray, rollout_jit(_analytic(params), CFG, z[0], s[0], u))
    np.testing.assert_allclose(np.asarray(s_an), np.asarray(s[0] + np.cumsum(u, 0)), atol=1e-5)


def test_rollout_vmaps_over_candidates_without_recompiling(params, rollout_jit, seq):
    z, s, _ = seq
    K = 4
    u = _rand(11, K, H, CFG.action_dim)
    batched = jax.jit(jax.vmap(wm.rollout, in_axes=(None, None, None, None, 0)), static_argnums=1)
    out = np.asarray(batched(params, CFG, z[0], s[0], u))
    assert out.shape == (K, H, CFG.num_patches, CFG.embed_dim)
    for k in range(K):
        np.testing.assert_allclose(np.asarray(out[k]), np.asarray(rollout_jit(params, CFG, z[0], s[0], u[k])[0]),
                                   atol=1e-5)
    for i in range(3):
        batched(params, CFG, z[i], s[i], u + i)
    assert batched._cache_size() == 1
    assert rollout_jit._cache_size() == 1


def test_determinism(params, rollout_jit, seq):
    first = init_jit(jax.random.key(0), CFG)
    again = init_jit(jax.random.key(0), CFG)
    for a, b in zip(jax.tree_util.tree_leaves(first), jax.tree_util.tree_leaves(again)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    other = init_jit(jax.random.key(1), CFG)
    assert np.abs(np.asarray(other["embed_z"]["w"]) - np.asarray(first["embed_z"]["w"])).max() > 0
    z, s, u = seq
    r1 = rollout_jit(params, CFG, z[0], s[0], u)[0]
    r2 = rollout_jit(jax.tree_util.tree_map(np.array, params), CFG, z[0], s[0], u)[0]
    np.testing.assert_array_equal(np.asarray(r1), np.asarray(r2))


def test_rollout_runs_in_bf16(params, rollout_jit, seq):
    z, s, u = seq
    p16 = jax.tree_util.tree_map(lambda x: np.asarray(x).astype(jnp.bfloat16), params)
    out = jax.jit(wm.rollout, static_argnums=1)(p16, CFG, z[0], s[0], u)
    assert out.dtype == jnp.bfloat16
    ref = rollout_jit(params, CFG, z[0], s[0], u)[0]
    err = np.abs(np.asarray(out, np.float32) - np.asarray(ref))
    assert err.mean() < 0.05, err.mean()


def test_residual_predictor_starts_as_copy_last_and_matches_its_rollout(predict_jit, rollout_jit, seq):
    """``residual``: the output projection starts at zero, so the untrained predictor is exactly the copy-last
    baseline (up to the output layer norm); with a non-zero projection the KV-cached rollout still equals iterated
    teacher-forced prediction, and the prediction is z_t + the projection (checked against the non-residual head)."""
    cfg = dataclasses.replace(CFG, residual=True)
    z, s, u = seq
    z = np.asarray(jax.vmap(lambda x: nn.layer_norm(None, x))(z))  # latents are layer-normed, as the encoder's
    p = init_jit(jax.random.key(0), cfg)
    np.testing.assert_array_equal(np.asarray(p["proj"]["w"]), 0.0)
    z_tf, _ = predict_jit(p, cfg, z, s, u)
    np.testing.assert_allclose(np.asarray(z_tf), z, atol=1e-4)  # z_hat_{t+1} = z_t
    z_hat, _ = rollout_jit(p, cfg, z[0], s[0], u)
    np.testing.assert_allclose(np.asarray(z_hat), np.broadcast_to(z[0], z_hat.shape), atol=1e-4)
    p = dict(p, proj={"w": 0.3 * _rand(9, CFG.width, CFG.embed_dim), "b": 0.1 * _rand(10, CFG.embed_dim)})
    z_tf, _ = map(np.asarray, predict_jit(p, cfg, z, s, u))
    assert np.abs(z_tf - z).max() > 0.1
    plain = dataclasses.replace(cfg, residual=False, normalize_output=False)
    delta = np.asarray(predict_jit(p, plain, z, s, u)[0])  # the same hidden states through the bare projection
    np.testing.assert_allclose(z_tf, np.asarray(jax.vmap(lambda x: nn.layer_norm(None, x))(z + delta)), atol=1e-4)
    z_ref, _ = _iterated_predict(predict_jit, p, cfg, z[0], s[0], u)
    np.testing.assert_allclose(np.asarray(rollout_jit(p, cfg, z[0], s[0], u)[0]), np.asarray(z_ref), atol=2e-5)


def test_fused_attention_impl_matches_einsum_and_rejects_unknown(params, predict_jit, seq):
    """``attention_impl="xla"`` (jax.nn.dot_product_attention, the call "cudnn" makes on a GPU) gives the reference
    einsum attention's predictions, block-causal mask included; an unknown kernel is refused by name."""
    z, s, u = seq
    fused = dataclasses.replace(CFG, attention_impl="xla")
    ref, fz = (np.asarray(predict_jit(params, c, z, s, u)[0]) for c in (CFG, fused))
    np.testing.assert_allclose(fz, ref, atol=1e-5)
    # The mask still holds in the fused path: changing the last step's tokens leaves earlier outputs alone.
    z2 = z.copy()
    z2[-1] += 1.0
    fz2 = np.asarray(predict_jit(params, fused, z2, s, u)[0])
    np.testing.assert_array_equal(fz2[:-1], fz[:-1])
    assert np.abs(fz2[-1] - fz[-1]).max() > 1e-3
    with pytest.raises(ValueError, match="attention_impl 'flash'"):
        dataclasses.replace(CFG, attention_impl="flash")
    with pytest.raises(ValueError, match="attention impl 'flash'"):
        nn.attention(params["blocks"][0]["attn"], np.zeros((3, CFG.width), np.float32), num_heads=2, impl="flash")
