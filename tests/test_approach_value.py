"""experiments.approach_value's pair bookkeeping and metrics on hand-built numbers, and experiments.common's agent dir
(the scene programs and the fine-tuning are exercised by the experiment itself: compiling them here would cost CI
minutes)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from experiments import approach_value as av
from experiments import common
from jvf import pipeline


def test_pairs_prefer_the_hand_closer_to_the_named_block_beyond_the_margin():
    i, j = av.hand_pairs(3)
    assert sorted(zip(i.tolist(), j.tolist())) == [(0, 1), (0, 2), (1, 0), (1, 2), (2, 0), (2, 1)]
    dist = np.array([[0.05, 0.06, 0.20]])  # hands 0 and 1 are 1 cm apart: within the 2 cm margin
    w = av.pair_weights(dist, 0.02)[0]
    want = {(0, 2), (1, 2)}
    assert {(a, b) for a, b, x in zip(i, j, w) if x} == want


def test_approach_metrics_on_a_perfect_a_reversed_and_a_constant_score():
    dist = np.array([[0.1, 0.2, 0.3, 0.4], [0.4, 0.3, 0.2, 0.1], [0.1, 0.2, 0.3, 0.4]])
    v = np.array([[4.0, 3, 2, 1], [4.0, 3, 2, 1], [1.0, 1, 1, 1]])  # right, wrong, ties
    m = av.approach_metrics(v, dist, 0.02)
    assert m["layouts"] == 3 and m["pairs"] == 18  # 6 preferred pairs per layout
    assert m["rho_score_progress"] == pytest.approx(0.0)  # mean of +1 and -1; the constant layout is skipped
    assert m["pair_accuracy"] == pytest.approx((6 + 0 + 3) / 18)  # ties count half
    assert av.approach_metrics(v[:1], dist[:1], 0.5)["pair_accuracy"] is None  # no pair beyond a 50 cm margin


def test_agent_dir_links_every_stage_and_replaces_only_the_named_ones(tmp_path):
    src, other = tmp_path / "ckpt", tmp_path / "new_value"
    for s in pipeline.STAGES:
        (src / s).mkdir(parents=True)
    other.mkdir()
    (src / pipeline.MANIFEST).write_text(json.dumps({"data_config": {"camera": "near"}}))
    dst = common.link_agent_dir(src, {"value": other}, tmp_path / "agent" / "pick", note={"why": "test"})
    for s in pipeline.STAGES:
        assert (dst / s).is_symlink()
        assert (dst / s).resolve() == (other if s == "value" else src / s).resolve()
    man = json.loads((dst / pipeline.MANIFEST).read_text())
    assert man["data_config"] == {"camera": "near"} and man["value_from"] == str(other) and man["why"] == "test"
    with pytest.raises(ValueError, match="unknown stage"):
        common.link_agent_dir(src, {"critic": other}, tmp_path / "x")
