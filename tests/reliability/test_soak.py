"""Soak: consecutive MPC steps on one compiled Runner (tiny models, CPU): resident memory stays within 10% of its
value after the first (warm-up) episode, the MPC step never recompiles, and every episode's log reads back whole.

CI runs ``JVF_SOAK_STEPS`` MPC steps (default 60, about a minute on 2 cores); the acceptance run of 2,000 steps is
``JVF_SOAK_STEPS=2000 pytest tests/reliability/test_soak.py`` or ``make soak`` (experiments/soak.py, which writes
experiments/results/soak_cpu.json).
"""
from __future__ import annotations

import os

from experiments.soak import soak

STEPS = int(os.environ.get("JVF_SOAK_STEPS", "60"))


def test_soak(tiny_runner, tmp_path):
    r = soak("", steps=STEPS, runner=tiny_runner, log_dir=str(tmp_path / "logs"), verbose=False)
    assert r["mpc_steps"] >= STEPS and r["episodes"] >= STEPS // 2  # 6-step episodes, 4 actions per plan: 2 each
    assert r["mpc_programs_compiled"] == 1  # zero recompilations after the first step
    assert r["rss_growth"] < 0.10, r
    assert r["logs_complete"]
    assert len(list((tmp_path / "logs").iterdir())) == r["episodes"]
