"""Soak: consecutive MPC steps on one compiled Runner (tiny models, CPU): resident memory stays within 10% of its
value after the first (warm-up) episode, the MPC step never recompiles, and every episode's log reads back whole.

CI runs ``JVF_SOAK_STEPS`` MPC steps (default 16: 8 episodes; 110 s on 2 cores, mostly compilation); the acceptance
run of 2,000 steps is ``JVF_SOAK_STEPS=2000 pytest tests/reliability/test_soak.py`` or ``make soak`` (experiments/soak.py,
which writes experiments/results/soak_cpu.json).
"""
from __future__ import annotations

import os

from experiments.soak import soak

STEPS = int(os.environ.get("JVF_SOAK_STEPS", "16"))


def test_soak(tiny_runner, tmp_path):
    r = soak("", steps=STEPS, runner=tiny_runner, log_dir=str(tmp_path / "logs"), verbose=False)
    assert r["env_steps"] == 6 * r["episodes"] and r["mpc_steps"] == 2 * r["episodes"]  # 6 steps, 4 per plan
    assert r["recompilations_after_first_episode"] == 0  # neither reset nor the MPC step compiles again
    assert r["compiled_at_end"] == {"reset": 1, "mpc_step": 1}
    assert r["rss_growth"] < 0.10, r
    assert r["logs_complete"]
    assert len(list((tmp_path / "logs").iterdir())) == r["episodes"]
