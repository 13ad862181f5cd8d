"""The closed-loop runner: one compiled MPC program across steps and episodes, determinism, frozen finished episodes,
spec overrides, and the planning log it writes. Uses the tiny pipeline checkpoints (16 px frames)."""
from __future__ import annotations

import jax
import numpy as np
import pytest

from jvf import logs, mpc


@pytest.fixture(scope="module")
def runner(tiny_runner):
    return tiny_runner


@pytest.fixture(scope="module")
def result(runner):
    return runner.run(jax.random.key(3), 1, max_replans=3, text_embed=lambda t: _unit(len(t)))


def _unit(n):
    v = np.random.default_rng(n).standard_normal((n, 384)).astype(np.float32)
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def test_one_program_for_all_steps(runner, result):
    assert len(result["records"]) == 2  # the loop stops once every episode is done
    assert runner._step._cache_size() == 1


def test_deterministic(runner, result):
    again = runner.run(jax.random.key(3), 1, max_replans=3, text_embed=lambda t: _unit(len(t)))
    for a, b in zip(result["records"], again["records"]):
        for k in ("chunk", "scores", "s", "frames"):
            np.testing.assert_array_equal(a[k], b[k])
    assert runner._step._cache_size() == 1


def test_finished_episodes_are_frozen(result):
    r0, r1 = result["records"]
    assert not r0["done"].any() and r1["done"].all()
    assert not r1["ended_exec"][:, :2].any() and r1["ended_exec"][:, 2:].all()  # actions 7 and 8 never ran
    np.testing.assert_array_equal(r1["s_exec"][:, 2], result["final_state_s"])
    assert (result["steps"] == 6).all()
    assert result["texts"][0] != "" and len(result["texts"]) == 1


def test_chunk_shapes_and_finite(result):
    for rec in result["records"]:
        assert rec["chunk"].shape == (1, 4, 7) and np.isfinite(rec["chunk"]).all()
        assert rec["scores"].shape == (1, 4)


def test_spec_override_decides_success(runner):
    from envs.tasks import ALL_SPECS

    res = runner.run(jax.random.key(3), 1, max_replans=1, text_embed=lambda t: _unit(len(t)),
                     specs=ALL_SPECS[9][None])
    np.testing.assert_array_equal(res["specs"], ALL_SPECS[9][None])


def test_planning_log_round_trip(result, tmp_path):
    paths = mpc.write_episode_logs(result, tmp_path, env_name="drawer", split="train", planner="select", execute=4,
                                   image_size=16)
    assert len(paths) == 1
    ep = logs.read_log(paths[0])
    assert ep.error is None and logs.validate_schemas(ep) == []
    assert ep.num_steps == 7  # 6 executed actions + the final state
    r0, r1 = result["records"]
    np.testing.assert_allclose(ep.actions(), np.concatenate([r0["chunk"][0, :4], r1["chunk"][0, :2]]), rtol=1e-6)
    assert ep.info["reset_key"] == [int(x) for x in result["reset_keys"][0]]
    assert ep.info["camera"] == result["camera"] == "front"
    assert bool(ep.success) == bool(result["success"][0])
    labels = ep.topic("/success")[-1].data["labels"]
    from envs.tasks import ALL_SPECS

    assert len(labels) == len(ALL_SPECS) and [lab["spec"]["task"] for lab in labels][0] == "drawer"
    own = int(np.flatnonzero((ALL_SPECS == result["specs"][0]).all(1))[0])
    assert labels[own]["success"] == bool(result["success"][0])
    assert all(len(lab["text"].split()) >= 2 for lab in labels) and len({lab["text"] for lab in labels}) > 2
    with pytest.raises(FileExistsError):  # never overwrites without force
        mpc.write_episode_logs(result, tmp_path, env_name="drawer", split="train", planner="select", execute=4,
                               image_size=16)


