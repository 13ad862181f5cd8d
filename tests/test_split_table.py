"""experiments.split_table on hand-made closed_loop JSONs: one row per planner, K, split and seed in split order,
Fisher's test against the same planner on split train, the seed read from the command of older files, cut runs,
other JSONs ignored, and broken or doubled files refused."""
from __future__ import annotations

import json

import pytest
from scipy import stats

from experiments import split_table as st
from jvf.evaluate import wilson


def _write(folder, name, split, results, *, seed=1, with_seed=True):
    doc = {"provenance": {"device": "cpu", "command": f"python -m experiments.closed_loop --seed {seed}"},
           "env": "drawer", "split": split, "results": results}
    if with_seed:
        doc["seed"] = seed
    (folder / name).write_text(json.dumps(doc))


def _res(k, n, K=64, complete=True):
    return {"successes": k, "episodes": n, "mean_steps": 25.0, "K": K, "complete": complete}


def test_rows_in_split_order_with_fisher_against_train(tmp_path):
    _write(tmp_path, "a.json", "heldout_light", {"select": _res(2, 8), "bc": _res(1, 8)})
    _write(tmp_path, "b.json", "train", {"select": _res(8, 8), "bc": _res(6, 8)}, with_seed=False)  # seed from command
    _write(tmp_path, "c.json", "heldout_color", {"select": _res(3, 4, complete=False)})
    _write(tmp_path, "d.json", "heldout_light", {"select": _res(5, 8)}, seed=2)  # no train run at seed 2
    (tmp_path / "manifest.json").write_text(json.dumps({"shards": []}))  # not a closed_loop result: ignored
    lines = st.table(st.load(tmp_path)).splitlines()
    rows = [ln.split(" | ")[:4] for ln in lines[2:]]
    assert rows == [["| bc", "64", "train", "1"], ["| bc", "64", "heldout_light", "1"],
                    ["| select", "64", "train", "1"], ["| select", "64", "heldout_color", "1"],
                    ["| select", "64", "heldout_light", "1"], ["| select", "64", "heldout_light", "2"]]
    light = lines[6]
    lo, hi = wilson(2, 8)
    assert f"| 2/8 | {lo:.3f}-{hi:.3f} | 25.0 | cpu |" in light
    assert light.endswith(f"| {stats.fisher_exact([[2, 6], [8, 0]]).pvalue:.2g} |")
    assert "3/4 (cut)" in lines[5] and lines[5].endswith("|  |")  # a cut run gets no test
    assert lines[2].endswith("|  |") and lines[7].endswith("|  |")  # train itself, and no train run to test against


def test_refuses_empty_broken_and_doubled(tmp_path):
    with pytest.raises(ValueError, match="no experiments.closed_loop result"):
        st.load(tmp_path)
    assert st.main([str(tmp_path)]) == 2
    _write(tmp_path, "a.json", "train", {"select": _res(8, 8)})
    _write(tmp_path, "b.json", "train", {"select": _res(7, 8)})
    with pytest.raises(ValueError, match="both hold select"):
        st.load(tmp_path)
    (tmp_path / "b.json").unlink()
    _write(tmp_path, "c.json", "heldout_weather", {"select": _res(1, 8)})
    with pytest.raises(ValueError, match="is not one of"):
        st.load(tmp_path)
    _write(tmp_path, "c.json", "heldout_light", {"select": {"successes": 1}})
    with pytest.raises(ValueError, match="not a closed_loop result"):
        st.load(tmp_path)
    (tmp_path / "c.json").write_text("{trunc")
    with pytest.raises(ValueError, match="cannot read"):
        st.load(tmp_path)
