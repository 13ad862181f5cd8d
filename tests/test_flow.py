"""Tests for jvf.flow: the flow-matching action-chunk prior (tau=0 noise, tau=1 data; u_tau = tau u1 + (1-tau) u0)."""

from __future__ import annotations

import dataclasses
import inspect

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from jvf import flow

# Shapes test config: a chunk of 3 seven-dimensional actions, 4 patch tokens.
SMALL = flow.FlowConfig(H=3, action_dim=7, state_dim=7, z_tokens=4, z_dim=8, width=16, depth=1, heads=2, mlp_ratio=2.0)
# Bimodal 2-D test config: one two-dimensional action per chunk.
BI = flow.FlowConfig(H=1, action_dim=2, state_dim=2, z_tokens=2, z_dim=4, width=32, depth=1, heads=2, mlp_ratio=2.0)

MODE = np.array([2.0, 0.0], np.float32)  # the two modes are +MODE and -MODE (raw units)
MODE_STD = 0.2
MODE_RADIUS = 0.6  # a sample "is in a mode" when within this distance of its centre (3 mode standard deviations)
NUM_SAMPLES = 1000
SAMPLE_STEPS = 16


def _random_params(cfg, seed):
    """Parameters with flow.init's exact structure and shapes (from jax.eval_shape: nothing is compiled) filled
    with numpy random values. The real init is compiled once, for the bimodal model; every random op costs a
    separate XLA CPU compile, so the other tests use these."""
    shapes = jax.eval_shape(lambda: flow.init(jax.random.key(0), cfg))
    rng = np.random.default_rng(seed)
    params = jax.tree.map(lambda x: jnp.asarray(0.3 * rng.normal(size=x.shape), jnp.float32), shapes)
    return flow.set_normalizer(params, _norm_stats(cfg, seed))


def _bimodal_data_np(seed, n):
    """n chunks [n, 1, 2]: +MODE or -MODE with probability 1/2 each, plus isotropic N(0, MODE_STD^2) jitter.

    Drawn with numpy: on CPU every distinct jax.random op costs a separate XLA compile.
    """
    rng = np.random.default_rng(seed)
    sign = np.where(rng.random(n) < 0.5, 1.0, -1.0)
    return (sign[:, None] * MODE + MODE_STD * rng.normal(size=(n, 2))).astype(np.float32)[:, None, :]


def _mode_fractions(u):
    """u [K, 2] raw -> (fraction near +MODE, near -MODE, strictly between the two balls along the mode axis)."""
    u = np.asarray(u)
    plus = np.linalg.norm(u - MODE, axis=-1) < MODE_RADIUS
    minus = np.linalg.norm(u + MODE, axis=-1) < MODE_RADIUS
    between = np.abs(u[:, 0]) < MODE[0] - MODE_RADIUS
    return plus.mean(), minus.mean(), between.mean()


def _norm_stats(cfg, seed):
    rng = np.random.default_rng(seed)
    return {
        "mean": jnp.asarray(rng.normal(size=cfg.action_dim), jnp.float32),
        "std": jnp.asarray(rng.uniform(0.5, 2.0, size=cfg.action_dim), jnp.float32),
        "s_mean": jnp.asarray(rng.normal(size=cfg.state_dim), jnp.float32),
        "s_std": jnp.asarray(rng.uniform(0.5, 2.0, size=cfg.state_dim), jnp.float32),
    }


# --------------------------------------------------------------------------------------------------------------------
# Fixtures (module-scoped: each program is compiled once)
# --------------------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def small_params():
    return _random_params(SMALL, 0)


@pytest.fixture(scope="module")
def small_inputs():
    rng = np.random.default_rng(1)
    z = jnp.asarray(rng.normal(size=(SMALL.z_tokens, SMALL.z_dim)), jnp.float32)  # [N, D]
    s = jnp.asarray(rng.normal(size=(SMALL.state_dim,)), jnp.float32)  # [state_dim]
    u = jnp.asarray(rng.normal(size=(SMALL.H, SMALL.action_dim)), jnp.float32)  # [H, m]
    return z, s, u


