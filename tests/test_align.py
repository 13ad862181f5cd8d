"""Baseline B2 (planner "cem-lang", ``jvf.align``): a language-to-latent aligner trained by regression to the latent of
the first frame in which an instruction holds, then V-JEPA 2-AC's image-goal CEM to the predicted latent.

The aligner is trained on the tiny pipeline run's dataset into a copy of its checkpoint directory; the Runner uses
the B1 test's program shapes (one episode, K = 4, 4 actions per plan), so the compilation cache serves both."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tiny_baselines
from jvf import align, mpc, plan


def test_goal_pairs_take_the_first_valid_success_step():
    success = np.zeros((2, 6, 3), bool)  # [E, T+1, J]
    success[0, 2:, 1] = True  # holds from step 2
    success[0, 5, 2] = True  # holds only past episode 0's valid end (4)
    success[1, 3, 0] = success[1, 1, 0] = True  # holds at steps 1 and 3: the first counts
    pairs = align.goal_pairs(success, np.array([4, 5]))
    assert sorted(map(tuple, pairs.tolist())) == [(0, 1, 2), (1, 0, 1)]
    assert align.goal_pairs(np.zeros((1, 3, 2), bool), np.array([2])).shape == (0, 3)


def test_aligner_starts_as_copy_and_rejects_wrong_shapes():
    cfg = align.AlignConfig(num_tokens=4, embed_dim=8, width=16, depth=1, heads=2)
    params = align.init(jax.random.key(0), cfg)
    z = jax.random.normal(jax.random.key(1), (4, 8))
    c = jax.random.normal(jax.random.key(2), (384,))
    np.testing.assert_array_equal(np.asarray(align.apply(params, cfg, z, c)), np.asarray(z))  # head starts at 0
    with pytest.raises(align.AlignError, match=r"z \[4, 8\]"):
        align.apply(params, cfg, z[:3], c)
    with pytest.raises(ValueError, match="multiple of heads"):
        align.AlignConfig(width=10, heads=4)


def test_aligner_fits_a_text_dependent_goal():
    """Oracle: the goal is z + a shift that depends on which of two texts is given; the trained aligner recovers it
    for both texts and beats the copy baseline by far."""
    import optax

    cfg = align.AlignConfig(num_tokens=4, embed_dim=8, width=32, depth=1, heads=2)
    k = jax.random.split(jax.random.key(0), 4)
    texts = jax.random.normal(k[0], (2, 384))
    shift = jax.random.normal(k[1], (2, 4, 8))  # the goal of text i is z + shift[i]
    params = align.init(k[2], cfg)
    loss = align.loss_fn(cfg)
    opt = optax.adam(3e-3)
    state = opt.init(params)

    @jax.jit
    def step(params, state, key):
        k_z, k_i = jax.random.split(key)
        z = jax.random.normal(k_z, (32, 4, 8))
        i = jax.random.randint(k_i, (32,), 0, 2)
        batch = {"z_t": z, "c": texts[i], "z_g": z + shift[i]}
        (v, m), g = jax.value_and_grad(loss, has_aux=True)(params, batch, key)
        upd, state = opt.update(g, state, params)
        return optax.apply_updates(params, upd), state, m

    for t in range(600):
        params, state, m = step(params, state, jax.random.fold_in(k[3], t))
    z = jax.random.normal(jax.random.key(9), (4, 8))
    for i in range(2):
        err = float(jnp.mean(jnp.abs(align.apply(params, cfg, z, texts[i]) - (z + shift[i]))))
        assert err < 0.1 * float(jnp.mean(jnp.abs(shift[i]))), (i, err)
    assert float(m["l1"]) < 0.2 * float(m["copy_l1"])


@pytest.fixture(scope="module")
def b2(tiny_run, tmp_path_factory):
    ck, metrics = tiny_baselines.trained_copy(tiny_run, tmp_path_factory, "b2", align.train,
                                              align.AlignTrainConfig(steps=30, batch=8))
    return (ck, metrics) + tiny_baselines.one_episode(ck, "cem-lang", "B2 (aligned goal latents; image-objective MPC)")


def test_align_train_writes_a_checkpoint_with_provenance_and_refuses_to_overwrite(b2, tiny_run):
    from jvf import checkpoint

    ck, metrics, _, _ = b2
    meta = checkpoint.read_meta(str(ck / align.STAGE))
    assert meta["extra"]["provenance"]["command"] == "test" and meta["extra"]["goal_pairs"] > 0
    assert meta["extra"]["data_digest"] and np.isfinite(metrics["train"]["l1"])
    if "heldout" in metrics and "t0" in metrics["heldout"]:
        h = metrics["heldout"]["t0"]
        assert h["states"] >= 1 and np.isfinite(h["model_l1"]) and h["copy_l1"] >= 0
    with pytest.raises(align.AlignError, match="already holds"):
        align.train(ck, tiny_run[0], tcfg=align.AlignTrainConfig(steps=1, batch=2), progress=False)
    assert checkpoint.read_meta(str(ck / align.STAGE)) == meta  # nothing was overwritten


def test_cem_lang_goal_is_the_aligner_of_the_reset_frame_and_text(b2):
    """Oracle: z_g_hat = A(E(frame_0), MiniLM(text)); the chosen score is -L1 from the world model's rollout to it."""
    from jvf import language

    _, _, runner, res = b2
    params, acfg = runner.agent.align
    rec, m = res["records"][0], runner.agent.models
    z0 = runner.agent.encoder.encode_batch(jnp.asarray(rec["frames"]))  # [1, N, D]
    c = jnp.asarray(language.embed(res["texts"]), jnp.float32)  # [1, 384]
    expected = align.apply(params, acfg, z0[0], c[0])
    assert res["goal"]["source"] == "language" and "frames" not in res["goal"]
    np.testing.assert_allclose(res["goal"]["z"][0], np.asarray(expected), rtol=1e-4, atol=1e-5)
    z_hat = m.rollout(m.params, z0[0], jnp.asarray(rec["s"][0]), jnp.asarray(rec["chunk"][0]))  # [H, N, D]
    score = -float(jnp.mean(jnp.abs(z_hat[-1] - expected)))
    np.testing.assert_allclose(float(rec["chosen_score"][0]), score, rtol=1e-4, atol=1e-5)


