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


def test_retrained_arms_take_the_config_the_manifest_stores(tiny_run, tmp_path):
    """A checkpoint trained with a step override (``jvf.pipeline --wm-steps N``) is read with the config it stores,
    not refused as "changed since", and the stored steps are what the arms train with."""
    import json
    import shutil

    from experiments.rq3_rollout_loss import checked_world_model_checkpoint

    ds, ckpt, cfg, _ = tiny_run
    man, got, _, _ = checked_world_model_checkpoint(ckpt, str(ds))
    assert got == cfg
    copy = tmp_path / "drawer"
    shutil.copytree(ckpt, copy, symlinks=True)
    stored = json.loads((copy / "manifest.json").read_text())
    stored["configs"]["fields"]["wm_train"]["fields"]["steps"] = cfg.wm_train.steps + 7
    (copy / "manifest.json").write_text(json.dumps(stored))
    _, got, _, _ = checked_world_model_checkpoint(copy, str(ds))
    assert got.wm_train.steps == cfg.wm_train.steps + 7 and got.wm == cfg.wm
    stored["configs"]["fields"]["wm_train"]["fields"]["no_such_field"] = 1
    (copy / "manifest.json").write_text(json.dumps(stored))
    with pytest.raises(ValueError, match="no_such_field"):
        checked_world_model_checkpoint(copy, str(ds))
