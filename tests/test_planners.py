"""Planners on a toy differentiable world with a known optimum (+ one shape test on tiny real jvf modules).

Toy world: z in R^{1x2}; z_{t+1} = z_t + A u_t[:2]; terminal = -||z_H - target||^2. Any chunk with
A sum_t u_t[:2] = target - z_0 is optimal (score 0); we test that the imagined z_H reaches the target.
"""
from __future__ import annotations

import dataclasses
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jvf import planners as P
from jvf.planners import cem, common, guided, select

H = 4
A = jnp.array([[1.0, 0.5], [0.0, 1.0]], jnp.float32)
Z0 = jnp.array([[0.1, -0.2]], jnp.float32)  # [N=1, D=2]
S0 = jnp.zeros((7,), jnp.float32)
TARGET = jnp.array([[0.7, -0.6]], jnp.float32)  # needs sum u[:2] = A^-1 (0.6, -0.4) = (0.8, -0.4)
OBS = {"z": Z0, "s": S0}
WIDE = (1.0,) * 7


def toy_rollout(p, z, s, u):  # z [1, 2], u [H, 7] -> [H, 1, 2]
    def step(zc, a):
        zn = zc + (p["A"] @ a[:2])[None]
        return zn, zn
    return jax.lax.scan(step, z, u)[1]


def toy_terminal(p, z, goal):  # -> []
    return -jnp.sum((z - goal) ** 2)


def toy_trajectory(p, z_hat, goal):
    return toy_terminal(p, z_hat[-1], goal)


def toy_propose(p, key, z, s):  # Gaussian centred at zero (optimum is 0.2,-0.1 per step), std 0.3 covers it
    return 0.3 * jax.random.normal(key, (H, 7))


def toy_guided_propose(p, key, z, s, guide_fn, num_steps, alpha, at_clean_estimate):
    """Noise-start gradient ascent u += alpha/S * g, with non-finite g -> 0; records the g used and the points."""
    u0 = toy_propose(p, key, z, s)

    def step(u, i):
        tau = i / num_steps
        g = jax.grad(guide_fn)(u, tau)
        g = jnp.where(jnp.all(jnp.isfinite(g)), g, 0.0)
        return u + alpha / num_steps * g, (u, g)

    u, (pts, gs) = jax.lax.scan(step, u0, jnp.arange(num_steps, dtype=jnp.float32))
    return u, {"grad": gs, "u_tau": pts, "num_nonfinite": jnp.int32(0)}


PARAMS = {"A": A}
MODELS = P.Models(PARAMS, toy_rollout, toy_terminal, toy_trajectory, toy_propose, toy_guided_propose)


def nan_near_target(p, z, goal):  # NaN for the best candidates (within 0.5 of the target)
    sc = toy_terminal(p, z, goal)
    return jnp.where(sc > -0.25, jnp.nan, sc)


def all_nan(p, z, goal):
    return jnp.full((), jnp.nan)


NAN_MODELS = P.Models(PARAMS, toy_rollout, nan_near_target, None, toy_propose, toy_guided_propose)
ALLNAN_MODELS = P.Models(PARAMS, toy_rollout, all_nan, None, toy_propose, toy_guided_propose)

CEM_T = P.CEMConfig(K=128, iterations=8, elites=16, init_std=0.3, xyz_clip=1.0, action_high=WIDE,
                    fix_rotation=True, objective="terminal", H=H, momentum_mean=0.1, momentum_std=0.1)
CEM_I = P.CEMConfig(K=128, iterations=8, elites=16, init_std=0.3, xyz_clip=1.0, action_high=WIDE,
                    objective="image", H=H)
SEL = P.SelectConfig(K=512, H=H)
GUI = P.GuidedConfig(K=4, H=H, num_steps=20, alpha_schedule=2.0)
KEY = jax.random.PRNGKey(0)


def z_final(u):
    return toy_rollout(PARAMS, Z0, S0, u)[-1]


def err(u):
    return float(jnp.linalg.norm(z_final(u) - TARGET))


