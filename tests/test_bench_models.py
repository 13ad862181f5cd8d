"""experiments.bench_models: the value-grid benchmark compares two forms of one loss, and bad --what is refused."""
from __future__ import annotations

import json

import numpy as np
import pytest

from experiments import bench_models


def test_value_grid_forms_agree_and_the_shared_one_does_less_work(tmp_path):
    out = tmp_path / "b.json"
    assert bench_models.main(["--what", "value_grid", "--config", "tiny", "--iters", "1", "--out", str(out)]) == 0
    r = json.loads(out.read_text())["value_grid"]
    np.testing.assert_allclose(r["shared"]["loss"], r["separate"]["loss"], rtol=1e-5)
    # both losses from one pass cost less than the repeated-pairs BCE alone: the states' tokens enter once, not J times
    assert r["shared"]["flops"] < r["bce_repeated"]["flops"] < r["separate"]["flops"]
    assert r["shared"]["ms"] > 0 and r["instructions"] == 16


def test_unknown_sections_are_refused(tmp_path):
    with pytest.raises(SystemExit) as e:
        bench_models.main(["--what", "wm,valu", "--out", str(tmp_path / "b.json")])
    assert e.value.code == 2 and not (tmp_path / "b.json").exists()


def test_model_flops_match_xla_without_the_scanned_rollout_and_count_every_rollout_step(tmp_path):
    """The analytic train-step FLOPs agree with XLA's cost analysis where that analysis is complete (a one-step
    rollout loss), and keep counting each further rollout step, where XLA's count barely moves (it reads the body of
    the rollout's lax.scan once, not once per step: why MFU is computed from the analytic count). Tiny config."""
    import dataclasses

    from jvf import pipeline

    cfg = pipeline.get_config("tiny")
    wcfg = dataclasses.replace(cfg.wm, max_steps=8)
    r = {k: bench_models._bench_train_step(dataclasses.replace(wcfg, rollout_steps=k), cfg.wm_train.optim(), 4, 2, 1)
         for k in (1, 4)}
    assert abs(r[1]["model_flops_per_step"] / r[1]["flops_per_step"] - 1) < 0.25
    per_step_model = (r[4]["model_flops_per_step"] - r[1]["model_flops_per_step"]) / 3
    per_step_xla = (r[4]["flops_per_step"] - r[1]["flops_per_step"]) / 3
    assert per_step_model > 0 and per_step_xla < 0.5 * per_step_model
    assert r[4]["mfu_model"] is None  # no bf16 peak is known for a CPU
    with pytest.raises(SystemExit) as e:
        bench_models.main(["--what", "wm_scale", "--scale-attention", "flash", "--out", str(tmp_path / "b.json")])
    assert e.value.code == 2 and not (tmp_path / "b.json").exists()
