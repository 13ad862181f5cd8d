"""Tests for jvf.value: shapes, hand-computed losses, learning, gradients, determinism, no recompilation.

XLA compilation dominates the cost of this file on a small CPU, so the checks share a handful of jitted programs
(each compiled once, module-scoped) instead of jitting every function separately; a trace counter proves that no
program compiles twice.
"""

from __future__ import annotations

import collections
import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from jvf import value as V

CFG = V.ValueConfig(
    num_tokens=8,
    token_dim=16,
    width=32,
    heads=2,
    num_queries=2,
    head_hidden=32,
    action_embed=8,
    ensemble_size=3,
    horizon=4,
    td_horizon=3,
    gamma=0.9,
    td_pessimism=0.5,
    cql_num_samples=5,
)
CFG_LOGIT = dataclasses.replace(CFG, td_space="logit", td_pessimism=0.0)
# Every objective switched on, for the config-driven ``loss``.
CFG_MIX = dataclasses.replace(CFG, bce_weight=1.0, q_rank_weight=0.25, v_rank_weight=0.5, td_weight=2.0)
E, N, D, H, M, A = CFG.ensemble_size, CFG.num_tokens, CFG.token_dim, CFG.horizon, CFG.cql_num_samples, CFG.action_dim
B = 4
T = CFG.td_horizon

TRACES: collections.Counter = collections.Counter()
# Test-only: these tiny programs run in milliseconds, but LLVM's optimisation passes made their CPU compilation take
# twice as long. Cheaper codegen for the programs of this file only (no global config is touched).
_FAST_COMPILE = (
    {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}
    if jax.default_backend() == "cpu"
    else None
)


def _jit(name):
    """jax.jit that counts how many times the function is traced (= compiled, for fixed shapes)."""

    def deco(fn):
        def traced(*args):
            TRACES[name] += 1
            return fn(*args)

        return jax.jit(traced, compiler_options=_FAST_COMPILE)

    return deco


# --------------------------------------------------------------------------------------------------------------------
# Shared data and programs
# --------------------------------------------------------------------------------------------------------------------
_rng = np.random.default_rng(1)
_c = _rng.normal(size=(B, CFG.text_dim)).astype(np.float32)
X = {
    "z": _rng.normal(size=(B, N, D)).astype(np.float32),
    "c": _c / np.linalg.norm(_c, axis=-1, keepdims=True),
    "s": _rng.normal(size=(B, CFG.state_dim)).astype(np.float32),
    "u": _rng.uniform(-1, 1, size=(B, H, A)).astype(np.float32),
    "u2": _rng.uniform(-1, 1, size=(B, H, A)).astype(np.float32),
    "u_ood": _rng.uniform(-1, 1, size=(B, M, H, A)).astype(np.float32),
    "z_hat": _rng.normal(size=(B, H, N, D)).astype(np.float32),
    "y": np.array([1.0, 0.0, 1.0, 0.0], np.float32),
    "mask": np.array([[1, 1, 0, 0], [0, 0, 1, 0], [1, 1, 1, 2]], np.float32),
}
ROLL_A = _rng.normal(size=(A, D)).astype(np.float32)
TOK_GAIN = np.linspace(0.5, 1.5, N, dtype=np.float32)


def rollout_fn(z, s, u):
    """Toy linear world model: z [N, D], s [7], u [H, 7] -> z_hat [H, N, D]."""
    drift = jnp.cumsum(u, axis=0) @ ROLL_A  # [H, D]
    return z[None] + TOK_GAIN[None, :, None] * drift[:, None, :] + 0.01 * jnp.sum(s)


def _batches(x):
    return {
        "bce": {"z": x["z"], "c": x["c"], "y": x["y"]},
        "q_rank": {"z": x["z"], "s": x["s"], "c": x["c"], "u_pos": x["u"], "u_neg": x["u2"]},
        "v_rank": {"z_pos": x["z"], "z_neg": x["z_hat"][:, 0], "c": x["c"]},
        "td": {k: x[k] for k in ("z", "s", "u", "c", "z_hat", "u_ood")},
    }


@_jit("init")
def init_j(key):
    return V.init(key, CFG)