@pytest.fixture(scope="module")
def runs():
    out = {}
    out["cem_t"] = cem.plan(CEM_T, MODELS, cem.init_state(CEM_T), OBS, TARGET, KEY)
    out["cem_i"] = cem.plan(CEM_I, MODELS, cem.init_state(CEM_I), OBS, TARGET, KEY)
    out["sel"] = select.plan(SEL, MODELS, {}, OBS, TARGET, KEY)
    out["gui"] = guided.plan(GUI, MODELS, {}, OBS, TARGET, KEY)
    return out


def test_action_bounds_match_envs():
    from envs import core
    np.testing.assert_allclose(np.asarray(common.ACTION_HIGH), core.ACTION_HIGH)


def test_cem_terminal_reaches_optimum(runs):
    chunk, state, info = runs["cem_t"]
    assert chunk.shape == (H, 7) and not bool(info["fallback"])
    assert err(chunk) < 0.05, err(chunk)
    assert np.all(np.asarray(chunk[:, 3:6]) == 0.0)  # fix_rotation
    assert info["scores"].shape == (CEM_T.K,) and info["predicted_values"].shape == (H,)
    np.testing.assert_allclose(info["predicted_values"][-1], toy_terminal(PARAMS, z_final(chunk), TARGET), rtol=1e-5)
    assert float(info["iteration_best"][-1]) >= float(info["iteration_best"][0])


def test_cem_image_objective_reaches_goal_latent(runs):
    chunk, _, info = runs["cem_i"]
    assert err(chunk) < 0.05, err(chunk)
    assert float(info["chosen_score"]) > -0.03


def test_cem_clips_xyz():
    cfg = P.CEMConfig(K=64, iterations=3, elites=8, init_std=0.3, xyz_clip=0.05, objective="terminal", H=H)
    chunk, _, _ = cem.plan(cfg, MODELS, cem.init_state(cfg), OBS, TARGET, KEY)
    assert float(jnp.max(jnp.abs(chunk[:, :3]))) <= 0.05 + 1e-7
    assert float(jnp.max(jnp.abs(chunk[:, 6]))) <= 1.0


def grip_rollout(p, z, s, u):  # z [1, 2], u [H, 7] -> [H, 1, 2]: only the gripper command moves z (its first entry)
    def step(zc, a):
        zn = zc + jnp.stack([a[6], 0.0])[None]
        return zn, zn
    return jax.lax.scan(step, z, u)[1]


def test_cem_defaults_are_vjepa2_ac_and_explore_the_gripper():
    """V-JEPA 2-AC's CEM starts the gripper's std at 1 (xyz at maxnorm 0.05), momenta 0.25/0.95 xyz, 0.15/0.15
    gripper. A world that needs gripper commands summing to 2 over H = 4 steps is solved in 2 iterations with those
    defaults, and is out of reach of the former single std of 0.05 with zero momenta."""
    d = P.CEMConfig()
    assert d.init_std == (0.05,) * 6 + (1.0,)
    assert d.momentum_mean == (0.25,) * 6 + (0.15,) and d.momentum_std == (0.95,) * 6 + (0.15,)
    assert P.CEMConfig(init_std=0.3).init_std == (0.3,) * 7  # one number broadcasts
    models = P.Models(PARAMS, grip_rollout, toy_terminal, toy_trajectory, toy_propose, toy_guided_propose)
    target = Z0 + jnp.array([[2.0, 0.0]])

    def final_err(**kw):
        cfg = P.CEMConfig(K=64, iterations=2, elites=8, objective="terminal", H=H, **kw)
        chunk, _, _ = cem.plan(cfg, models, cem.init_state(cfg), OBS, target, KEY)
        return float(jnp.linalg.norm(grip_rollout(PARAMS, Z0, S0, chunk)[-1] - target))

    assert final_err() < 0.3
    assert final_err(init_std=0.05, momentum_mean=0.0, momentum_std=0.0) > 1.5


