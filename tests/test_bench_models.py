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