@_jit("forward")
def forward_j(p, z, s, u, c, z_hat):
    """Every single-example head and score: z [N,D], s [7], u [H,7], c [384], z_hat [H,N,D]."""
    return {
        "value": V.value(p, CFG, z, c),
        "reward": V.reward(p, CFG, z, c),
        "q": V.q_value(p, CFG, z, s, u, c),
        "score": V.score(p, CFG, z, c),
        "traj": V.trajectory_score(p, CFG, z_hat, c),
        "target": V.td_target(p, CFG, z_hat[:T], c),
        "target_logit": V.td_target(p, CFG_LOGIT, z_hat[:T], c),
    }


@_jit("losses")
def losses_j(p, x):
    """Every loss on fixed inputs (random CQL chunks given as u_ood: no key)."""
    b = _batches(x)
    return {
        "bce": V.bce_loss(p, CFG, b["bce"]),
        "bce_masked": V.bce_loss(p, CFG, {**b["bce"], "mask": x["mask"]}),
        "q_rank": V.rank_loss(p, CFG, b["q_rank"]),
        "q_rank_swapped": V.rank_loss(p, CFG, {**b["q_rank"], "u_pos": x["u2"], "u_neg": x["u"]}),
        "v_rank": V.rank_loss(p, CFG, b["v_rank"]),
        "td": V.td_components(p, CFG, b["td"], jax.random.key(0)),
        "q_pos": jax.vmap(lambda z, s, u, c: V.q_value(p, CFG, z, s, u, c))(x["z"], x["s"], x["u"], x["c"]),
        "q_neg": jax.vmap(lambda z, s, u, c: V.q_value(p, CFG, z, s, u, c))(x["z"], x["s"], x["u2"], x["c"]),
        "v_pos": jax.vmap(lambda z, c: V.value(p, CFG, z, c))(x["z"], x["c"]),
        "v_neg": jax.vmap(lambda z, c: V.value(p, CFG, z, c))(x["z_hat"][:, 0], x["c"]),
    }


@_jit("loss")
def loss_j(p, x, key):
    """The config-driven total, with TD imagined through rollout_fn and CQL chunks drawn from key."""
    b = _batches(x)
    td = {k: x[k] for k in ("z", "s", "u", "c")}
    total, terms = V.loss(p, CFG_MIX, {**b, "td": td}, key, rollout_fn=rollout_fn)
    comps = V.td_components(p, CFG_MIX, td, key, rollout_fn=rollout_fn)
    return total, terms, comps


_TD_OPT = optax.adam(1e-2)


@_jit("td_step")
def td_step_j(p, opt_state, x):
    """One Adam step on td_loss (td + cql) over fixed data; returns (loss, grads, new params, new opt state)."""
    loss, g = jax.value_and_grad(lambda q: V.td_loss(q, CFG, _batches(x)["td"], jax.random.key(0)))(p)
    updates, opt_state = _TD_OPT.update(g, opt_state, p)
    return loss, g, optax.apply_updates(p, updates), opt_state


@pytest.fixture(scope="module")
def params():
    return init_j(jax.random.key(0))


@pytest.fixture(scope="module")
def fwd(params):
    return forward_j(params, X["z"][0], X["s"][0], X["u"][0], X["c"][0], X["z_hat"][0])


@pytest.fixture(scope="module")
def lossvals(params):
    return losses_j(params, X)


def _with_const_head(params, head: str, biases) -> dict:
    """Copy of params whose `head` output layer has zero weights and per-member bias `biases` [E]."""
    layers = list(params[head]["layers"])
    last = layers[-1]
    layers[-1] = {"w": jnp.zeros_like(last["w"]), "b": jnp.asarray(biases, jnp.float32).reshape(last["b"].shape)}
    return {**params, head: {"layers": layers}}


R_B, V_B, Q_B = np.array([-1.0, 0.0, 2.0]), np.array([1.5, -0.5, 0.0]), np.array([0.2, 1.0, -0.7])


@pytest.fixture(scope="module")
def const_params(params):
    """r, V and Q heads that ignore their inputs: known per-member constants R_B, V_B, Q_B."""
    p = _with_const_head(params, "reward", R_B)
    p = _with_const_head(p, "value", V_B)
    return _with_const_head(p, "q", Q_B)


def _softplus(x):
    return np.log1p(np.exp(x))


def _log_sigmoid(x):
    return -np.log1p(np.exp(-x))


def _sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