def test_the_agent_renders_the_camera_its_checkpoint_was_trained_on(runner, tiny_run, tmp_path):
    """The camera travels with the checkpoint (its manifest's data_config); a runner asked for another one refuses,
    and a manifest naming a camera the scene lacks is a clear error."""
    import json
    import shutil

    _, ckpt, _, _ = tiny_run
    assert mpc.checkpoint_camera(ckpt) == "front" == runner.camera == runner.renderer.cfg.camera
    with pytest.raises(mpc.AgentError, match="renders camera 'near' but the agent's encoder was trained on camera "
                                             "'front'"):
        mpc.Runner(runner.env, runner.agent, mpc.MPCConfig(execute=4, image_size=16, camera="near"))
    for cam, ok in (("near", True), ("wrist", False)):
        d = tmp_path / cam
        shutil.copytree(ckpt, d)
        m = json.loads((d / "manifest.json").read_text())
        m["data_config"] = dict(m.get("data_config") or {}, camera=cam)
        (d / "manifest.json").write_text(json.dumps(m))
        if ok:
            agent = mpc.load_agent(d, "select", K=4)
            assert mpc.checkpoint_camera(d) == "near" == agent.camera
            assert mpc.Runner(runner.env, agent, mpc.MPCConfig(execute=4, image_size=16)).renderer.cfg.camera == "near"
        else:
            with pytest.raises(mpc.AgentError, match="names camera 'wrist', which this scene lacks; cameras: front, "
                                                     "near"):
                mpc.checkpoint_camera(d)
    legacy = json.loads((ckpt / "manifest.json").read_text())
    del legacy["data_config"]["camera"]  # datasets from before cameras had names: rendered with "front"
    (tmp_path / "near" / "manifest.json").write_text(json.dumps(legacy))
    assert mpc.checkpoint_camera(tmp_path / "near") == "front"
    for text, match in (("{not json", "unreadable"), ("[1, 2]", "no data_config object"),
                        (json.dumps(dict(legacy, data_config={"camera": ["near"]})), "names camera \\['near'\\]")):
        (tmp_path / "near" / "manifest.json").write_text(text)
        with pytest.raises(mpc.AgentError, match=match):
            mpc.checkpoint_camera(tmp_path / "near")
    (tmp_path / "near" / "manifest.json").unlink()
    with pytest.raises(mpc.AgentError, match="missing"):
        mpc.checkpoint_camera(tmp_path / "near")


def test_fallback_and_nonfinite_scores_are_logged_without_nans(result, tmp_path):
    """An MPC step whose candidates all scored non-finite (the planner then returns the hold chunk, tested in
    test_planners) leaves a /warning in the episode log, and no NaN or inf reaches the JSON payloads."""
    import copy

    bad = copy.deepcopy(result)
    rec = bad["records"][0]
    rec["fallback"] = np.ones_like(rec["fallback"])
    rec["scores"] = np.full_like(rec["scores"], np.nan)
    rec["predicted_values"] = np.full_like(rec["predicted_values"], np.inf)
    path = mpc.write_episode_logs(bad, tmp_path, env_name="drawer", split="train", planner="select", execute=4,
                                  image_size=16)[0]
    ep = logs.read_log(path)
    assert ep.error is None and logs.validate_schemas(ep) == []
    warn = ep.topic("/warning")
    assert len(warn) == 1 and warn[0].data["t"] == 0 and "hold" in warn[0].data["message"]
    plan = ep.topic("/plan")[0].data
    assert plan["fallback"] and plan["nonfinite_candidates"] == rec["scores"].shape[1]
    assert all(np.isfinite(plan["candidate_values"])) and all(np.isfinite(plan["predicted_values"]))


    def floats(x):
        if isinstance(x, dict):
            return [f for v in x.values() for f in floats(v)]
        if isinstance(x, list):
            return [f for v in x for f in floats(v)]
        return [x] if isinstance(x, float) else []

    assert all(np.isfinite(floats(m.data)).all() for msgs in ep.messages.values() for m in msgs)


def test_guidance_check_alpha_zero_is_select(tiny_run, tmp_path):
    """Guided with alpha = 0 proposes exactly select's prior samples on the same key (the guided path adds nothing
    else); the experiment script records it."""
    import json

    from experiments import guidance_check

    ds, ckpt, _, _ = tiny_run
    out = tmp_path / "gc.json"
    assert guidance_check.main(["--ckpt", str(ckpt), "--data", str(ds), "--alphas", "0", "--K", "4", "--states", "2",
                                "--out", str(out)]) == 0
    row = json.loads(out.read_text())["rows"][0]
    assert row["chunks_equal_select"] is True and row["gain_mean"] == 0.0