def test_cem_lang_reads_the_language(b2):
    """Unlike B1, another text for the same scene, spec and key gives another goal latent."""
    _, _, runner, res = b2
    other = runner.run(jax.random.key(3), 1, texts=["stack the red block on the blue block"])
    assert not np.allclose(other["goal"]["z"], res["goal"]["z"])


def test_cem_lang_without_an_aligner_is_a_clear_error(tiny_run, tmp_path, capsys):
    _, ckpt, _, _ = tiny_run
    with pytest.raises(Exception, match="no align checkpoint.*python -m jvf.align train"):
        mpc.load_agent(ckpt, "cem-lang", K=4)
    argv = ["--env", "drawer", "--planner", "cem-lang", "--checkpoints", str(ckpt.parent), "--K", "4",
            "--log", str(tmp_path / "x.mcap")]
    assert plan.main(argv) != 0
    assert "no align checkpoint" in capsys.readouterr().err
    assert not (tmp_path / "x.mcap").exists()


def test_cli_cem_lang_end_to_end(b2, tmp_path, capsys):
    from jvf import logs

    ck = b2[0]
    log = tmp_path / "b2.mcap"
    argv = ["--env", "drawer", "--planner", "cem-lang", "--checkpoints", str(ck.parent), "--K", "4", "--h", "4",
            "--max-steps", "4", "--log", str(log)]
    assert plan.main(argv) == 0
    out = capsys.readouterr().out
    assert "goal latent aligned from the instruction" in out and "chosen score (-L1 to the goal latent)" in out
    ep = logs.read_log(log)
    assert ep.error is None and ep.info["planner"] == "cem-lang" and ep.info["goal_source"] == "aligned_language"
    assert logs.validate_schemas(ep) == [] and ep.goal_image() is None


def test_align_cli_bad_input_exits_non_zero(tmp_path, capsys):
    assert align.main(["train", "--ckpt", str(tmp_path / "none"), "--data", str(tmp_path / "none")]) == 2
    assert "jvf.align: error" in capsys.readouterr().err