def test_cem_momentum_blends_per_dimension():
    """One iteration: new mean = m * old + (1 - m) * elite mean, dimension by dimension (here xyz m = 0.5, others 0)."""
    m = (0.5, 0.5, 0.5, 0.0, 0.0, 0.0, 0.0)
    base = dict(K=32, iterations=1, elites=4, init_std=0.3, xyz_clip=1.0, action_high=WIDE, objective="terminal", H=H,
                momentum_std=0.0)
    cfg0, cfg1 = P.CEMConfig(momentum_mean=0.0, **base), P.CEMConfig(momentum_mean=m, **base)
    c0, _, _ = cem.plan(cfg0, MODELS, cem.init_state(cfg0), OBS, TARGET, KEY)
    c1, _, _ = cem.plan(cfg1, MODELS, cem.init_state(cfg1), OBS, TARGET, KEY)  # same key: same samples and elites;
    # the initial mean is zero, so xyz is halved and the rest is the elite fit
    np.testing.assert_allclose(np.asarray(c1[:, :3]), 0.5 * np.asarray(c0[:, :3]), atol=1e-6)
    np.testing.assert_allclose(np.asarray(c1[:, 6]), np.asarray(c0[:, 6]), atol=1e-6)


def test_cem_data_scaled_searches_within_the_data_bounds():
    """cem.data_scaled: init_std = the data's per-dimension std, bounds |mean| + 3 std cut at action_high, per
    dimension (xyz_clip None). The clip maps a far point onto those bounds, and the planned chunk keeps within them,
    though the toy optimum (0.2, -0.1 per step) lies beyond them."""
    mean = (0.0, 0.01, 0.0, 0.0, 0.0, 0.0, -0.02)
    std = (0.02, 0.001, 0.01, 0.005, 0.005, 0.05, 0.1)
    cfg = cem.data_scaled(P.CEMConfig(K=64, iterations=3, elites=8, objective="terminal", H=H), mean, std)
    hi = np.array([0.05, 0.013, 0.03, 0.015, 0.015, 0.15, 0.32])  # min(action_high, |mean| + 3 std)
    np.testing.assert_allclose(cfg.action_high, hi, rtol=1e-6)
    assert cfg.init_std == std and cfg.xyz_clip is None
    assert P.CEMConfig().xyz_clip == common.ACTION_HIGH[0]  # the V-JEPA 2-AC default is unchanged
    chunk, _, info = cem.plan(cfg, MODELS, cem.init_state(cfg), OBS, TARGET, KEY)
    far = np.asarray(cem._clip(cfg, jnp.asarray(hi, jnp.float32) * 10.0))  # rotation is fixed at 0
    np.testing.assert_allclose(far[[0, 1, 2, 6]], hi[[0, 1, 2, 6]], rtol=1e-6)
    assert np.all(np.abs(np.asarray(chunk)) <= hi + 1e-7)
    assert float(jnp.max(jnp.abs(chunk[:, 1]))) <= 0.013 + 1e-7  # y: bound 0.013, far below the xyz default 0.05
    assert np.isfinite(float(info["chosen_score"]))
    for bad, match in (((0.0,) * 7, "std > 0"), ((float("nan"),) * 7, "finite"), ((0.1,) * 3, "7 numbers")):
        with pytest.raises(ValueError, match=match):
            cem.data_scaled(cfg, mean, bad)
    with pytest.raises(ValueError, match="n_std"):
        cem.data_scaled(cfg, mean, std, n_std=0.0)
    with pytest.raises(ValueError, match="action_high must be > 0"):
        P.CEMConfig(action_high=(0.05,) * 6 + (0.0,))


def test_select_beats_prior_and_nears_optimum(runs):
    chunk, _, info = runs["sel"]
    assert err(chunk) < 0.2, err(chunk)
    assert err(chunk) < err(jnp.zeros((H, 7)))  # better than the proposer's centre
    assert int(info["chosen"]) == int(jnp.argmax(info["scores"]))
    np.testing.assert_allclose(info["chosen_score"], jnp.max(info["scores"]))


def test_select_softmax_temperature_is_valid():
    cfg = P.SelectConfig(K=64, H=H, temperature=0.01)
    chunk, _, info = select.plan(cfg, MODELS, {}, OBS, TARGET, KEY)
    assert 0 <= int(info["chosen"]) < 64 and np.isfinite(float(info["chosen_score"]))


def test_guided_reaches_optimum(runs):
    chunk, _, info = runs["gui"]
    assert err(chunk) < 0.05, err(chunk)
    assert info["guide_grad"].shape == (GUI.num_steps, H, 7)