# --------------------------------------------------------------------------------------------------------------------
# Config, init, shapes
# --------------------------------------------------------------------------------------------------------------------
def test_config_validation_and_hashable():
    assert hash(CFG) == hash(dataclasses.replace(CFG)) and CFG == dataclasses.replace(CFG)
    for bad in ({"ensemble_size": 2}, {"td_horizon": H + 1}, {"td_space": "bogus"}, {"width": 33}, {"gamma": 0.0}):
        with pytest.raises(ValueError):
            dataclasses.replace(CFG, **bad)


def test_unknown_trunk_is_refused():
    with pytest.raises(ValueError, match="trunk must be one of"):
        dataclasses.replace(CFG, trunk="bogus")


def test_film_max_trunk_shapes_and_token_order_invariance():
    """The film_max trunk: feature width 3W, no attention-pooling weights, and (with the positional embedding zeroed)
    the same value for any order of the tokens -- every token goes through the same weights and is max/mean pooled."""
    cfg = dataclasses.replace(CFG, trunk="film_max")
    p = V.init(jax.random.key(0), cfg)
    assert cfg.feature_dim == 3 * cfg.width and "pool" not in p and "queries" not in p
    assert p["film"]["w"].shape == (E, cfg.text_dim, 2 * cfg.width)
    assert p["value"]["layers"][0]["w"].shape == (E, cfg.feature_dim, cfg.head_hidden)
    p0 = {**p, "pos": jnp.zeros_like(p["pos"])}
    perm = np.random.default_rng(3).permutation(N)
    v, v_perm = V.value(p0, cfg, X["z"][0], X["c"][0]), V.value(p0, cfg, X["z"][0][perm], X["c"][0])
    assert v.shape == (E,) and np.std(np.asarray(v)) > 0
    np.testing.assert_allclose(v_perm, v, rtol=1e-5, atol=1e-6)
    # ... and it does read the instruction and the tokens.
    assert not np.allclose(V.value(p0, cfg, X["z"][0], X["c"][1]), v, atol=1e-4)
    assert not np.allclose(V.value(p0, cfg, X["z"][1], X["c"][0]), v, atol=1e-4)


def test_init_is_a_stacked_ensemble_of_distinct_members(params):
    leaves = jax.tree_util.tree_leaves(params)
    assert leaves and all(x.shape[0] == E for x in leaves)
    w = np.asarray(params["value"]["layers"][0]["w"])
    assert w.shape == (E, CFG.feature_dim, CFG.head_hidden)
    assert not np.allclose(w[0], w[1]) and not np.allclose(w[1], w[2])
    # Fan-in scaled weights: std close to 1/sqrt(d_in) (truncated at 2 sigma: factor ~0.88).
    np.testing.assert_allclose(w.std() * math.sqrt(CFG.feature_dim), 0.88, rtol=0.1)


def test_head_shapes(params, fwd):
    for name in ("value", "reward", "q"):
        assert fwd[name].shape == (E,) and fwd[name].dtype == jnp.float32, name
        assert np.all(np.isfinite(fwd[name])), name
    for name in ("score", "traj", "target"):
        assert fwd[name].shape == (), name
    v = np.asarray(fwd["value"])
    assert np.std(v) > 0  # members disagree at init: the std is a real signal
    np.testing.assert_allclose(fwd["score"], v.mean(), rtol=1e-5)  # score = mean logit (no pessimism by default)


