"""experiments.guided_sweep_table on hand-made closed_loop JSONs: rows, pooled counts, Fisher's test, cut runs."""
from __future__ import annotations

import json

from scipy import stats

from experiments import guided_sweep_table as gst
from jvf.evaluate import wilson

CFG = ("GuidedConfig(K=16, H=10, num_steps=10, alpha_schedule=AlphaSchedule(kind='linear', scale=0.0005, "
       "ramp_up=True), at_clean_estimate=False, guide_score='{score}', trust_radius=None)")


def _write(folder, variant, seed, k, n, *, score="logit", complete=True):
    res = {"guided": {"successes": k, "episodes": n, "mean_steps": 30.0, "complete": complete,
                      "planner_config": CFG.format(score=score)}}
    (folder / f"guided_drawer_{variant}_seed{seed}.json").write_text(json.dumps({"results": res}))


def test_table_rows_pool_and_fisher(tmp_path):
    for seed, (kb, kl) in enumerate(((80, 90), (70, 95))):
        _write(tmp_path, "base", seed, kb, 100)
        _write(tmp_path, "lp", seed, kl, 100, score="log_prob")
    _write(tmp_path, "lp", 2, 10, 50, score="log_prob", complete=False)  # cut: listed, not pooled
    out = gst.table(gst.load(tmp_path), "base")
    lines = out.splitlines()
    assert lines[2].startswith("| base | 0 | 80/100 |")  # the baseline comes first
    pooled = next(ln for ln in lines if ln.startswith("| **lp** |"))
    assert "| pooled 0,1 | 185/200 |" in pooled
    p = stats.fisher_exact([[185, 15], [150, 50]]).pvalue
    assert f"| {p:.3g} |" in pooled
    lo, hi = wilson(185, 200)
    assert f"{lo:.3f}-{hi:.3f}" in pooled
    assert "| lp | 2 | 10/50 (cut) |" in out
    seed1 = next(ln for ln in lines if ln.startswith("| lp | 1 |"))
    assert f"| {stats.fisher_exact([[95, 5], [70, 30]]).pvalue:.3g} |" in seed1
    assert "guide_score='log_prob'" in seed1 and "scale=0.0005" in seed1


def test_bad_folders_are_refused(tmp_path, capsys):
    assert gst.main([str(tmp_path)]) == 2
    assert "no guided_" in capsys.readouterr().err
    _write(tmp_path, "lp", 0, 5, 10)
    assert gst.main([str(tmp_path), "--baseline", "base"]) == 2
    assert "baseline variant 'base'" in capsys.readouterr().err
    (tmp_path / "guided_drawer_base_seed0.json").write_text("{\"results\": {}}")
    assert gst.main([str(tmp_path)]) == 2
    assert "not a closed_loop result" in capsys.readouterr().err
