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
