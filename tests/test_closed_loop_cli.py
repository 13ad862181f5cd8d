"""experiments.closed_loop's argument checks and its compute count (no MPC program is compiled here; the closed loop
itself runs through jvf.mpc.Runner, tested in tests/test_mpc.py)."""
from __future__ import annotations

from pathlib import Path

from experiments import closed_loop
from jvf import mpc, planners


def test_rollouts_per_plan_counts_each_planner():
    assert closed_loop.rollouts_per_plan(mpc.planner_config("select", 10, K=64)) == 64
    assert closed_loop.rollouts_per_plan(mpc.planner_config("cem", 10, K=16, iterations=4)) == 64
    guided = planners.GuidedConfig(K=16, H=10, num_steps=10)
    assert closed_loop.rollouts_per_plan(guided) == 16 * 11  # a gradient rollout per flow step, then the scoring


CKPT = str(Path(__file__).resolve().parents[1] / "checkpoints" / "drawer")


def test_bad_arguments_exit_2_before_any_episode(tmp_path, capsys):
    out = tmp_path / "r.json"
    assert closed_loop.main(["--ckpt", CKPT, "--env", "kitchen", "--out", str(out)]) == 2
    assert "unknown env 'kitchen'" in capsys.readouterr().err
    assert closed_loop.main(["--ckpt", CKPT, "--planners", "cem", "--cem-iterations", "0",
                             "--text-table", "", "--out", str(out)]) == 2
    assert "iterations and H must be >= 1" in capsys.readouterr().err
    assert not out.exists()


def test_plan_summary_counts_live_plans_and_splits_by_outcome():
    import numpy as np

    def rec(done_before, score, ended):
        chunk = np.zeros((2, 10, 7), np.float32)
        chunk[:, :, :3], chunk[:, :, 6] = 0.02, -0.5  # |xyz| 0.02, |gripper| 0.5 in every action
        values = np.zeros((2, 10), np.float32)  # [E, H] predicted values along the chosen chunk; the last counts
        values[:, -1] = score
        # the ranking score is the value minus a (disagreement) penalty of 3: the summary reports the value
        return {"done_before": np.array(done_before), "chosen_score": np.array(score, np.float32) - 3.0,
                "predicted_values": values, "chunk": chunk, "ended_exec": np.array(ended)}

    # episode 0 succeeds after its first plan; episode 1 fails; the second plan's first action ends episode 1
    res = {"success": np.array([True, False]),
           "records": [rec([False, False], [0.0, 2.0], [[False, False], [False, False]]),
                       rec([True, False], [9.0, np.nan], [[True, True], [False, True]])]}
    tot = closed_loop.plan_summary(res, execute=2)
    assert tot["plans"] == 2 and tot["actions"] == 4  # the done plan and the NaN-scored plan are left out
    m = closed_loop.summary_means(tot)
    sig2 = 1 / (1 + np.exp(-2.0))
    assert np.isclose(m["chosen_logit_mean"], 1.0) and np.isclose(m["chosen_success_prob_mean"], (0.5 + sig2) / 2)
    assert np.isclose(m["chosen_success_prob_mean_succeeded_episodes"], 0.5)
    assert np.isclose(m["chosen_success_prob_mean_failed_episodes"], sig2)
    assert np.isclose(m["executed_abs_xyz_mean"], 0.02) and np.isclose(m["executed_abs_gripper_mean"], 0.5)
    empty = closed_loop.summary_means(closed_loop.plan_summary({"success": np.array([]), "records": []}, 2))
    assert empty["plans"] == 0 and empty["chosen_logit_mean"] is None and empty["executed_abs_xyz_mean"] is None


def test_max_replans_below_one_is_refused(tmp_path, capsys):
    out = tmp_path / "r.json"
    assert closed_loop.main(["--ckpt", CKPT, "--max-replans", "0", "--out", str(out)]) == 2
    assert "--max-replans must be at least 1" in capsys.readouterr().err and not out.exists()