@pytest.fixture(scope="module")
def trained():
    """Train the bimodal flow for a few hundred tiny steps with optax (one jitted step)."""
    init_key, step_key = jax.random.split(jax.random.key(42))
    steps, B = 600, 256
    data = _bimodal_data_np(43, steps * B).reshape(steps, B, BI.H, BI.action_dim)
    stats = flow.fit_normalizer(_bimodal_data_np(42, 4096))
    initial = jax.jit(flow.init, static_argnums=1)(init_key, BI)
    params = flow.set_normalizer(initial, stats)
    lr = optax.cosine_decay_schedule(3e-3, steps, alpha=0.1)
    tx = flow.freeze_norm(optax.adamw(lr, weight_decay=1e-2))  # decay would move unfrozen statistics
    opt_state = tx.init(params)
    z = jnp.zeros((B, BI.z_tokens, BI.z_dim))
    s = jnp.zeros((B, BI.state_dim))

    @jax.jit
    def train_step(params, opt_state, u, key):
        batch = {"u": u, "z": z, "s": s}  # the loss draws noise and tau from key itself
        (value, metrics), grads = jax.value_and_grad(flow.loss, has_aux=True)(params, BI, batch, key)
        updates, opt_state = tx.update(grads, opt_state, params)
        norm_grad = jnp.max(jnp.stack([jnp.max(jnp.abs(g)) for g in jax.tree.leaves(grads["norm"])]))
        return optax.apply_updates(params, updates), opt_state, value, norm_grad

    losses, norm_grads = [], []
    step_keys = jax.random.split(step_key, steps)
    for i in range(steps):
        params, opt_state, value, norm_grad = train_step(params, opt_state, data[i], step_keys[i])
        losses.append(float(value))
        norm_grads.append(float(norm_grad))
    return {"params": params, "initial": initial, "stats": stats, "losses": np.array(losses),
            "norm_grads": np.array(norm_grads)}


@pytest.fixture(scope="module")
def bimodal_noise():
    return jnp.asarray(np.random.default_rng(7).normal(size=(NUM_SAMPLES, BI.H, BI.action_dim)), jnp.float32)


@pytest.fixture(scope="module")
def bimodal_samples(trained, bimodal_noise):
    params = trained["params"]
    z = jnp.zeros((BI.z_tokens, BI.z_dim))
    s = jnp.zeros((BI.state_dim,))
    draw = jax.jit(jax.vmap(lambda n: flow.sample(params, BI, None, z, s, SAMPLE_STEPS, noise=n)))
    return np.asarray(draw(bimodal_noise))[:, 0]  # [K, 2]


# --------------------------------------------------------------------------------------------------------------------
# Config, normaliser, schedules
# --------------------------------------------------------------------------------------------------------------------
def test_config_is_hashable_and_validated():
    assert hash(SMALL) == hash(dataclasses.replace(SMALL)) and SMALL == dataclasses.replace(SMALL)
    with pytest.raises(dataclasses.FrozenInstanceError):
        SMALL.H = 4  # type: ignore[misc]
    with pytest.raises(ValueError):
        dataclasses.replace(SMALL, time_sampling="logit_normal")
    with pytest.raises(ValueError):
        dataclasses.replace(SMALL, width=18, heads=4)