def test_guided_candidate_batches_give_the_same_plan(runs):
    """candidate_batch runs the K guided samples in lax.map groups (bounded memory); the samples, scores and the
    chosen chunk are those of the single vmap."""
    chunk, _, info = runs["gui"]
    for b in (1, 2):
        c2, _, i2 = guided.plan(dataclasses.replace(GUI, candidate_batch=b), MODELS, {}, OBS, TARGET, KEY)
        np.testing.assert_allclose(np.asarray(i2["scores"]), np.asarray(info["scores"]), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(np.asarray(c2), np.asarray(chunk), rtol=1e-5, atol=1e-6)
        assert int(i2["chosen"]) == int(info["chosen"])
    cfg2 = dataclasses.replace(GUI, candidate_batch=2)  # the grouped path really runs: a scan over K/2 = 2 groups
    lengths = lambda c: set(re.findall(r"length=(\d+)", str(jax.make_jaxpr(  # noqa: E731
        lambda: guided.plan(c, MODELS, {}, OBS, TARGET, KEY))())))
    assert "2" in lengths(cfg2) and "2" not in lengths(GUI)
    with pytest.raises(ValueError, match="candidate_batch must divide"):
        dataclasses.replace(GUI, candidate_batch=3)


def test_guided_gradient_matches_finite_difference(runs):
    _, _, info = runs["gui"]
    guide_fn = jax.jit(guided.make_guide_fn(MODELS, "terminal", OBS, TARGET))
    u = np.asarray(info["guide_u_tau"][0], np.float64)
    g = np.asarray(info["guide_grad"][0])
    eps = 1e-3
    fd = np.zeros_like(u)
    for t in range(H):
        for j in range(7):
            d = np.zeros_like(u)
            d[t, j] = eps
            fp = float(guide_fn(jnp.asarray(u + d, jnp.float32), 0.0))
            fm = float(guide_fn(jnp.asarray(u - d, jnp.float32), 0.0))
            fd[t, j] = (fp - fm) / (2 * eps)
    np.testing.assert_allclose(g, fd, atol=2e-3)
    assert np.abs(g).max() > 0.1  # not trivially zero


def test_guide_fn_dims_and_disagreement_penalty():
    """guide_dims moves only the named action dimensions (same objective value, zero gradient elsewhere); the
    disagreement penalty enters the guidance objective exactly as it enters selection."""
    def rot_rollout(p, z, s, u):  # the rotation deltas u[:, 3:5] move z too, so "all" has gradient there
        return toy_rollout(p, z, s, u.at[:, :2].add(u[:, 3:5]))

    def spread(p, z, goal):  # a stand-in for the ensemble disagreement at the end state
        return jnp.sum(z ** 2)

    models = P.Models(PARAMS, rot_rollout, toy_terminal, None, toy_propose, toy_guided_propose, spread)
    u = 0.1 * jax.random.normal(KEY, (H, 7))
    g_all = jax.grad(guided.make_guide_fn(models, "terminal", OBS, TARGET))(u, 0.0)
    fn_xyz = guided.make_guide_fn(models, "terminal", OBS, TARGET, guide_dims="xyz")
    g_xyz = jax.grad(fn_xyz)(u, 0.0)
    assert np.abs(np.asarray(g_all[:, 3:5])).min() > 1e-3  # the rotation dims do matter here
    np.testing.assert_allclose(np.asarray(g_xyz[:, :3]), np.asarray(g_all[:, :3]), rtol=1e-6)
    assert np.all(np.asarray(g_xyz[:, 3:]) == 0.0)
    g_grip = jax.grad(guided.make_guide_fn(models, "terminal", OBS, TARGET, guide_dims="xyz_gripper"))(u, 0.0)
    assert np.all(np.asarray(g_grip[:, 3:6]) == 0.0)
    assert float(fn_xyz(u, 0.0)) == float(guided.make_guide_fn(models, "terminal", OBS, TARGET)(u, 0.0))
    lam = 0.7
    fn_pen = guided.make_guide_fn(models, "terminal", OBS, TARGET, disagreement_penalty=lam)
    z_end = rot_rollout(PARAMS, Z0, S0, u)[-1]
    np.testing.assert_allclose(float(fn_pen(u, 0.0)), float(toy_terminal(PARAMS, z_end, TARGET) - lam * spread(
        PARAMS, z_end, TARGET)), rtol=1e-6)
    ref = jax.grad(lambda v: toy_terminal(PARAMS, rot_rollout(PARAMS, Z0, S0, v)[-1], TARGET)
                   - lam * spread(PARAMS, rot_rollout(PARAMS, Z0, S0, v)[-1], TARGET))(u)
    np.testing.assert_allclose(np.asarray(jax.grad(fn_pen)(u, 0.0)), np.asarray(ref), rtol=1e-5, atol=1e-7)
    # the planner scores its candidates with the same penalised objective it guided with
    cfg = dataclasses.replace(GUI, disagreement_penalty=lam, guide_dims="xyz")
    chunk, _, info = guided.plan(cfg, models, {}, OBS, TARGET, KEY)
    c = int(info["chosen"])
    np.testing.assert_allclose(float(info["scores"][c]), float(fn_pen(chunk, 0.0)), rtol=1e-5)
    with pytest.raises(ValueError, match="guide_dims"):
        dataclasses.replace(GUI, guide_dims="rotation")
    with pytest.raises(ValueError, match="needs models.disagreement"):
        guided.make_guide_fn(MODELS, "terminal", OBS, TARGET, disagreement_penalty=1.0)


def test_guided_trust_radius_keeps_samples_near_their_prior_sample():
    """trust_radius r clips each guided sample to within r * ACTION_HIGH of the unguided sample from the same key:
    r = 0 is select exactly (same candidates, scores and choice); a small r binds (the toy guidance moves far)."""
    sel4 = P.SelectConfig(K=GUI.K, H=H)
    s_chunk, _, s_info = select.plan(sel4, MODELS, {}, OBS, TARGET, KEY)
    g_chunk, _, g_info = guided.plan(dataclasses.replace(GUI, trust_radius=0.0), MODELS, {}, OBS, TARGET, KEY)
    np.testing.assert_array_equal(np.asarray(g_info["scores"]), np.asarray(s_info["scores"]))
    np.testing.assert_array_equal(np.asarray(g_chunk), np.asarray(s_chunk))
    r = 0.5
    chunk, _, info = guided.plan(dataclasses.replace(GUI, trust_radius=r), MODELS, {}, OBS, TARGET, KEY)
    keys = jax.random.split(jax.random.split(KEY)[0], GUI.K)  # the planner's candidate keys
    u0 = np.asarray(toy_propose(PARAMS, keys[int(info["chosen"])], Z0, S0))  # [H, 7] the chosen one's prior sample
    bound = r * np.asarray(common.ACTION_HIGH)  # [7]
    dev = np.abs(np.asarray(chunk) - u0)
    assert np.all(dev <= bound + 1e-6)
    assert np.any(np.isclose(dev, bound, atol=1e-6))  # the clip is active, not trivially met
    assert err(chunk) < err(u0)  # guidance still improves on the prior sample inside the region
    with pytest.raises(ValueError, match="trust_radius must be"):
        dataclasses.replace(GUI, trust_radius=-0.1)
    no_prior = P.Models(PARAMS, toy_rollout, toy_terminal, None, None, toy_guided_propose)
    with pytest.raises(ValueError, match="needs models.propose"):
        guided.plan(dataclasses.replace(GUI, trust_radius=r), no_prior, {}, OBS, TARGET, KEY)


def test_guide_score_log_prob_scales_the_gradient_by_the_failure_probability():
    """guide_score 'log_prob' guides with log sigmoid(score): value log sigmoid(v), gradient sigmoid(-v) dv/du."""
    u = 0.1 * jax.random.normal(KEY, (H, 7))
    f_logit = guided.make_guide_fn(MODELS, "terminal", OBS, TARGET)
    f_lp = guided.make_guide_fn(MODELS, "terminal", OBS, TARGET, guide_score="log_prob")
    v = float(f_logit(u, 0.0))
    np.testing.assert_allclose(float(f_lp(u, 0.0)), np.log(1.0 / (1.0 + np.exp(-v))), rtol=1e-6)
    g, g_lp = np.asarray(jax.grad(f_logit)(u, 0.0)), np.asarray(jax.grad(f_lp)(u, 0.0))
    assert np.abs(g).max() > 0.1
    np.testing.assert_allclose(g_lp, g / (1.0 + np.exp(v)), rtol=1e-5, atol=1e-7)
    # selection still ranks by the score itself
    cfg = dataclasses.replace(GUI, guide_score="log_prob")
    chunk, _, info = guided.plan(cfg, MODELS, {}, OBS, TARGET, KEY)
    np.testing.assert_allclose(float(info["chosen_score"]), float(f_logit(chunk, 0.0)), rtol=1e-5)
    for bad, match in ((dict(guide_score="prob"), "guide_score must be"),
                       (dict(guide_score="log_prob", objective="image"), "needs objective 'terminal'")):
        with pytest.raises(ValueError, match=match):
            dataclasses.replace(GUI, **bad)
    with pytest.raises(ValueError, match="log_prob needs objective"):
        common.score_fn(MODELS, "trajectory", TARGET, log_prob=True)


def test_nan_candidates_never_chosen():
    chunk, _, info = select.plan(SEL, NAN_MODELS, {}, OBS, TARGET, KEY)
    sc = np.asarray(info["scores"])
    assert np.isnan(sc).any() and np.isfinite(sc).any()
    c = int(info["chosen"])
    assert np.isfinite(sc[c]) and not bool(info["fallback"])
    assert float(info["chosen_score"]) == np.nanmax(sc)
    assert float(toy_terminal(PARAMS, z_final(chunk), TARGET)) <= -0.25  # not from the NaN region
    # CEM: NaN elites are never used; still returns a finite, non-fallback mean
    cchunk, _, cinfo = cem.plan(CEM_T, NAN_MODELS, cem.init_state(CEM_T), OBS, TARGET, KEY)
    assert np.all(np.isfinite(np.asarray(cchunk)))


def test_all_nan_falls_back_to_hold():
    for plan_fn, cfg, st in ((select.plan, SEL, {}), (guided.plan, GUI, {}),
                             (cem.plan, CEM_T, cem.init_state(CEM_T))):
        chunk, _, info = plan_fn(cfg, ALLNAN_MODELS, st, OBS, TARGET, KEY)
        assert bool(info["fallback"]), type(cfg).__name__
        np.testing.assert_array_equal(np.asarray(chunk), np.zeros((H, 7)))
        assert int(info["chosen"]) == -1


def test_determinism_no_recompile_and_warm_start(runs):
    plan = P.make_planner(CEM_T)
    st0 = P.init_state(CEM_T)
    c1, st1, _ = plan(MODELS, st0, OBS, TARGET, KEY)
    n = cem.plan._cache_size()
    c2, _, _ = plan(MODELS, st0, OBS, TARGET, KEY)
    np.testing.assert_array_equal(np.asarray(c1), np.asarray(c2))
    # new key, new obs, warm state, new params: same program
    obs2 = {"z": Z0 + 0.05, "s": S0}
    models2 = P.Models({"A": A * 1.1}, *MODELS.tree_flatten()[1])
    c3, st3, _ = plan(models2, st1, obs2, TARGET, jax.random.PRNGKey(1))
    assert cem.plan._cache_size() == n
    # warm start: state holds the final mean shifted by one step, last row zero
    np.testing.assert_allclose(np.asarray(st1["mean"][:-1]), np.asarray(c1[1:]), atol=1e-6)
    np.testing.assert_array_equal(np.asarray(st1["mean"][-1]), np.zeros(7))
    s1, _, _ = select.plan(SEL, MODELS, {}, OBS, TARGET, KEY)
    m = select.plan._cache_size()
    s2, _, _ = select.plan(SEL, MODELS, {}, obs2, TARGET, jax.random.PRNGKey(3))
    assert select.plan._cache_size() == m
    np.testing.assert_array_equal(np.asarray(s1), np.asarray(runs["sel"][0]))


def test_bad_configs_and_shapes():
    with pytest.raises(ValueError):
        P.CEMConfig(K=4, elites=8)
    with pytest.raises(ValueError):
        P.CEMConfig(objective="nope")
    with pytest.raises(ValueError, match="init_std must be a number or 7"):
        P.CEMConfig(init_std=(0.1, 0.2))
    with pytest.raises(ValueError, match="momenta"):
        P.CEMConfig(momentum_std=(0.5,) * 6 + (1.0,))
    with pytest.raises(ValueError):
        P.SelectConfig(temperature=0.0)
    with pytest.raises(ValueError):
        P.GuidedConfig(num_steps=0)
    with pytest.raises(ValueError):
        select.plan(P.SelectConfig(K=4, H=H + 1), MODELS, {}, OBS, TARGET, KEY)  # propose returns H, not H+1
    with pytest.raises(ValueError):
        cem.plan(CEM_T, MODELS, cem.init_state(CEM_T), {"z": Z0[0], "s": S0}, TARGET, KEY)
    with pytest.raises(ValueError):
        P.make_planner("cem")


def test_real_jvf_models_shapes():
    from jvf import flow, value, world_model
    N, D, Hr = 4, 8, 4
    wcfg = world_model.WorldModelConfig(grid=(2, 2), embed_dim=D, width=16, depth=1, heads=2, max_steps=Hr)
    fcfg = flow.FlowConfig(H=Hr, z_tokens=N, z_dim=D, width=16, depth=1, heads=2)
    vcfg = value.ValueConfig(num_tokens=N, token_dim=D, horizon=Hr, td_horizon=2, width=16, heads=2, num_queries=2,
                             head_hidden=16, action_embed=4, ensemble_size=3, cql_num_samples=2)
    k1, k2, k3 = jax.random.split(KEY, 3)
    models = P.from_jvf(world_model.init(k1, wcfg), wcfg, value.init(k2, vcfg), vcfg, flow.init(k3, fcfg), fcfg,
                        flow_steps=2)
    obs = {"z": jax.random.normal(k1, (N, D)), "s": jnp.zeros((7,))}
    c = jax.random.normal(k2, (vcfg.text_dim,))
    chunk, _, info = select.plan(P.SelectConfig(K=4, H=Hr, disagreement_penalty=0.1), models, {}, obs, c, KEY)
    assert chunk.shape == (Hr, 7) and info["scores"].shape == (4,) and info["predicted_values"].shape == (Hr,)
    assert np.all(np.isfinite(np.asarray(info["scores"])))
    cc = P.CEMConfig(K=8, iterations=2, elites=2, objective="trajectory", H=Hr)
    chunk, st, info = cem.plan(cc, models, cem.init_state(cc), obs, c, KEY)
    assert chunk.shape == (Hr, 7) and st["mean"].shape == (Hr, 7) and np.isfinite(float(info["chosen_score"]))


def test_cem_disagreement_penalty_guards_against_an_overrated_region():
    """Oracle: the toy value has a false bump at TRAP, worth more than reaching TARGET, where the stand-in ensemble
    disagrees. Plain CEM converges on the bump; with the penalty (score - lam * disagreement, the score select ranks
    by) it reaches the target. The penalty is refused with the image objective, which has no value."""
    trap = jnp.array([[0.1, 0.4]], jnp.float32)  # true score there -1.36; with the bump +1.64, above TARGET's 0

    def bump(z):
        return jnp.exp(-jnp.sum((z - trap) ** 2) / 0.1)

    def overrated(p, z, goal):  # true score -||z - goal||^2 plus a false bump of height 3 at the trap
        return toy_terminal(p, z, goal) + 3.0 * bump(z)

    def spread(p, z, goal):  # the ensemble disagrees where the value is wrong
        return 4.0 * bump(z)

    models = P.Models(PARAMS, toy_rollout, overrated, None, toy_propose, toy_guided_propose, spread)
    for lam, near in ((0.0, trap), (1.0, TARGET)):
        cfg = dataclasses.replace(CEM_T, disagreement_penalty=lam)
        chunk, _, _ = cem.plan(cfg, models, cem.init_state(cfg), OBS, TARGET, KEY)
        d = float(jnp.linalg.norm(z_final(chunk) - near))
        assert d < 0.1, (lam, d, z_final(chunk))
    with pytest.raises(ValueError, match="needs a value objective"):
        dataclasses.replace(CEM_I, disagreement_penalty=1.0)
    with pytest.raises(ValueError, match="disagreement_penalty must be >= 0"):
        dataclasses.replace(CEM_T, disagreement_penalty=-1.0)
