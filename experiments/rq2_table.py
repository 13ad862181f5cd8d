"""Markdown table of RQ2 (flow-prior candidates against CEM at equal compute) from experiments/gpu_rq2.sh's JSONs.

    python -m experiments.rq2_table experiments/results/rq2_equal_compute_drawer_gpu

Reads <dir>/rq2_<env>_<run>_<budget>_seed<S>.json (experiments.closed_loop output, one planner each; run is select,
cem, cemdata, cemimage (baseline B1) or cemlang (B2)) and prints one row per run, budget and seed, then a pooled row
per run and budget over its complete seeds. Each row has the successes with the 95% Wilson interval, mean episode steps, ms per MPC iteration with the
device that ran it, and what the chosen chunks were (``chosen_plans``: the value's mean predicted success of the chosen
chunk, the mean |xyz| and |gripper| of the executed actions; blank for results written before it existed). Against
select at the same budget and seeds it gives Fisher's exact test (two-sided; the seed fixes the scenes and
instructions, but the JSONs hold no per-episode outcomes, so the test is the unpaired one). Cut runs (``complete``
false) are marked and left out of the pooled rows and tests.
"""
from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from scipy import stats

from experiments.common import closed_loop_results
from jvf.evaluate import wilson

NAME = re.compile(r"^rq2_(?P<env>[a-z]+)_(?P<run>select|cemdata|cemimage|cemlang|cem)_(?P<budget>\d+)_seed(?P<seed>\d+)\.json$")
# run -> the JSON's planner
PLANNER = {"select": "select", "cem": "cem", "cemdata": "cem", "cemimage": "cem-image", "cemlang": "cem-lang"}
ORDER = ("select", "cem", "cemdata", "cemimage", "cemlang")


def load(folder: Path) -> dict:
    """-> {(run, budget, seed): (result dict, device)}; raises ValueError on a file that is not one."""
    runs = {(m["run"], int(m["budget"]), int(m["seed"])): (res, doc.get("provenance", {}).get("device", "?"))
            for m, doc, res in closed_loop_results(folder, "rq2_*_seed*.json", NAME, lambda m: PLANNER[m["run"]])}
    if not runs:
        raise ValueError(f"no rq2_<env>_<run>_<budget>_seed<S>.json files in {folder}")
    return runs


def _fisher(k: int, n: int, kb: int, nb: int) -> float:
    return float(stats.fisher_exact([[k, n - k], [kb, nb - kb]]).pvalue)


def _plans(res: dict) -> str:
    """The two chosen-plan cells: predicted success (blank for B1, whose score is an image distance) and the executed
    mean |xyz| / |gripper| (both blank when the result predates ``chosen_plans``)."""
    cp = res.get("chosen_plans") or {}
    if not cp.get("plans"):
        return " | "
    p = cp.get("chosen_success_prob_mean")
    return (f"{'' if p is None else format(p, '.3f')} | {cp['executed_abs_xyz_mean']:.3f} / "
            f"{cp['executed_abs_gripper_mean']:.3f}")


def table(runs: dict) -> str:
    lines = ["| run | rollouts per plan | seed | successes | 95% Wilson | mean steps | ms per MPC iteration (device) | "
             "chosen chunk's predicted success | executed mean abs xyz / gripper | vs select (Fisher p) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    keys = sorted(runs, key=lambda k: (k[1], ORDER.index(k[0]), k[2]))
    groups = list(dict.fromkeys((r, b) for r, b, _ in keys))

    def complete(key):
        return key in runs and bool(runs[key][0].get("complete"))

    for run, budget in groups:
        seeds = [s for r, b, s in keys if (r, b) == (run, budget)]
        for s in seeds:
            res, device = runs[(run, budget, s)]
            k, n = int(res["successes"]), int(res["episodes"])
            lo, hi = wilson(k, n)
            base = ("select", budget, s)
            p = ""
            if run != "select" and complete((run, budget, s)) and complete(base):
                rb = runs[base][0]
                p = f"{_fisher(k, n, int(rb['successes']), int(rb['episodes'])):.2g}"
            ms = res.get("iteration_ms_mean")
            ms_txt = f"{ms:.1f} ({device})" if ms is not None else f"({device})"
            note = "" if res.get("complete") else " (cut)"
            lines.append(f"| {run} | {budget} | {s} | {k}/{n}{note} | {lo:.3f}-{hi:.3f} | "
                         f"{float(res['mean_steps']):.1f} | {ms_txt} | {_plans(res)} | {p} |")
        full = [s for s in seeds if complete((run, budget, s))]
        if len(full) > 1:
            k = sum(int(runs[(run, budget, s)][0]["successes"]) for s in full)
            n = sum(int(runs[(run, budget, s)][0]["episodes"]) for s in full)
            lo, hi = wilson(k, n)
            p = ""
            if run != "select" and all(complete(("select", budget, s)) for s in full):
                kb = sum(int(runs[("select", budget, s)][0]["successes"]) for s in full)
                nb = sum(int(runs[("select", budget, s)][0]["episodes"]) for s in full)
                p = f"{_fisher(k, n, kb, nb):.2g}"
            lines.append(f"| **{run}** | {budget} | pooled {','.join(map(str, full))} | **{k}/{n}** | "
                         f"{lo:.3f}-{hi:.3f} | | | | | {p} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.rq2_table", description=__doc__.split("\n")[0])
    ap.add_argument("folder")
    folder = Path(ap.parse_args(argv).folder)
    try:
        print(table(load(folder)))
        return 0
    except ValueError as e:  # no run files, or a file that is not a closed_loop result
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
