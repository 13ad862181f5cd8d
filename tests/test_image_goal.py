"""Baseline B1 (planner "cem-image"): V-JEPA 2-AC's CEM on the image-goal energy, with a goal image per episode made
by the scripted expert from the episode's own reset state. On the tiny checkpoints; the Runner here and the CLI test
share their compiled programs (one episode, K = 4, 4 actions per plan, the goal loop's length is traced)."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jvf import mpc, plan


@pytest.fixture(scope="module")
def b1(tiny_run):
    import envs

    _, ckpt, _, _ = tiny_run
    agent = mpc.load_agent(ckpt, "cem-image", K=4)
    env = envs.make("drawer", episode_steps=6)
    print("\n[jvf tests] compiling the B1 programs (expert goal images; MPC with the image objective)...", flush=True)
    runner = mpc.Runner(env, agent, mpc.MPCConfig(execute=4, image_size=agent.encoder.cfg.image_size))
    return runner, runner.run(jax.random.key(3), 1)


def test_cem_image_is_cem_on_the_image_objective():
    cfg = mpc.planner_config("cem-image", 10, K=16, iterations=3)
    assert (cfg.objective, cfg.K, cfg.iterations) == ("image", 16, 3)
    assert plan.PLANNERS == mpc.PLANNERS  # the CLI's copy, kept free of the jax import


def test_goal_image_is_the_encoded_expert_end_state(b1):
    runner, res = b1
    g = res["goal"]
    z0 = np.asarray(runner.agent.encoder.encode_batch(jnp.asarray(res["records"][0]["frames"])))  # [1, N, D]
    assert g["z"].shape == z0.shape and np.all(np.isfinite(g["z"]))
    np.testing.assert_allclose(g["z"], np.asarray(runner.agent.encoder.encode_batch(jnp.asarray(g["frames"]))),
                               rtol=1e-5, atol=1e-5)  # z_g is the encoding of the goal frame
    assert g["frames"].shape == res["records"][0]["frames"].shape and g["frames"].dtype == np.uint8
    assert not np.array_equal(g["frames"], res["records"][0]["frames"])  # the expert moved the arm
    assert 1 <= int(g["steps"][0]) <= 6  # goal_steps defaults to the env's length
    assert int(g["steps"][0]) == 6 or bool(g["reached"][0])  # it stops early only once the instruction holds


def test_cem_image_scores_the_l1_distance_to_the_goal_latent(b1):
    """Oracle: the chosen chunk's score is -mean |z_hat_H - z_g| of the world model's rollout from the encoded frame."""
    runner, res = b1
    rec, m = res["records"][0], runner.agent.models
    z = runner.agent.encoder.encode_batch(jnp.asarray(rec["frames"]))  # [1, N, D]
    z_hat = m.rollout(m.params, z[0], jnp.asarray(rec["s"][0]), jnp.asarray(rec["chunk"][0]))  # [H, N, D]
    expected = -float(jnp.mean(jnp.abs(z_hat[-1] - jnp.asarray(res["goal"]["z"][0]))))
    assert not bool(rec["fallback"][0])
    np.testing.assert_allclose(float(rec["chosen_score"][0]), expected, rtol=1e-4, atol=1e-5)


def test_cem_image_reads_no_language(b1):
    """B1 plans to the goal image: another instruction text with the same scene, spec and key gives the same chunks."""
    runner, res = b1
    other = runner.run(jax.random.key(3), 1, texts=["stack the red block on the blue block"])
    assert other["texts"] != res["texts"]
    for a, b in zip(res["records"], other["records"]):
        np.testing.assert_array_equal(a["chunk"], b["chunk"])
    np.testing.assert_array_equal(other["goal"]["z"], res["goal"]["z"])


def test_cli_cem_image_end_to_end(tiny_run, tmp_path, capsys):
    from jvf import logs

    _, ckpt, _, _ = tiny_run
    log = tmp_path / "b1.mcap"
    argv = ["--env", "drawer", "--planner", "cem-image", "--checkpoints", str(ckpt.parent), "--K", "4", "--h", "4",
            "--max-steps", "4", "--log", str(log)]
    assert plan.main(argv) == 0
    out = capsys.readouterr().out
    assert "making the goal images" in out and "goal image from the scripted expert" in out
    assert "chosen score (-L1 to the goal latent)" in out
    ep = logs.read_log(log)
    assert ep.error is None and ep.info["planner"] == "cem-image" and len(ep.topic("/plan")) == 1
    assert logs.validate_schemas(ep) == []
    goal = ep.goal_image()
    assert goal is not None and goal.shape == ep.images()[0].shape
    assert isinstance(ep.info["goal_reached"], bool) and 1 <= ep.info["goal_steps"] <= 60
    from jvf import replay

    assert "goal image:   yes, on /goal/image" in replay.format_summary(replay.summary(ep))
    png = tmp_path / "goal.png"
    assert replay.main([str(log), "--goal-image", str(png)]) == 0
    from PIL import Image

    np.testing.assert_array_equal(np.asarray(Image.open(png).convert("RGB")), goal)