def test_fit_and_set_normalizer():
    rng = np.random.default_rng(3)
    u = rng.normal(size=(50, 4, 3)).astype(np.float32) * np.array([1.0, 3.0, 0.0]) + np.array([0.5, -2.0, 7.0])
    stats = flow.fit_normalizer(u, np.ones((50, 2), np.float32))
    flat = u.reshape(-1, 3)
    np.testing.assert_allclose(stats["mean"], flat.mean(0), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(stats["std"][:2], flat.std(0)[:2], rtol=1e-5)
    assert float(stats["std"][2]) == pytest.approx(1e-3)  # a constant dimension is floored, not zero
    np.testing.assert_allclose(stats["s_mean"], [1.0, 1.0])
    identity = {"mean": jnp.zeros(3), "std": jnp.ones(3), "s_mean": jnp.zeros(2), "s_std": jnp.ones(2)}
    params = flow.set_normalizer({"norm": identity, "out": {}}, stats)  # only params["norm"] is read or replaced
    np.testing.assert_array_equal(params["norm"]["std"], stats["std"])
    x = flow.normalize(params, jnp.asarray(u))
    np.testing.assert_allclose(flow.denormalize(params, x), u, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError):
        flow.set_normalizer(params, {"mean": jnp.zeros(5)})
    with pytest.raises(KeyError):
        flow.set_normalizer(params, {"median": jnp.zeros(3)})


def test_beta_time_sampling_is_weighted_toward_noise():
    cfg = dataclasses.replace(SMALL, time_sampling="beta")
    tau = np.asarray(flow.sample_tau(jax.random.key(0), cfg, (200_000,)))
    assert tau.min() >= 0.0 and tau.max() <= 0.999
    # tau = 0.999 (1 - b), b ~ Beta(1.5, 1): E[tau] = 0.999 * 0.4; P(tau < 0.5) = 1 - (1 - 0.5 / 0.999)^1.5.
    assert tau.mean() == pytest.approx(0.999 * 0.4, abs=3e-3)
    assert (tau < 0.5).mean() == pytest.approx(1.0 - (1.0 - 0.5 / 0.999) ** 1.5, abs=5e-3)
    uni = np.asarray(flow.sample_tau(jax.random.key(0), dataclasses.replace(SMALL, time_sampling="uniform"), (200_000,)))
    assert uni.mean() == pytest.approx(0.5, abs=3e-3)


def test_alpha_schedules():
    taus = jnp.array([0.0, 0.25, 0.5, 1.0])
    np.testing.assert_allclose(flow.AlphaSchedule("constant", 2.0)(taus), [2.0] * 4)
    np.testing.assert_allclose(flow.AlphaSchedule("linear", 2.0)(taus), [0.0, 0.5, 1.0, 2.0])
    np.testing.assert_allclose(flow.AlphaSchedule("linear", 2.0, ramp_up=False)(taus), [2.0, 1.5, 1.0, 0.0])
    cos = 2.0 * 0.5 * (1 - np.cos(np.pi * np.asarray(taus)))
    np.testing.assert_allclose(flow.AlphaSchedule("cosine", 2.0)(taus), cos, atol=1e-6)
    with pytest.raises(ValueError):
        flow.AlphaSchedule("exponential")


# --------------------------------------------------------------------------------------------------------------------
# Velocity field and loss
# --------------------------------------------------------------------------------------------------------------------
def test_velocity_shape_conditioning_and_no_instruction(small_params, small_inputs):
    assert list(inspect.signature(flow.velocity).parameters) == ["params", "cfg", "u_tau", "tau", "z", "s"]
    z, s, u = small_inputs
    vel = jax.jit(lambda p, u, t, z, s: flow.velocity(p, SMALL, u, t, z, s))
    v = np.asarray(vel(small_params, u, 0.3, z, s))
    assert v.shape == (SMALL.H, SMALL.action_dim) and np.isfinite(v).all()
    # Every input conditions the field (random perturbations: a constant shift of a z token is invisible after its
    # LayerNorm, by design).
    rng = np.random.default_rng(2)
    du, dz, ds = (jnp.asarray(rng.normal(size=x.shape), jnp.float32) for x in (u, z, s))
    for other in (vel(small_params, u + du, 0.3, z, s), vel(small_params, u, 0.7, z, s),
                  vel(small_params, u, 0.3, z + dz, s), vel(small_params, u, 0.3, z, s + ds)):
        assert np.abs(np.asarray(other) - v).max() > 1e-4
    with pytest.raises(ValueError):
        flow.velocity(small_params, SMALL, u[:2], 0.3, z, s)


def test_loss_hand_computed(small_params, small_inputs):
    """Zeroed output weights make v == the output bias b (a constant): loss = mean((b - (u1 - u0))^2)."""
    z, s, _ = small_inputs
    B = 4
    rng = np.random.default_rng(5)
    u = jnp.asarray(rng.normal(size=(B, SMALL.H, SMALL.action_dim)) * 3.0, jnp.float32)
    noise = jnp.asarray(rng.normal(size=u.shape), jnp.float32)
    tau = jnp.asarray(rng.uniform(size=B), jnp.float32)
    batch = {"u": u, "z": jnp.broadcast_to(z, (B, *z.shape)), "s": jnp.broadcast_to(s, (B, *s.shape)),
             "noise": noise, "tau": tau}
    loss_fn = jax.jit(lambda p, k: flow.loss(p, SMALL, batch, k))
    norm = small_params["norm"]
    target = (np.asarray(u) - np.asarray(norm["mean"])) / np.asarray(norm["std"]) - np.asarray(noise)  # u1 - u0
    for bias in (np.zeros(SMALL.action_dim), rng.normal(size=SMALL.action_dim)):
        out = {"w": jnp.zeros_like(small_params["out"]["w"]), "b": jnp.asarray(bias, jnp.float32)}
        params = {**small_params, "out": out}
        value, metrics = loss_fn(params, jax.random.key(0))
        expected = np.mean((bias - target) ** 2)
        assert float(value) == pytest.approx(expected, rel=1e-5)
        assert float(metrics["target_sq"]) == pytest.approx(np.mean(target**2), rel=1e-5)
        assert float(metrics["tau_mean"]) == pytest.approx(float(tau.mean()), rel=1e-6)
    # With the real (non-zero) output layer the loss differs from the v == 0 value: the check above is not vacuous.
    value, metrics = loss_fn(small_params, jax.random.key(0))
    assert abs(float(value) - float(metrics["target_sq"])) > 1e-4


# --------------------------------------------------------------------------------------------------------------------
# ODE integration
# --------------------------------------------------------------------------------------------------------------------
def test_integrate_exact_on_straight_fields():
    x0 = jnp.array([[0.3, -1.2], [2.0, 0.5]])
    c = jnp.array([[1.0, 2.0], [-0.5, 0.25]])
    for method in ("euler", "midpoint"):
        x1 = flow.integrate(lambda x, t: c + 0.0 * x, x0, 7, method)
        np.testing.assert_allclose(x1, x0 + c, rtol=1e-6, atol=1e-6)
    # The conditional OT field toward one data point u1: v(x, tau) = (u1 - x) / (1 - tau). Along the straight path
    # it equals u1 - x0 (a constant), so Euler lands exactly on u1 for any number of steps.
    u1 = jnp.array([[5.0, -3.0], [0.1, 0.2]])
    for steps in (1, 3, 10):
        x1 = flow.integrate(lambda x, t: (u1 - x) / (1.0 - t), x0, steps, "euler")
        np.testing.assert_allclose(x1, u1, rtol=1e-5, atol=1e-5)


def test_integrate_linear_field_closed_form_and_order():
    lam, x0 = -1.5, jnp.array([1.0, -2.0])
    exact = np.exp(lam) * np.asarray(x0)
    errs = {"euler": [], "midpoint": []}
    for steps in (8, 16, 32):
        h = 1.0 / steps
        discrete = {"euler": (1 + lam * h) ** steps, "midpoint": (1 + lam * h + (lam * h) ** 2 / 2) ** steps}
        for method in errs:
            x1 = np.asarray(flow.integrate(lambda x, t: lam * x, x0, steps, method))
            np.testing.assert_allclose(x1, discrete[method] * np.asarray(x0), rtol=1e-5)  # the scheme, exactly
            errs[method].append(np.abs(x1 - exact).max())
    for method, order in (("euler", 1), ("midpoint", 2)):
        ratios = np.array(errs[method][:-1]) / np.array(errs[method][1:])
        np.testing.assert_allclose(ratios, 2.0**order, rtol=0.15)


def test_sample_integrates_injected_field_in_normalised_units(monkeypatch, small_params, small_inputs):
    """With v == c (normalised units) sampling from noise x0 must return mean + std * (x0 + c) in raw units."""
    z, s, _ = small_inputs
    c = jnp.arange(SMALL.H * SMALL.action_dim, dtype=jnp.float32).reshape(SMALL.H, SMALL.action_dim) / 10.0
    seen_taus = []

    def fake_velocity(params, cfg, u_tau, tau, z, s):
        seen_taus.append(tau)
        return c + 0.0 * u_tau

    monkeypatch.setattr(flow, "velocity", fake_velocity)
    noise = jnp.asarray(np.random.default_rng(3).normal(size=(SMALL.H, SMALL.action_dim)), jnp.float32)
    norm = small_params["norm"]
    for method in ("euler", "midpoint"):
        u = jax.jit(lambda p, n: flow.sample(p, SMALL, None, z, s, 5, noise=n, method=method))(small_params, noise)
        np.testing.assert_allclose(u, norm["mean"] + norm["std"] * (noise + c), rtol=1e-5, atol=1e-5)
    assert seen_taus, "sample did not call the module's velocity field"


def test_sample_determinism_and_no_recompilation(small_params, small_inputs):
    traces = []

    def draw(params, cfg, keys, z, s):
        traces.append(cfg)
        by_key = jax.vmap(lambda k: flow.sample(params, cfg, k, z, s, 4))(keys)
        by_noise = jax.vmap(
            lambda k: flow.sample(params, cfg, None, z, s, 4, noise=jax.random.normal(k, (cfg.H, cfg.action_dim)))
        )(keys)
        return by_key, by_noise

    draw = jax.jit(draw, static_argnums=1)
    z, s, _ = small_inputs
    keys_a = jax.random.split(jax.random.key(10), 10)
    keys_a, keys_b = keys_a[:5], keys_a[5:]
    a1, a1_noise = draw(small_params, SMALL, keys_a, z, s)
    a2, _ = draw(small_params, dataclasses.replace(SMALL), keys_a, z, s)  # an equal config: same program
    b, _ = draw(small_params, SMALL, keys_b, z + 0.5, s - 0.5)  # new values, same shapes: same program
    assert len(traces) == 1
    assert a1.shape == (5, SMALL.H, SMALL.action_dim) and np.isfinite(np.asarray(a1)).all()
    np.testing.assert_array_equal(np.asarray(a1), np.asarray(a2))  # bit-identical
    np.testing.assert_array_equal(np.asarray(a1), np.asarray(a1_noise))  # key -> noise is N(0, I) of shape [H, m]
    assert not np.allclose(np.asarray(a1), np.asarray(b))
    assert len({tuple(np.asarray(x).ravel().round(5)) for x in a1}) == 5  # distinct keys, distinct candidates


# --------------------------------------------------------------------------------------------------------------------
# Bimodal: the flow covers both modes; a single Gaussian does not
# --------------------------------------------------------------------------------------------------------------------
def test_init_and_training(trained):
    initial = trained["initial"]
    assert jax.tree.structure(initial) == jax.tree.structure(trained["params"])
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(initial))
    np.testing.assert_array_equal(initial["norm"]["mean"], np.zeros(BI.action_dim))  # identity until fitted
    np.testing.assert_array_equal(initial["norm"]["std"], np.ones(BI.action_dim))
    losses = trained["losses"]
    assert losses[-50:].mean() < 0.85 * losses[:10].mean()
    assert trained["norm_grads"].max() == 0.0  # stop_gradient: the statistics get no gradient
    for k, v in trained["stats"].items():
        np.testing.assert_array_equal(np.asarray(trained["params"]["norm"][k]), np.asarray(v))  # zero updates


