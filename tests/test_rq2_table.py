"""experiments.rq2_table on hand-made closed_loop JSONs: rows per run and budget, pooled counts, Fisher's test against
select at the same budget, the chosen-plan columns, cut runs and refused folders."""
from __future__ import annotations

import json

from scipy import stats

from experiments import rq2_table as rt
from jvf.evaluate import wilson

PLANS = {"plans": 30, "chosen_success_prob_mean": 0.9, "executed_abs_xyz_mean": 0.034,
         "executed_abs_gripper_mean": 0.25}


def _write(folder, run, budget, seed, k, n, *, complete=True, plans=None, env="drawer"):
    res = {"successes": k, "episodes": n, "mean_steps": 30.0, "complete": complete, "iteration_ms_mean": 100.0}
    if plans is not None:
        res["chosen_plans"] = plans
    doc = {"provenance": {"device": "NVIDIA H200"}, "results": {rt.PLANNER[run]: res}}
    name = f"rq2_{env}_{run}_seed{seed}.json" if budget is None else f"rq2_{env}_{run}_{budget}_seed{seed}.json"
    (folder / name).write_text(json.dumps(doc))


def test_table_rows_pool_and_fisher(tmp_path):
    for seed, (ks, kc) in enumerate(((99, 3), (97, 1)), start=1):
        _write(tmp_path, "select", 176, seed, ks, 100)
        _write(tmp_path, "cem", 176, seed, kc, 100, plans=PLANS)
    _write(tmp_path, "cemdata", 176, 1, 2, 50, complete=False)  # cut: listed, no test, not pooled
    _write(tmp_path, "select", 64, 1, 90, 100)
    _write(tmp_path, "cemimage", 64, 1, 0, 100, plans={"plans": 30, "chosen_image_score_mean": -0.3,
                                                       "executed_abs_xyz_mean": 0.035, "executed_abs_gripper_mean": 0.2})
    (tmp_path / "rq2_drawer_cpu_diag_cem_176.json").write_text("{}")  # not a run name: ignored
    out = rt.table(rt.load(tmp_path))
    lines = out.splitlines()
    assert lines[2].startswith("| select | 64 | 1 | 90/100 |")  # budgets in order, select first
    seed2 = next(ln for ln in lines if ln.startswith("| cem | 176 | 2 |"))
    assert f"| {stats.fisher_exact([[1, 99], [97, 3]]).pvalue:.2g} |" in seed2
    assert "| 0.900 | 0.034 / 0.250 |" in seed2 and "100.0 (NVIDIA H200)" in seed2
    pooled = next(ln for ln in lines if ln.startswith("| **cem** | 176 |"))
    assert "| pooled 1,2 | **4/200** |" in pooled
    lo, hi = wilson(4, 200)
    assert f"{lo:.3f}-{hi:.3f}" in pooled
    assert f"| {stats.fisher_exact([[4, 196], [196, 4]]).pvalue:.2g} |" in pooled
    cut = next(ln for ln in lines if ln.startswith("| cemdata | 176 | 1 |"))
    assert "2/50 (cut)" in cut and cut.endswith("|  |")
    assert not any(ln.startswith("| **cemdata**") for ln in lines)
    b1 = next(ln for ln in lines if ln.startswith("| cemimage | 64 | 1 |"))  # B1 reads the "cem-image" result
    assert "|  | 0.035 / 0.200 |" in b1 and f"| {stats.fisher_exact([[0, 100], [90, 10]]).pvalue:.2g} |" in b1


def test_bad_folders_are_refused(tmp_path, capsys):
    assert rt.main([str(tmp_path)]) == 2
    assert "no rq2_" in capsys.readouterr().err
    (tmp_path / "rq2_drawer_cem_64_seed1.json").write_text(json.dumps({"results": {"select": {}}}))
    assert rt.main([str(tmp_path)]) == 2
    assert "not a closed_loop result of planner 'cem'" in capsys.readouterr().err


def test_b3_is_tested_against_the_smallest_select_budget(tmp_path):
    """bc (B3) files carry no budget; its row reads budget 1 and its Fisher test names the select budget it used."""
    for seed, (ks, kb) in enumerate(((99, 83), (100, 80)), start=1):
        _write(tmp_path, "select", 64, seed, ks, 100)
        _write(tmp_path, "select", 176, seed, 98, 100)
        _write(tmp_path, "bc", None, seed, kb, 100)
    _write(tmp_path, "select", 16, 1, 100, 100)  # seed 1 only: the pooled test falls back to 64
    _write(tmp_path, "cemimagedata", 176, 1, 0, 100)
    _write(tmp_path, "bc", 64, 1, 50, 100)  # bc with a budget, and select without one, are not run names: ignored
    _write(tmp_path, "select", None, 3, 1, 100)
    runs = rt.load(tmp_path)
    assert ("drawer", "bc", 64, 1) not in runs and not any(s == 3 for *_, s in runs)
    lines = rt.table(runs).splitlines()
    b3 = next(ln for ln in lines if ln.startswith("| bc | 1 | 1 |"))
    assert f"| {stats.fisher_exact([[83, 17], [100, 0]]).pvalue:.2g} (select at 16) |" in b3
    pooled = next(ln for ln in lines if ln.startswith("| **bc** | 1 | pooled 1,2 | **163/200** |"))
    assert pooled.endswith(f"| {stats.fisher_exact([[163, 37], [199, 1]]).pvalue:.2g} (select at 64) |")
    b1 = next(ln for ln in lines if ln.startswith("| cemimagedata | 176 | 1 | 0/100 |"))
    assert b1.endswith(f"| {stats.fisher_exact([[0, 100], [98, 2]]).pvalue:.2g} |")


def test_envs_are_never_mixed(tmp_path):
    """Two envs' runs in one folder: a table per env under its name, each run tested against its own env's select."""
    _write(tmp_path, "select", 176, 1, 10, 100, env="pick")
    _write(tmp_path, "bc", None, 1, 9, 100, env="pick")
    _write(tmp_path, "select", 176, 1, 1, 100, env="place")
    _write(tmp_path, "bc", None, 1, 1, 100, env="place")
    out = rt.table(rt.load(tmp_path))
    pick, place = out.split("**place**")
    assert pick.startswith("**pick**") and "| bc | 1 | 1 | 9/100 |" in pick and "1/100" not in pick
    assert "| select | 176 | 1 | 1/100 |" in place and "9/100" not in place and "10/100" not in place
    p_pick = stats.fisher_exact([[9, 91], [10, 90]]).pvalue
    assert f"| {p_pick:.2g} (select at 176) |" in pick
    only_pick = {k: v for k, v in rt.load(tmp_path).items() if k[0] == "pick"}
    assert "**" not in rt.table(only_pick)  # one env: no heading
