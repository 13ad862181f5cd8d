"""Baseline B3 (planner "bc", ``jvf.policy``): the language-conditioned flow policy, behaviour-cloned from the
demonstrations, one chunk per plan with no ranking. Toy oracles for the policy and the planner; the closed loop and
the CLI on the tiny checkpoints (one episode, 4 actions per plan: one compiled MPC program serves both)."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tiny_baselines
from jvf import flow as flow_mod
from jvf import plan, planners, policy


def test_policy_follows_the_text():
    """Oracle: the demonstrations of text 0 are chunk A and of text 1 chunk B, in the same scene and state; the
    trained policy samples A for text 0 and B for text 1."""
    import optax

    prior = flow_mod.FlowConfig(H=4, z_tokens=2, z_dim=4, width=32, depth=1, heads=2)
    cfg = policy.config_for(prior)
    assert cfg.state_dim == 7 + 384
    k = jax.random.split(jax.random.key(0), 4)
    texts = jax.random.normal(k[0], (2, 384))
    texts = texts / jnp.linalg.norm(texts, axis=-1, keepdims=True)
    chunks = jnp.stack([jnp.full((4, 7), 0.03), jnp.full((4, 7), -0.03)])  # [2, H, 7]
    z, s = jnp.zeros((2, 4)), jnp.zeros(7)
    u_all = jnp.concatenate([chunks, chunks + 0.001])  # the action statistics: two clusters
    params = flow_mod.set_normalizer(flow_mod.init(k[1], cfg),
                                     policy.normalizer(np.asarray(u_all.reshape(-1, 7)), np.zeros((4, 7))))
    np.testing.assert_array_equal(np.asarray(params["norm"]["s_std"][7:]), np.ones(384))  # text dims: identity
    opt = flow_mod.freeze_norm(optax.adam(3e-3))
    state = opt.init(params)

    @jax.jit
    def step(params, state, key):
        i = jax.random.randint(key, (64,), 0, 2)
        batch = {"u": chunks[i], "z": jnp.broadcast_to(z, (64, 2, 4)),
                 "s": policy.policy_input(jnp.broadcast_to(s, (64, 7)), texts[i])}
        (v, _), g = jax.value_and_grad(flow_mod.loss, has_aux=True)(params, cfg, batch, jax.random.fold_in(key, 1))
        upd, state = opt.update(g, state, params)
        return optax.apply_updates(params, upd), state, v

    for t in range(500):
        params, state, v = step(params, state, jax.random.fold_in(k[2], t))
    for i in range(2):
        u = jax.vmap(lambda kk: policy.sample(params, cfg, kk, z, s, texts[i], 10))(jax.random.split(k[3], 8))
        err = float(jnp.mean(jnp.abs(u - chunks[i])))
        assert err < 0.01, (i, err)  # the two targets are 0.06 apart
    with pytest.raises(policy.PolicyError, match="391 dims"):
        policy.sample(params, cfg, k[3], z, s, texts[0][:10], 10)


def _toy_models(policy_fn):
    def rollout(p, z, s, u):  # z_hat_i = z + sum_{j<=i} u_j[0]
        return z[None] + jnp.cumsum(u[:, 0])[:, None, None]

    def terminal(p, z, c):
        return -jnp.sum(z ** 2)

    return planners.Models({}, rollout, terminal, None, None, None, None, policy_fn)


def test_bc_planner_runs_the_policy_chunk_and_scores_it_for_the_logs():
    def pol(p, key, z, s, c):  # the chunk is the text's first 7 numbers, H = 3 times
        return jnp.broadcast_to(c[:7], (3, 7))

    cfg = planners.BCConfig(H=3)
    fn = planners.make_planner(cfg)
    obs = {"z": jnp.ones((2, 2)), "s": jnp.zeros(7)}
    c = jnp.arange(384, dtype=jnp.float32) * 0.01
    chunk, st, info = fn(_toy_models(pol), planners.init_state(cfg), obs, c, jax.random.key(0))
    np.testing.assert_allclose(np.asarray(chunk), np.broadcast_to(np.asarray(c[:7]), (3, 7)))
    # u[:, 0] = c[0] = 0, so z_hat_H = z = ones [2, 2] and the score is -4; c[0] = 0.01 would give -sum(1.03^2)
    np.testing.assert_allclose(float(info["chosen_score"]), -4.0)
    assert info["scores"].shape == (1,) and int(info["chosen"]) == 0 and not bool(info["fallback"])
    assert info["predicted_values"].shape == (3,) and st == {}
    nan = _toy_models(lambda p, key, z, s, c: jnp.full((3, 7), jnp.nan))
    chunk, _, info = fn(nan, {}, obs, c, jax.random.key(0))
    assert bool(info["fallback"]) and np.array_equal(np.asarray(chunk), np.zeros((3, 7)))
    with pytest.raises(ValueError, match="K = 1"):
        planners.BCConfig(H=3, K=4)
    with pytest.raises(ValueError, match="models.policy"):
        fn(dataclasses.replace(_toy_models(pol), policy=None), {}, obs, c, jax.random.key(0))


@pytest.fixture(scope="module")
def b3(tiny_run, tmp_path_factory):
    ck, metrics = tiny_baselines.trained_copy(tiny_run, tmp_path_factory, "b3", policy.train,
                                              policy.PolicyTrainConfig(steps=20, batch=8))
    return (ck, metrics) + tiny_baselines.one_episode(ck, "bc", "B3 (MPC with the language-conditioned policy)")


def test_policy_train_writes_a_checkpoint_and_refuses_to_overwrite(b3, tiny_run):
    from jvf import checkpoint

    ck, metrics, _, _ = b3
    meta = checkpoint.read_meta(str(ck / policy.STAGE))
    assert meta["extra"]["provenance"]["command"] == "test" and meta["extra"]["data_digest"]
    assert np.isfinite(metrics["train"]["loss"]) and meta["config"]["fields"]["state_dim"] == 7 + 384
    with pytest.raises(policy.PolicyError, match="already holds"):
        policy.train(ck, tiny_run[0], tcfg=policy.PolicyTrainConfig(steps=1, batch=2), progress=False)
    assert checkpoint.read_meta(str(ck / policy.STAGE)) == meta


def test_bc_runs_the_policy_sample(b3):
    """Oracle: the executed chunk is policy.sample with the runner's key of that plan, the encoded frame, the state
    and the text's embedding."""
    from jvf import language

    _, _, runner, res = b3
    params, cfg = policy.load(b3[0])
    rec = res["records"][0]
    z = runner.agent.encoder.encode_batch(jnp.asarray(rec["frames"]))[0]  # [N, D]
    c = jnp.asarray(language.embed(res["texts"]), jnp.float32)[0]
    k_plan = jax.random.split(jax.random.key(3), 3)[2]  # Runner.run's plan key
    key = jax.random.split(jax.random.fold_in(k_plan, 0), 1)[0]
    u = policy.sample(params, cfg, key, z, jnp.asarray(rec["s"][0]), c, 10)
    np.testing.assert_allclose(rec["chunk"][0], np.asarray(u), rtol=1e-4, atol=1e-5)
    assert rec["scores"].shape == (1, 1) and int(rec["chosen"][0]) == 0


