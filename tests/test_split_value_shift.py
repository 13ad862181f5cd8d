"""experiments.split_value_shift without the simulator: its AUC against a hand count, and the CLI's refusals (an
unknown split, no episodes) before anything compiles or is written."""
from __future__ import annotations

import numpy as np

from experiments import split_value_shift as svs


def test_auc_counts_pairs_and_halves_ties():
    pos, neg = np.array([0.9, 0.5]), np.array([0.5, 0.1, 0.95])
    # pairs (pos > neg): 0.9 beats 0.5 and 0.1; 0.5 ties 0.5 (half) and beats 0.1 -> 3.5 of 6
    assert svs._auc(pos, neg) == 3.5 / 6
    assert svs._auc(np.array([]), neg) is None


def test_cli_refuses_unknown_splits_and_no_episodes(tmp_path, capsys):
    out = tmp_path / "v.json"
    assert svs.main(["--ckpt", "x", "--splits", "train,heldout_weather", "--out", str(out)]) == 2
    assert "heldout_weather" in capsys.readouterr().err
    assert svs.main(["--ckpt", "x", "--episodes", "0", "--out", str(out)]) == 2
    assert not out.exists()


def test_values_of_another_encoder_are_refused(tmp_path, capsys):
    """--values DIR must share --ckpt's encoder (its value read those latents): identical copies pass, a changed
    encoder is a ValueError naming the dir, and malformed NAME=DIR lists exit 2 before anything is written."""
    import shutil

    from jvf import checkpoint, encoder

    cfg = encoder.EncoderConfig()
    for name, w in (("a", 0.0), ("b", 1.0)):
        checkpoint.save(str(tmp_path / name / "encoder"), 10, {"w": np.full((2, 3), w, np.float32)}, cfg)
    shutil.copytree(tmp_path / "a", tmp_path / "c")
    assert svs._same_encoder(str(tmp_path / "a"), str(tmp_path / "c"))
    assert not svs._same_encoder(str(tmp_path / "a"), str(tmp_path / "b"))
    try:
        svs.load_values(str(tmp_path / "a"), {"other": str(tmp_path / "b")}, None)
    except ValueError as e:
        assert "encoder" in str(e) and str(tmp_path / "b") in str(e)
    else:
        raise AssertionError("a value on another encoder was accepted")
    out = tmp_path / "v.json"
    for bad in ("noequals", "=dir", "x=", "x=a,x=b"):
        assert svs.main(["--ckpt", "x", "--values", bad, "--out", str(out)]) == 2
        assert "--values" in capsys.readouterr().err
    assert not out.exists()