def test_batched_heads_match_single_example(params, fwd, lossvals):
    # losses_j vmaps the heads over the batch at the call site: [B, E], row 0 = the single-example result.
    assert lossvals["v_pos"].shape == (B, E) and lossvals["q_pos"].shape == (B, E)
    np.testing.assert_allclose(lossvals["v_pos"][0], fwd["value"], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(lossvals["q_pos"][0], fwd["q"], rtol=1e-5, atol=1e-6)


def test_ensemble_stats():
    x = jnp.array([[1.0, -2.0], [2.0, 0.0], [3.0, 2.0], [6.0, 4.0]])  # [E=4, 2]
    mean, std = V.ensemble_stats(x)
    np.testing.assert_allclose(mean, [3.0, 1.0])
    np.testing.assert_allclose(std, [math.sqrt(3.5), math.sqrt(5.0)], rtol=1e-6)


# --------------------------------------------------------------------------------------------------------------------
# Hand-computed losses
# --------------------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def const_losses(const_params):
    return losses_j(const_params, X)


def test_bce_hand_computed(const_losses):
    y = X["y"]
    per = _softplus(V_B[:, None]) - y[None] * V_B[:, None]  # [E, B] BCE of constant logits
    np.testing.assert_allclose(const_losses["bce"], per.mean(), rtol=1e-5)
    # Bootstrap mask: member 0 sees examples 0,1; member 1 only example 2; member 2 all, with weight 2 on example 3.
    mask = X["mask"]
    expected = np.mean([(mask[e] * per[e]).sum() / mask[e].sum() for e in range(E)])
    np.testing.assert_allclose(const_losses["bce_masked"], expected, rtol=1e-5)
    assert abs(expected - per.mean()) > 1e-2  # the mask matters here


def test_rank_losses_hand_computed(const_losses, lossvals):
    # Constant heads: zero preference margin -> log 2, for both the chunk (Q) and the state (V) ranking.
    np.testing.assert_allclose(const_losses["q_rank"], math.log(2.0), rtol=1e-6)
    np.testing.assert_allclose(const_losses["v_rank"], math.log(2.0), rtol=1e-6)
    # Real heads: -log sigmoid(Q+ - Q-) from q_value, averaged over members and batch.
    d = np.asarray(lossvals["q_pos"] - lossvals["q_neg"])  # [B, E]
    assert np.abs(d).max() > 1e-4
    np.testing.assert_allclose(lossvals["q_rank"], np.mean(-_log_sigmoid(d)), rtol=1e-4)
    # Swapping preferences: L(+,-) - L(-,+) = -mean(Q+ - Q-).
    np.testing.assert_allclose(lossvals["q_rank"] - lossvals["q_rank_swapped"], -d.mean(), rtol=1e-3, atol=1e-6)
    dv = np.asarray(lossvals["v_pos"] - lossvals["v_neg"])
    np.testing.assert_allclose(lossvals["v_rank"], np.mean(-_log_sigmoid(dv)), rtol=1e-4)


# Listwise instruction loss: 4 states, each under J = 3 instructions; row 2 has no success and is skipped.
LW_Y = np.array([[1, 0, 0], [0, 1, 1], [0, 0, 0], [0, 0, 1]], np.float32)
LW_C = np.stack([X["c"], np.roll(X["c"], 1, 0), np.roll(X["c"], 2, 0)], 1)  # [B, 3, 384]


@_jit("listwise")
def listwise_j(p, mask):
    b = {"z": X["z"], "c": LW_C, "y": LW_Y}
    logits = jax.vmap(lambda z, cs: jax.vmap(lambda c: V.value(p, CFG, z, c))(cs))(X["z"], LW_C)  # [B, 3, E]
    grid_grad = jax.grad(lambda q: sum(V.instruction_grid_losses(q, CFG, b)))(p)  # row 2 has no success
    return (V.v_listwise_loss(p, CFG, b), V.v_listwise_loss(p, CFG, dict(b, mask=mask)), logits,
            V.instruction_grid_losses(p, CFG, b), V.instruction_grid_losses(p, CFG, dict(b, mask=mask)), grid_grad)


def test_listwise_loss_hand_computed(params, const_params):
    # Constant V: the softmax over 3 instructions is uniform, so a row with k successes costs log(3 / k).
    mask = np.array([[1, 1, 0, 0], [0, 0, 1, 1], [1, 1, 1, 2]], np.float32)  # member 1: rows 2 (skipped) and 3
    lw, *_ = listwise_j(const_params, mask)
    np.testing.assert_allclose(lw, (2 * math.log(3.0) + math.log(1.5)) / 3, rtol=1e-6)
    # Real heads: -log sum_{j in succ} softmax_j V, per member over the rows with a success, then the member mean.
    lw, lw_masked, logits, (grid_bce, grid_lw), (gm_bce, gm_lw), grid_grad = listwise_j(params, mask)
    lg = np.moveaxis(np.asarray(logits, np.float64), -1, 0)  # [E, B, 3]
    assert np.ptp(lg, -1).max() > 1e-3  # the instructions score differently, so the softmax is not trivial
    lse = lambda a: np.log(np.exp(a).sum(-1))  # noqa: E731
    with np.errstate(divide="ignore"):  # log(0) = -inf in the rows without a success, which are skipped
        per = lse(lg) - lse(np.where(LW_Y[None] > 0, lg, -np.inf))  # [E, B], inf where no success
    rows = LW_Y.any(-1)
    np.testing.assert_allclose(lw, per[:, rows].mean(), rtol=1e-5)
    m = mask * rows[None]
    expected = np.mean([(m[e] * np.where(rows, per[e], 0)).sum() / m[e].sum() for e in range(E)])
    assert abs(expected - lw) > 1e-3  # the mask matters here
    np.testing.assert_allclose(lw_masked, expected, rtol=1e-5)
    # One pass of the logits for both losses: the listwise loss above, and BCE over all B x 3 (state, text) pairs.
    np.testing.assert_allclose(grid_lw, per[:, rows].mean(), rtol=1e-5)
    bce = np.maximum(lg, 0) - lg * LW_Y[None] + np.log1p(np.exp(-np.abs(lg)))  # [E, B, 3]
    np.testing.assert_allclose(grid_bce, bce.mean(), rtol=1e-5)
    # With a per-member state mask: every instruction of a state takes its state's weight; listwise as masked above.
    np.testing.assert_allclose(gm_lw, expected, rtol=1e-5)
    gm = np.mean([(mask[e][:, None] * bce[e]).sum() / (3 * mask[e].sum()) for e in range(E)])
    assert abs(gm - bce.mean()) > 1e-4  # the mask matters here too
    np.testing.assert_allclose(gm_bce, gm, rtol=1e-5)
    leaves = jax.tree_util.tree_leaves(grid_grad)  # finite through the row without a success, and not all zero
    assert all(np.isfinite(np.asarray(g)).all() for g in leaves) and max(float(np.abs(g).max()) for g in leaves) > 0


def test_rank_loss_needs_pairs(params):
    with pytest.raises(KeyError):
        V.rank_loss(params, CFG, {"z": X["z"], "c": X["c"]})


def _returns(T_, r, v, g=CFG.gamma):
    """Closed form of sum_{i=1..T} g^{i-1} r + g^T v for constant r, v."""
    return r * (1 - g**T_) / (1 - g) + g**T_ * v


def test_td_target_and_trajectory_score_closed_form(const_params):
    f = forward_j(const_params, X["z"][0], X["s"][0], X["u"][0], X["c"][0], X["z_hat"][0])
    G = _returns(T, _sigmoid(R_B), _sigmoid(V_B))  # prob space: per-member discounted return
    np.testing.assert_allclose(f["target"], G.mean() - CFG.td_pessimism * G.std(), rtol=1e-5)
    np.testing.assert_allclose(f["target_logit"], _returns(T, R_B, V_B).mean(), rtol=1e-5)
    # trajectory_score spans the whole imagined horizon H, no pessimism by default.
    np.testing.assert_allclose(f["traj"], _returns(H, _sigmoid(R_B), _sigmoid(V_B)).mean(), rtol=1e-5)


def test_td_loss_closed_form(const_losses):
    G = _returns(T, _sigmoid(R_B), _sigmoid(V_B))
    target = G.mean() - CFG.td_pessimism * G.std()
    td = const_losses["td"]
    np.testing.assert_allclose(td["target"], np.full(B, target), rtol=1e-5)
    np.testing.assert_allclose(td["td"], np.mean((Q_B - target) ** 2), rtol=1e-5)
    # The conservative term vanishes exactly when Q ignores the chunk.
    assert td["q_ood"].shape == (E, B, M)
    np.testing.assert_allclose(td["cql"], 0.0, atol=1e-5)


def test_loss_combines_selected_objectives_and_rollout_fn(params, lossvals):
    total, terms, comps = loss_j(params, X, jax.random.key(5))
    assert set(terms) == {"bce", "q_rank", "v_rank", "td"}
    for name in ("bce", "q_rank", "v_rank"):
        np.testing.assert_allclose(terms[name], lossvals[name], rtol=1e-5)
    w = CFG_MIX
    np.testing.assert_allclose(terms["td"], comps["td"] + w.cql_weight * comps["cql"], rtol=1e-5)
    expected = w.bce_weight * terms["bce"] + w.q_rank_weight * terms["q_rank"] + w.v_rank_weight * terms["v_rank"]
    np.testing.assert_allclose(total, expected + w.td_weight * terms["td"], rtol=1e-5)
    # TD through rollout_fn equals TD on the precomputed rollout (the td term does not involve the CQL chunks).
    z_hat = np.asarray(jax.vmap(rollout_fn)(X["z"], X["s"], X["u"]))
    pre = losses_j(params, {**X, "z_hat": z_hat})["td"]
    np.testing.assert_allclose(comps["td"], pre["td"], rtol=1e-5)
    np.testing.assert_allclose(comps["target"], pre["target"], rtol=1e-5)
    with pytest.raises(KeyError):  # selected objective without a batch
        V.loss(params, CFG_MIX, {"bce": _batches(X)["bce"]}, jax.random.key(0))
    with pytest.raises(ValueError):  # nothing selected
        V.loss(params, dataclasses.replace(CFG, bce_weight=0.0), {}, jax.random.key(0))
    with pytest.raises(KeyError):  # TD with neither z_hat nor rollout_fn
        V.td_loss(params, CFG, {k: X[k] for k in ("z", "s", "u", "c")}, jax.random.key(0))


def test_td_stops_target_gradient_and_cql_lifts_data_chunks(params):
    opt_state = _TD_OPT.init(params)
    loss0, g, p, opt_state = td_step_j(params, opt_state, X)
    # The r and V heads appear only in the bootstrap target: stop-gradient leaves them exactly untouched.
    for head in ("reward", "value"):
        assert all(np.all(np.asarray(x) == 0) for x in jax.tree_util.tree_leaves(g[head])), head
    assert any(np.abs(np.asarray(x)).max() > 0 for x in jax.tree_util.tree_leaves(g["q"]))
    before = losses_j(params, X)["td"]
    for _ in range(20):
        loss, _, p, opt_state = td_step_j(p, opt_state, X)
    after = losses_j(p, X)["td"]
    assert float(loss) < float(loss0)
    # cql = softmax over random chunks of Q - Q(data chunk): training lifts data chunks above random ones.
    assert float(after["cql"]) < float(before["cql"]) - 0.5
    assert float(after["q_data"].mean()) > float(after["q_ood"].max(-1).mean())


# --------------------------------------------------------------------------------------------------------------------
# Learning: which of 4 instructions does the scene satisfy?
# --------------------------------------------------------------------------------------------------------------------
def _synthetic(rng, n, instr, codes):
    """One token (at a random position) carries the code of the satisfied instruction j; the rest is noise.
    Half the pairs use c_j (y = 1), the rest a random instruction (y = 1 iff it happens to be j)."""
    j = rng.integers(0, 4, n)
    i = np.where(rng.random(n) < 0.5, j, rng.integers(0, 4, n))
    z = rng.normal(size=(n, N, D)).astype(np.float32)
    z[np.arange(n), rng.integers(0, N, n)] = codes[j] + 0.1 * rng.normal(size=(n, D))
    return {"z": z, "c": instr[i], "y": (i == j).astype(np.float32)}, j


@pytest.mark.parametrize("trunk", ["attention", "film_max"])
def test_bce_learns_instruction_conditioned_success(trunk):
    cfg = dataclasses.replace(CFG, trunk=trunk)
    rng = np.random.default_rng(0)
    instr = rng.normal(size=(4, CFG.text_dim)).astype(np.float32)
    instr /= np.linalg.norm(instr, axis=1, keepdims=True)  # unit "MiniLM" vectors
    codes = 2.0 * rng.normal(size=(4, D)).astype(np.float32)
    steps, bs = 200, 32
    train, _ = _synthetic(rng, steps * bs, instr, codes)
    train = {k: v.reshape(steps, bs, *v.shape[1:]) for k, v in train.items()}
    test, j_test = _synthetic(rng, 256, instr, codes)
    opt = optax.adam(3e-3)

    @_jit("fit_and_score")
    def fit_and_score(key, train, z_test, c_test):
        def step(carry, b):
            p, o = carry
            loss, g = jax.value_and_grad(V.bce_loss)(p, cfg, b)
            up, o = opt.update(g, o, p)
            return (optax.apply_updates(p, up), o), loss

        p = V.init(key, cfg)
        (p, _), losses = jax.lax.scan(step, (p, opt.init(p)), train)
        score = jax.vmap(lambda z, c: V.score(p, cfg, z, c))
        pair_scores = score(z_test, c_test)  # [n]
        all_scores = jax.vmap(lambda z: jax.vmap(lambda c: V.score(p, cfg, z, c))(instr))(z_test)  # [n, 4]
        return losses, pair_scores, all_scores

    losses, sc, all_sc = map(np.asarray, fit_and_score(jax.random.key(42), train, test["z"], test["c"]))
    assert losses[-10:].mean() < 0.3 * losses[:10].mean()
    y = test["y"].astype(bool)
    auc = (sc[y][:, None] > sc[~y][None]).mean()
    assert auc > 0.95
    assert (all_sc.argmax(1) == j_test).mean() > 0.95  # the satisfied instruction ranks first


# --------------------------------------------------------------------------------------------------------------------
# Gradients w.r.t. the chunk (guided sampling; CEM through the world model)
# --------------------------------------------------------------------------------------------------------------------
EPS = 1e-2


@_jit("chunk_grads")
def chunk_grads_j(p, z, s, u, c, dirs):
    """Analytic and central-difference directional derivatives along dirs [K, H, 7] of mean Q and of
    trajectory_score through the linear rollout."""
    fq = lambda uu: jnp.mean(V.q_value(p, CFG, z, s, uu, c))  # noqa: E731
    ft = lambda uu: V.trajectory_score(p, CFG, rollout_fn(z, s, uu), c)  # noqa: E731
    out = {}
    for name, f in (("q", fq), ("traj", ft)):
        g = jax.grad(f)(u)
        fd = jax.vmap(lambda d: (f(u + EPS * d) - f(u - EPS * d)) / (2 * EPS))(dirs)
        out[name] = (g, jnp.einsum("kha,ha->k", dirs, g), fd)
    return out


def test_chunk_gradients_match_finite_differences(params):
    dirs = np.random.default_rng(3).normal(size=(4, H, A)).astype(np.float32)
    dirs /= np.linalg.norm(dirs.reshape(4, -1), axis=1)[:, None, None]
    out = chunk_grads_j(params, X["z"][0], X["s"][0], X["u"][0], X["c"][0], dirs)
    for name, (g, an, fd) in out.items():
        g_norm = float(np.linalg.norm(g))
        assert np.all(np.isfinite(g)) and g_norm > 1e-4, name
        # Unit directions: |error| must be small next to the gradient's norm, whatever each projection is.
        np.testing.assert_allclose(fd, an, rtol=2e-2, atol=2e-2 * g_norm, err_msg=name)
    # Along the gradient itself the directional derivative is |g|: check it too, with a tight relative tolerance.
    for name in ("q", "traj"):
        g = np.asarray(out[name][0])
        d = (g / np.linalg.norm(g))[None]
        _, an, fd = chunk_grads_j(params, X["z"][0], X["s"][0], X["u"][0], X["c"][0], np.repeat(d, 4, 0))[name]
        np.testing.assert_allclose(fd, an, rtol=2e-2, err_msg=name)
        np.testing.assert_allclose(an, np.linalg.norm(g), rtol=1e-4, err_msg=name)


# --------------------------------------------------------------------------------------------------------------------
# Determinism and compilation
# --------------------------------------------------------------------------------------------------------------------
def test_determinism(params):
    again = init_j(jax.random.key(0))
    for x, y in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(again)):
        assert np.asarray(x).tobytes() == np.asarray(y).tobytes()
    other = init_j(jax.random.key(1))
    assert not np.allclose(params["value"]["layers"][0]["w"], other["value"]["layers"][0]["w"])
    l1, l2, l3 = (loss_j(params, X, jax.random.key(k))[0] for k in (9, 9, 10))
    assert np.asarray(l1).tobytes() == np.asarray(l2).tobytes()
    assert float(l1) != float(l3)  # the key drives the random CQL chunks


def test_no_recompilation(params, const_params):
    x2 = {k: v + np.float32(0.5) for k, v in X.items()}  # new values, same shapes
    for p in (params, const_params):  # new parameter values of the same structure
        forward_j(p, x2["z"][1], x2["s"][1], x2["u"][1], x2["c"][1], x2["z_hat"][1])
        losses_j(p, x2)
        loss_j(p, x2, jax.random.key(3))
    init_j(jax.random.key(7))
    for name in ("init", "forward", "losses", "loss"):
        assert TRACES[name] == 1, (name, TRACES[name])