def test_bc_reads_the_language(b3):
    _, _, runner, res = b3
    other = runner.run(jax.random.key(3), 1, texts=["stack the red block on the blue block"])
    assert not np.allclose(other["records"][0]["chunk"], res["records"][0]["chunk"])


def test_bc_without_a_policy_is_a_clear_error(tiny_run, tmp_path, capsys):
    _, ckpt, _, _ = tiny_run
    argv = ["--env", "drawer", "--planner", "bc", "--checkpoints", str(ckpt.parent), "--log", str(tmp_path / "x.mcap")]
    assert plan.main(argv) != 0
    assert "no policy checkpoint" in capsys.readouterr().err and not (tmp_path / "x.mcap").exists()
    assert policy.main(["train", "--ckpt", str(tmp_path / "none"), "--data", str(tmp_path / "none")]) == 2
    assert "jvf.policy: error" in capsys.readouterr().err


def test_cli_bc_end_to_end(b3, tmp_path, capsys):
    from jvf import logs

    log = tmp_path / "b3.mcap"
    argv = ["--env", "drawer", "--planner", "bc", "--checkpoints", str(b3[0].parent), "--h", "4", "--max-steps", "4",
            "--log", str(log)]
    assert plan.main(argv) == 0
    ep = logs.read_log(log)
    assert ep.error is None and ep.info["planner"] == "bc" and len(ep.topic("/plan")) == 1
    assert logs.validate_schemas(ep) == []