def test_bimodal_flow_covers_both_modes_but_gaussian_does_not(bimodal_samples):
    plus, minus, between = _mode_fractions(bimodal_samples)
    assert 0.4 <= plus <= 0.6 and 0.4 <= minus <= 0.6, (plus, minus)
    assert plus + minus >= 0.85 and between <= 0.1, (plus, minus, between)  # about 0.9-0.96 and 0.02-0.06
    # A single Gaussian fit (mean and covariance of the data) puts most of its samples between the modes.
    data = _bimodal_data_np(9, 20_000)[:, 0]
    rng = np.random.default_rng(0)
    gauss = rng.multivariate_normal(data.mean(0), np.cov(data.T), size=20_000)
    g_plus, g_minus, g_between = _mode_fractions(gauss)
    assert g_plus + g_minus < 0.4, (g_plus, g_minus)  # about 0.29 for this geometry
    assert g_between > 0.45, g_between  # about 0.51: more than either the modes or the tails get
    assert g_between > g_plus + g_minus


# --------------------------------------------------------------------------------------------------------------------
# Guidance
# --------------------------------------------------------------------------------------------------------------------
TARGET = jnp.array([[2.0, 0.0]])  # the +MODE chunk, raw units


def _q_target(u, tau):
    return -jnp.sum(jnp.square(u - TARGET))


