"""Markdown table of RQ2 (flow-prior candidates against CEM at equal compute) from experiments/gpu_rq2.sh's JSONs.

    python -m experiments.rq2_table experiments/results/rq2_equal_compute_drawer_gpu

Reads <dir>/rq2_<env>_<run>_<budget>_seed<S>.json (experiments.closed_loop output, one planner each) and
<dir>/rq2_<env>_bc_seed<S>.json (baseline B3, which ranks no candidates: its budget is its one scoring rollout). The
runs: select; cem and cemdata (CEM on the value, V-JEPA 2-AC's or the data's action scale); cemguard / cemguarddata
(the same with --disagreement-penalty, the exploitation guard); cemimage (baseline B1) and cemlang (B2), with
cemimagedata / cemlangdata at the data's scale; selectimage (select with --objective image: flow-prior candidates
ranked by B1's image energy); bc (B3). It prints one row per run, budget and seed, then a pooled row per run and
budget over its complete seeds. Each row has the successes with the 95% Wilson interval, mean episode steps, ms per
MPC iteration with the device that ran it, and what the chosen chunks were (``chosen_plans``: the value's mean
predicted success of the chosen chunk, the mean |xyz| and |gripper| of the executed actions; blank for results
written before it existed). Against select at the same budget and seeds (for B3, select at the smallest budget run on
those seeds, named in the cell) it gives Fisher's exact test (two-sided; the seed fixes the scenes and instructions,
but the JSONs hold no per-episode outcomes, so the test is the unpaired one). Cut runs (``complete`` false) are
marked and left out of the pooled rows and tests. A folder with several envs' runs gets one table per env, each under
its name: runs and tests never mix envs.
"""
from __future__ import annotations

import re
import sys
from pathlib import Path

from scipy import stats

from experiments.common import closed_loop_results, folder_table_main
from jvf.evaluate import wilson

# run -> the JSON's planner, in the table's row order
PLANNER = {"select": "select", "cem": "cem", "cemdata": "cem", "cemguard": "cem", "cemguarddata": "cem",
           "cemimage": "cem-image", "cemimagedata": "cem-image", "cemlang": "cem-lang", "cemlangdata": "cem-lang",
           "selectimage": "select", "bc": "bc"}
ORDER = tuple(PLANNER)
_RUNS = "|".join(sorted(PLANNER, key=len, reverse=True))  # longest first, so "cemdata" is not read as "cem"
NAME = re.compile(rf"^rq2_(?P<env>[a-z]+)_(?P<run>{_RUNS})(?:_(?P<budget>\d+))?_seed(?P<seed>\d+)\.json$")
NO_BUDGET = ("bc",)  # runs named without a budget: B3 draws one chunk and scores it with one rollout


def _name_ok(m) -> bool:
    return (m["budget"] is None) == (m["run"] in NO_BUDGET)


def load(folder: Path) -> dict:
    """-> {(env, run, budget, seed): (result dict, device)}; raises ValueError on a file that is not one."""
    runs = {(m["env"], m["run"], int(m["budget"] or 1), int(m["seed"])):
            (res, doc.get("provenance", {}).get("device", "?"))
            for m, doc, res in closed_loop_results(folder, "rq2_*_seed*.json", NAME, lambda m: PLANNER[m["run"]])
            if _name_ok(m)}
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
    """One env's table, or with several envs in ``runs`` one per env, each under a bold heading of its name."""
    envs = sorted({e for e, *_ in runs})
    parts = [(f"**{env}**\n\n" if len(envs) > 1 else "") +
             _env_table({k[1:]: v for k, v in runs.items() if k[0] == env}) for env in envs]
    return "\n\n".join(parts)


def _env_table(runs: dict) -> str:
    """{(run, budget, seed): (result, device)} of one env -> its markdown table."""
    lines = ["| run | rollouts per plan | seed | successes | 95% Wilson | mean steps | ms per MPC iteration (device) | "
             "chosen chunk's predicted success | executed mean abs xyz / gripper | vs select (Fisher p) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    keys = sorted(runs, key=lambda k: (k[1], ORDER.index(k[0]), k[2]))
    groups = list(dict.fromkeys((r, b) for r, b, _ in keys))

    def complete(key):
        return key in runs and bool(runs[key][0].get("complete"))

    def base_budget(run, budget, seeds):
        """select's budget to test against: the same, else (B3) the smallest with complete runs on all the seeds."""
        if run not in NO_BUDGET:
            return budget
        found = sorted(b for r, b, _ in runs if r == "select" and all(complete(("select", b, s)) for s in seeds))
        return found[0] if found else None

    def vs(run, budget, bb, p):
        return "" if bb is None else f"{p:.2g}" + (f" (select at {bb})" if bb != budget else "")

    for run, budget in groups:
        seeds = [s for r, b, s in keys if (r, b) == (run, budget)]
        for s in seeds:
            res, device = runs[(run, budget, s)]
            k, n = int(res["successes"]), int(res["episodes"])
            lo, hi = wilson(k, n)
            bb = base_budget(run, budget, [s])
            p = ""
            if run != "select" and complete((run, budget, s)) and complete(("select", bb, s)):
                rb = runs[("select", bb, s)][0]
                p = vs(run, budget, bb, _fisher(k, n, int(rb['successes']), int(rb['episodes'])))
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
            bb = base_budget(run, budget, full)
            if run != "select" and all(complete(("select", bb, s)) for s in full):
                kb = sum(int(runs[("select", bb, s)][0]["successes"]) for s in full)
                nb = sum(int(runs[("select", bb, s)][0]["episodes"]) for s in full)
                p = vs(run, budget, bb, _fisher(k, n, kb, nb))
            lines.append(f"| **{run}** | {budget} | pooled {','.join(map(str, full))} | **{k}/{n}** | "
                         f"{lo:.3f}-{hi:.3f} | | | | | {p} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    return folder_table_main(argv, "python -m experiments.rq2_table", __doc__, load, table)


if __name__ == "__main__":
    sys.exit(main())
