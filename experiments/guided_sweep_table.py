"""Markdown table of guided-planner variants from experiments/gpu_guided_sweep.sh's closed-loop JSONs.

    python -m experiments.guided_sweep_table experiments/results/guided_sweep_drawer_gpu_h100 --baseline base

Reads <dir>/guided_<env>_<variant>_seed<S>.json (experiments.closed_loop output, one planner each) and prints one row
per variant and seed, then one pooled row per variant over the seeds it ran. Each row has successes with the 95%
Wilson interval, mean episode steps and the planner config's guidance fields. Against the baseline variant, over the
seeds both ran, it gives Fisher's exact test (two-sided). Both variants of a seed ran on the same scenes and
instructions, since the seed fixes the reset and text keys, but the JSONs hold no per-episode outcomes, so the test
is the unpaired one. Cut runs (``complete`` false) are marked and are left out of the pooled rows and tests.
"""
from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from scipy import stats

from experiments.common import closed_loop_results
from jvf.evaluate import wilson

NAME = re.compile(r"^guided_(?P<env>[a-z]+)_(?P<variant>[A-Za-z0-9]+)_seed(?P<seed>\d+)\.json$")
FIELDS = ("alpha_schedule", "guide_score", "trust_radius")


def load(folder: Path) -> dict:
    """-> {(variant, seed): result dict of the guided planner}; raises ValueError on a file that is not one."""
    runs = {(m["variant"], int(m["seed"])): res
            for m, _, res in closed_loop_results(folder, "guided_*_seed*.json", NAME, lambda m: "guided")}
    if not runs:
        raise ValueError(f"no guided_<env>_<variant>_seed<S>.json files in {folder}")
    return runs


def config_fields(cfg: str) -> str:
    """The guidance fields of a GuidedConfig repr, e.g. "alpha_schedule=AlphaSchedule(...), guide_score='log_prob'"."""
    out = []
    for f in FIELDS:
        m = re.search(rf"{f}=((?:\w+\([^)]*\))|[^,)]+)", cfg)
        if m:
            out.append(f"{f}={m.group(1)}")
    return ", ".join(out)


def table(runs: dict, baseline: str) -> str:
    variants = list(dict.fromkeys(v for v, _ in sorted(runs, key=lambda k: (k[0] != baseline, k))))
    lines = ["| variant | seed | successes | 95% Wilson | mean steps | vs baseline (Fisher p) | config |",
             "|---|---|---|---|---|---|---|"]

    def row(v, seed, k, n, steps, p, cfg, note=""):
        lo, hi = wilson(k, n)
        p_txt = "" if p is None else f"{p:.3g}"
        lines.append(f"| {v} | {seed} | {k}/{n}{note} | {lo:.3f}-{hi:.3f} | {steps} | {p_txt} | {cfg} |")

    def fisher(k, n, kb, nb):
        return stats.fisher_exact([[k, n - k], [kb, nb - kb]]).pvalue

    for v in variants:
        seeds = sorted(s for vv, s in runs if vv == v)
        for s in seeds:
            r = runs[(v, s)]
            k, n = int(r["successes"]), int(r["episodes"])
            b = runs.get((baseline, s))
            p = None
            if v != baseline and b is not None and r.get("complete") and b.get("complete") and n == b["episodes"]:
                p = fisher(k, n, int(b["successes"]), int(b["episodes"]))
            row(v, s, k, n, f"{float(r['mean_steps']):.1f}", p, config_fields(r["planner_config"]),
                "" if r.get("complete") else " (cut)")
        full = [s for s in seeds if runs[(v, s)].get("complete")]
        if len(full) > 1:
            k = sum(int(runs[(v, s)]["successes"]) for s in full)
            n = sum(int(runs[(v, s)]["episodes"]) for s in full)
            both = [s for s in full if runs.get((baseline, s), {}).get("complete")]
            p = None
            if v != baseline and both == full:
                kb = sum(int(runs[(baseline, s)]["successes"]) for s in both)
                nb = sum(int(runs[(baseline, s)]["episodes"]) for s in both)
                p = fisher(k, n, kb, nb)
            row(f"**{v}**", "pooled " + ",".join(map(str, full)), k, n, "", p, "")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.guided_sweep_table", description=__doc__.split("\n")[0])
    ap.add_argument("folder")
    ap.add_argument("--baseline", default="base", help="the variant the others are tested against")
    args = ap.parse_args(argv)
    try:
        runs = load(Path(args.folder))
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if not any(v == args.baseline for v, _ in runs):
        print(f"error: no runs of the baseline variant {args.baseline!r} in {args.folder}", file=sys.stderr)
        return 2
    print(table(runs, args.baseline))
    return 0


if __name__ == "__main__":
    sys.exit(main())
