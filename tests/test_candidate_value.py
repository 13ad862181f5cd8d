"""experiments.candidate_value's labels, padding, metrics and refusals on hand-built numbers (the MJX collection and the
fine-tuning are exercised by the experiment itself: compiling them here would cost CI minutes)."""
from __future__ import annotations

import numpy as np
import pytest

from experiments import approach_value as av
from experiments import candidate_value as cv


def test_a_succeeding_chunk_outranks_every_failing_one_and_near_ties_are_not_ranked():
    dist = np.array([[0.30, 0.05, 0.055, 0.20]])  # chunk 0 is far but succeeded (a lift held past the pads)
    own = np.array([[True, False, False, False]])
    d = cv.effective_distance(dist, own, 1.0)
    np.testing.assert_allclose(d, [[-0.70, 0.05, 0.055, 0.20]], rtol=1e-6)
    i, j = av.hand_pairs(4)
    w = av.pair_weights(d, 0.01)[0]
    won = {(a, b) for a, b, x in zip(i.tolist(), j.tolist(), w) if x}
    assert won == {(0, 1), (0, 2), (0, 3), (1, 3), (2, 3)}  # 1 vs 2 are 5 mm apart: within the 1 cm margin
    np.testing.assert_allclose(cv.effective_distance(dist, own, 0.0), dist, rtol=1e-6)  # no bonus: plain distance


def test_padding_repeats_the_last_state_to_whole_chunks():
    assert cv.pad_to(5, 4).tolist() == [0, 1, 2, 3, 4, 4, 4, 4]
    assert cv.pad_to(4, 4).tolist() == [0, 1, 2, 3]
    assert cv.pad_to(1, 3).tolist() == [0, 0, 0]


@pytest.mark.parametrize("text", ["", "a,b", "-1,3", " , "])
def test_bad_start_steps_are_refused(text):
    with pytest.raises(ValueError, match="--starts"):
        cv.parse_starts(text)


def test_start_steps_are_sorted_and_unique():
    assert cv.parse_starts("6, 0,3,6") == [0, 3, 6]


def _data(K=3):
    """Two states (round 1 and round 2, start 0) of K prior samples + the extra chunk."""
    return {"dist": np.array([[0.10, 0.20, 0.30, 0.05], [0.05, 0.15, 0.02, 0.01]]),
            "own_success": np.array([[False] * 4, [False, False, True, False]]),
            "other_success": np.zeros((2, K + 1), bool), "held": np.array([[False] * 4, [False, False, True, True]]),
            "round": np.array([1, 2]), "start": np.array([0, 0])}


def test_fidelity_reports_what_select_would_choose_against_a_random_and_the_best_sample():
    data, K = _data(), 3
    imag = np.array([[3.0, 2.0, 1.0, 9.0],  # state 0: ordered by progress (the extra chunk's 9 is never chosen)
                     [0.0, 2.0, 1.0, 0.0]])  # state 1: picks the 15 cm chunk over the succeeding one
    res = cv.fidelity(imag, data, K, bonus=1.0)
    r1, r2 = res["by_round"]["1"], res["by_round"]["2"]
    assert r1["rho_imagined_progress_eff"] == pytest.approx(1.0)
    assert r1["chosen_dist"] == pytest.approx(0.10) and r1["mean_of_K_dist"] == pytest.approx(0.20)
    assert r1["best_by_dist_dist"] == pytest.approx(0.10)
    # state 1 by d_eff: sample 2 (-0.98) < sample 0 (0.05) < sample 1 (0.15); imagined ranks 1 > 2 > 0 -> rho -0.5
    assert r2["rho_imagined_progress_eff"] == pytest.approx(-0.5)
    assert r2["chosen_dist"] == pytest.approx(0.15) and r2["chosen_own_success"] == 0.0
    assert r2["any_of_K_own_success"] == 1.0 and r2["mean_of_K_own_success"] == pytest.approx(1 / 3, abs=1e-4)  # summaries round to 4 places
    assert res["overall"]["states"] == 2 and res["by_start"]["0"]["states"] == 1  # by_start: round 1 only


@pytest.mark.parametrize("argv", [["--starts", "x"], ["--K", "1"], ["--rounds", "0"], ["--margin", "-0.1"]])
def test_bad_arguments_exit_2_before_loading_anything(argv, tmp_path, capsys):
    assert cv.main(["--ckpt", str(tmp_path / "none"), "--work", str(tmp_path / "w"), "--out",
                    str(tmp_path / "o.json"), *argv]) == 2
    assert "error:" in capsys.readouterr().err
    assert not (tmp_path / "o.json").exists()


def test_a_checkpoint_of_another_env_is_refused(tmp_path, capsys):
    assert cv.main(["--ckpt", "checkpoints/drawer", "--work", str(tmp_path / "w"), "--out",
                    str(tmp_path / "o.json")]) == 2
    assert "'drawer' checkpoint" in capsys.readouterr().err
    assert not (tmp_path / "o.json").exists() and not (tmp_path / "w").exists()
