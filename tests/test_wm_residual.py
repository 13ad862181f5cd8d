"""experiments.wm_residual's argument checks: refused before any training, nothing written."""
from __future__ import annotations

import pytest

from experiments import wm_residual


@pytest.mark.parametrize("extra, msg", [(["--rollout-steps", "3,x"], "comma list of integers"),
                                        (["--rollout-steps", "0"], ">= 1"), (["--wm-steps", "0"], ">= 1")])
def test_bad_rollout_steps_or_wm_steps_are_refused_before_training(tiny_run, tmp_path, capsys, extra, msg):
    ds, ckpt, _, _ = tiny_run
    argv = ["--ckpt", str(ckpt), "--data", str(ds), "--work", str(tmp_path / "w"), "--out", str(tmp_path / "r.json")]
    assert wm_residual.main(argv + extra) == 2
    assert msg in capsys.readouterr().err
    assert not (tmp_path / "w").exists() and not (tmp_path / "r.json").exists()
