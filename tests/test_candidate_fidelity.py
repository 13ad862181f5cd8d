"""experiments.candidate_fidelity's bookkeeping on hand-built candidates (the MJX and model programs are exercised by
the experiment itself; compiling them here would cost minutes of CI)."""
from __future__ import annotations

import numpy as np
import pytest

from experiments import candidate_fidelity as cf

K = 4


def _state(imag, true, dist, own, other=None, held=None):
    r = {"score_true": np.asarray(true, np.float32), "dist": np.asarray(dist, np.float32),
         "own_success": np.asarray(own, bool), "other_success": np.asarray(other or [False] * (K + 1), bool),
         "held": np.asarray(held or [False] * (K + 1), bool)}
    return cf.per_state(np.asarray(imag, np.float32), r, K)


def test_per_state_separates_the_world_model_from_the_value():
    # the value on real futures orders by progress (true score = -dist), but the imagined scores are reversed:
    # select picks the worst candidate, a perfect world model would pick the best
    dist = [0.10, 0.20, 0.30, 0.40, 0.01]  # index K = the expert chunk
    r = _state(imag=[1, 2, 3, 4, 0.5], true=[-0.1, -0.2, -0.3, -0.4, 0.0], dist=dist,
               own=[True, False, False, False, True])
    assert r["rho_true_progress"] == 1.0 and r["rho_imagined_true"] == -1.0 and r["rho_imagined_progress"] == -1.0
    assert np.isclose(r["chosen"]["dist"], 0.40) and not r["chosen"]["own_success"]
    assert np.isclose(r["true_argmax"]["dist"], 0.10) and r["true_argmax"]["own_success"]
    assert np.isclose(r["best_by_dist"]["dist"], 0.10)
    assert np.isclose(r["mean_of_K"]["dist"], 0.25) and r["mean_of_K"]["own_success"] == 0.25
    assert r["any_of_K_own_success"]
    # the expert's chunk: imagined below all four samples (rank 4), true above all (rank 0)
    assert r["expert"]["rank_imagined"] == 4 and r["expert"]["rank_true"] == 0 and r["expert"]["own_success"]
    assert np.isclose(r["expert"]["imagined_minus_chosen"], -3.5)


def test_constant_scores_give_no_rank_correlation_and_summaries_skip_them():
    a = _state(imag=[1, 1, 1, 1, 1], true=[0, 1, 2, 3, 4], dist=[0.4, 0.3, 0.2, 0.1, 0.0], own=[False] * 5)
    b = _state(imag=[4, 3, 2, 1, 0], true=[0, 1, 2, 3, 4], dist=[0.4, 0.3, 0.2, 0.1, 0.0], own=[False] * 5,
               other=[True, False, False, False, False])
    assert a["rho_imagined_true"] is None and a["rho_true_progress"] == 1.0
    s = cf.summarise([a, b])
    assert s["states"] == 2 and s["rho_imagined_true"] == -1.0  # only b's, a's is undefined
    assert s["rho_true_progress"] == 1.0 and s["chosen_other_success"] == 0.5
    assert s["expert_rank_true"] == 0.0 and s["expert_rank_imagined"] == 2.0  # a: 0 (ties do not count), b: 4


def test_start_layout_pairs_each_state_with_its_scene_and_the_experts_next_actions():
    T, S, H = 12, 3, 4
    acts = np.arange(T * S * 7, dtype=np.float32).reshape(T, S, 7)  # acts[t, i] is unique per (step, scene)
    scene, start, u = cf.start_layout([0, 5], S, H, acts)
    assert scene.tolist() == [0, 1, 2, 0, 1, 2] and start.tolist() == [0, 0, 0, 5, 5, 5]
    assert u.shape == (6, H, 7)
    for b in range(6):
        np.testing.assert_array_equal(u[b], acts[start[b]:start[b] + H, scene[b]])
    np.testing.assert_array_equal(u[4, 0], acts[5, 1])
    with pytest.raises(ValueError, match="need"):
        cf.start_layout([0, 9], S, H, acts)  # 9 + 4 > 12 steps of expert actions


def test_posed_twin_metrics_compare_the_twins_with_the_real_frames():
    dist = [0.10, 0.20, 0.30, 0.40, 0.01]
    # real frames ordered against progress, their posed twins with it
    base = dict(imag=[1, 2, 3, 4, 0], true=[1, 2, 3, 4, 0], dist=dist, own=[False] * 5)
    r = {"score_true": np.asarray(base["true"], np.float32), "dist": np.asarray(dist, np.float32),
         "own_success": np.zeros(K + 1, bool), "other_success": np.zeros(K + 1, bool), "held": np.zeros(K + 1, bool),
         "score_twin": np.asarray([-1, -2, -3, -4, 9], np.float32),
         "twin_hand_err": np.asarray([0.001, 0.002, 0.004, 0.003, 0.5], np.float32),
         "twin_rot_deg": np.asarray([10, 20, 30, 40, 90], np.float32)}
    a = cf.per_state(np.asarray(base["imag"], np.float32), r, K)
    assert a["rho_true_progress"] == -1.0
    t = a["twin"]
    assert t["rho_twin_progress"] == 1.0 and t["rho_true_twin"] == -1.0
    assert np.isclose(t["argmax_dist"], 0.10)  # the twins' argmax is the closest sample
    # the expert chunk (index K) is left out of every twin metric
    assert np.isclose(t["hand_err_max"], 0.004) and np.isclose(t["rot_deg_mean"], 25.0)
    s = cf.summarise([a, a])
    assert s["twin_rho_twin_progress"] == 1.0 and np.isclose(s["twin_rot_deg_mean"], 25.0)
    assert "twin_rho_twin_progress" not in cf.summarise([_state(**base)])  # no twins, no twin keys
    md = cf.markdown({"K": K, "H": 10, "env": "pick", "ckpt": "x", "scenes": 1, "starts": [0], "provenance": {"command": "x"},
                      "by_start": {"0": s}})
    assert "Posed twins" in md and "| 0 | 1.00 | -1.00 | -1.00 |" in md
