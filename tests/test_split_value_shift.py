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