def test_episode_outcomes_separate_the_wrong_object_from_no_task():
    from envs.tasks import ALL_SPECS, NUM_INSTRUCTIONS

    specs = ALL_SPECS[[1, 1, 2, 10]]  # pick block 0, pick block 0, pick block 1, stack 0 on 1

    def rec(*hits):  # hits: (episode, instruction row) pairs that hold after this iteration
        sa = np.zeros((4, NUM_INSTRUCTIONS), bool)
        for e, j in hits:
            sa[e, j] = True
        return {"success_all": sa}

    # episode 0 lifts block 1 then its own block 0; episode 1 only ever lifts block 2 (wrong object);
    # episode 2 does nothing of pick but opens the drawer; episode 3 stacks block 1 on block 0 (the reverse).
    res = {"specs": specs, "records": [rec((0, 2), (2, 0)), rec((0, 1), (1, 3)), rec((3, 12))]}
    assert mpc.episode_outcomes(res) == {"episodes": 4, "own": 1, "same_task_other": 3, "same_task_other_only": 2,
                                         "same_task_any": 3, "other_task": 1}
    with pytest.raises(ValueError, match="not a scene instruction"):
        mpc.episode_outcomes({"specs": np.array([[1, 0, 2]] * 4), "records": res["records"]})
    with pytest.raises(ValueError, match="expected \\(1, 16\\)"):
        mpc.episode_outcomes({"specs": specs[:1], "records": res["records"]})


def test_episode_outcomes_own_count_is_the_reported_success(result):
    out = mpc.episode_outcomes(result)
    assert out["episodes"] == 1 and out["own"] == int(result["success"].sum())
    assert out["same_task_other"] == 0  # a drawer scene has one drawer instruction


def test_planner_config_cem_scale():
    """cem_scale 'vjepa2' is V-JEPA 2-AC's CEM; 'data' scales it to the given action statistics; errors are refused."""
    v = mpc.planner_config("cem", 10, K=16, iterations=11)
    assert (v.K, v.iterations, v.elites, v.init_std[0], v.xyz_clip) == (16, 11, 2, 0.05, 0.05)
    stats = (np.zeros(7), np.full(7, 0.01))
    d = mpc.planner_config("cem", 10, K=16, iterations=11, cem_scale="data", action_stats=stats)
    assert d.init_std == (0.01,) * 7 and d.xyz_clip is None
    np.testing.assert_allclose(d.action_high, 0.03)
    with pytest.raises(mpc.AgentError, match="needs action_stats"):
        mpc.planner_config("cem", 10, cem_scale="data")
    with pytest.raises(mpc.AgentError, match="unknown cem_scale 'wide'; choose one of vjepa2, data"):
        mpc.planner_config("cem", 10, cem_scale="wide")
    assert v.disagreement_penalty == 0.0  # V-JEPA 2-AC's CEM has no guard; the option reaches the data-scaled one too
    assert mpc.planner_config("cem", 10, disagreement_penalty=0.5, cem_scale="data",
                              action_stats=stats).disagreement_penalty == 0.5
    with pytest.raises(ValueError, match="needs a value objective"):
        mpc.planner_config("cem-image", 10, disagreement_penalty=0.5)


def test_planner_config_passes_the_guided_options_through():
    cfg = mpc.planner_config("guided", 10, K=8, guide_score="log_prob", trust_radius=0.2, guide_schedule="constant",
                             guidance=0.001)
    assert (cfg.K, cfg.H, cfg.guide_score, cfg.trust_radius, cfg.alpha_schedule) == (8, 10, "log_prob", 0.2, 0.001)
    default = mpc.planner_config("guided", 10)
    assert (default.guide_score, default.trust_radius) == (mpc.GUIDE_SCORE, None) == ("log_prob", None)
    # an objective with no success logit guides with its own score
    assert mpc.planner_config("guided", 10, objective="trajectory").guide_score == "logit"
    with pytest.raises(ValueError, match="guide_score must be"):
        mpc.planner_config("guided", 10, guide_score="prob")
    from jvf import plan
    from jvf.planners import guided

    assert plan.GUIDE_SCORES == guided.GUIDE_SCORES  # the CLI's copy, kept free of the jax import