@pytest.mark.parametrize("at_clean_estimate", [False, True])
def test_guidance_moves_samples_toward_target_with_exact_gradient(trained, bimodal_noise, bimodal_samples,
                                                                  at_clean_estimate):
    params = trained["params"]
    z = jnp.zeros((BI.z_tokens, BI.z_dim))
    s = jnp.zeros((BI.state_dim,))
    alpha = flow.AlphaSchedule("constant", 2.0)
    guided = jax.jit(jax.vmap(lambda n: flow.sample_guided(
        params, BI, None, z, s, SAMPLE_STEPS, _q_target, alpha, noise=n, at_clean_estimate=at_clean_estimate)))
    u, info = guided(bimodal_noise)
    u2, _ = guided(bimodal_noise)
    np.testing.assert_array_equal(np.asarray(u), np.asarray(u2))  # deterministic
    assert int(info["num_nonfinite"].sum()) == 0
    u = np.asarray(u)[:, 0]
    d_guided = np.linalg.norm(u - np.asarray(TARGET), axis=-1)
    d_free = np.linalg.norm(bimodal_samples - np.asarray(TARGET), axis=-1)
    assert d_guided.mean() < 0.5 * d_free.mean(), (d_guided.mean(), d_free.mean())
    far = d_free > 1.0  # the unguided sample landed away from the target (in the other mode or between)
    assert far.mean() > 0.3 and (d_guided[far] < d_free[far]).mean() >= 0.99
    plus, _, _ = _mode_fractions(u)
    assert plus >= 0.95, plus  # the unguided flow puts about half its samples there

    # The gradient used inside equals a central finite difference of the objective (raw units) at the same point.
    def objective_of_raw_point(u_raw, tau):
        if not at_clean_estimate:
            return _q_target(u_raw, tau)
        x = flow.normalize(params, u_raw)
        x1_hat = x + (1.0 - tau) * flow.velocity(params, BI, x, tau, z, s)
        return _q_target(flow.denormalize(params, x1_hat), tau)

    eps = 1e-2
    basis = jnp.eye(BI.H * BI.action_dim).reshape(-1, BI.H, BI.action_dim)

    @jax.jit
    def value_and_fd_grad(u_raw, tau):  # u_raw [H, m] -> (Q [], central-difference dQ/du_raw [H, m])
        diff = jax.vmap(lambda e: objective_of_raw_point(u_raw + eps * e, tau)
                        - objective_of_raw_point(u_raw - eps * e, tau))(basis)
        return objective_of_raw_point(u_raw, tau), (diff / (2 * eps)).reshape(BI.H, BI.action_dim)

    for k in (0, 1, 2):  # candidates
        for i in (0, SAMPLE_STEPS // 2, SAMPLE_STEPS - 1):  # steps
            q, fd = value_and_fd_grad(info["u_tau"][k, i], i / SAMPLE_STEPS)
            np.testing.assert_allclose(np.asarray(info["grad"][k, i]), np.asarray(fd), rtol=2e-2, atol=2e-3)
            assert float(info["alpha"][k, i]) == 2.0
            assert float(info["q"][k, i]) == pytest.approx(float(q), rel=1e-4, abs=1e-4)


def test_guidance_units_schedule_and_nonfinite_gradients(monkeypatch, small_params, small_inputs):
    """v == 0 and a linear objective Q = <w, u>: the guided sample is analytic in both guidance spaces."""
    monkeypatch.setattr(flow, "velocity", lambda params, cfg, u_tau, tau, z, s: 0.0 * u_tau)
    z, s, _ = small_inputs
    S = 4
    dt = 1.0 / S
    taus = np.arange(S) / S
    w = jnp.asarray(np.random.default_rng(2).normal(size=(SMALL.H, SMALL.action_dim)), jnp.float32)
    noise = jnp.asarray(np.random.default_rng(4).normal(size=(SMALL.H, SMALL.action_dim)), jnp.float32)
    mean, std = (np.asarray(small_params["norm"][k]) for k in ("mean", "std"))
    start = mean + std * np.asarray(noise)  # the unguided result with v == 0

    def run(guide_fn, schedule, space="raw", method="euler"):
        fn = jax.jit(lambda p, n: flow.sample_guided(p, SMALL, None, z, s, S, guide_fn, schedule, noise=n, space=space,
                                                     method=method))
        u, info = fn(small_params, noise)
        return np.asarray(u), info

    linear_q = lambda u, tau: jnp.sum(w * u)  # noqa: E731
    ramp = flow.AlphaSchedule("linear", 3.0)
    total_alpha = float(np.sum(3.0 * taus) * dt)
    u, info = run(linear_q, ramp)  # raw space: u_raw += alpha * g * dtau with g = w exactly
    np.testing.assert_allclose(u, start + total_alpha * np.asarray(w), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(info["grad"]), np.broadcast_to(w, (S, *w.shape)), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(info["alpha"]), 3.0 * taus, rtol=1e-6)
    u, _ = run(linear_q, ramp, space="normalized")  # normalised space: u_raw += alpha * std^2 * g * dtau
    np.testing.assert_allclose(u, start + total_alpha * std**2 * np.asarray(w), rtol=1e-5, atol=1e-5)
    u, _ = run(linear_q, ramp, method="midpoint")  # midpoint evaluates alpha at tau_i + dtau / 2: the exact integral
    np.testing.assert_allclose(u, start + 1.5 * np.asarray(w), rtol=1e-5, atol=1e-5)
    u, _ = run(linear_q, lambda tau: 2.0 * tau**2)  # a plain callable schedule
    np.testing.assert_allclose(u, start + float(np.sum(2.0 * taus**2) * dt) * np.asarray(w), rtol=1e-5, atol=1e-5)

    # Non-finite gradients are replaced by zero and reported.
    u, info = run(lambda u, tau: jnp.sum(u) * jnp.nan, 1.0)
    np.testing.assert_allclose(u, start, rtol=1e-6, atol=1e-6)
    assert int(info["num_nonfinite"]) == S and bool(np.all(np.asarray(info["nonfinite"])))
    # Q = <w, u> / (tau - 0.5): the step at tau = 0.5 has an infinite gradient; the others are used as they are.
    u, info = run(lambda u, tau: jnp.sum(w * u) / (tau - 0.5), 1.0)
    np.testing.assert_array_equal(np.asarray(info["nonfinite"]), taus == 0.5)
    assert int(info["num_nonfinite"]) == 1
    coeff = float(sum(dt / (t - 0.5) for t in taus if t != 0.5))
    np.testing.assert_allclose(u, start + coeff * np.asarray(w), rtol=1e-5, atol=1e-5)
