"""Summarise folders of closed-loop MCAP logs side by side (what the planner predicted against what happened).

    python -m experiments.plan_log_summary select=runs/select guided=runs/guided \
        --out experiments/results/guided_variants_drawer_cpu.json

Each argument is LABEL=FOLDER, a folder of ``plan-*.mcap`` episode logs (``experiments.closed_loop --log-dir`` or
``python -m jvf.plan --log``). Per run: successes / episodes with the 95% Wilson interval. Per episode, from the logs
alone (no checkpoints, no simulation):
  success, steps                 the logged outcome (steps: executed actions);
  final_chosen_score             the chosen candidate's predicted score at the last plan (the value's logit);
  candidate_spread_median        median over plans of (best - median) candidate score: how much selection can choose;
  min_gripper                    the smallest gripper opening s[6] (about 0 means the fingers closed on nothing);
  ee_y_abs_max                   the largest |end-effector y| (the drawer handle sits at y = 0);
  ee_x_travel                    max ee x minus the last ee x (how far the hand pulled back towards the robot);
  action_xyz_mean_abs            mean |delta xyz| of the executed actions.
Writes the JSON (``--out``) and a markdown table beside it (``.md``).
"""
from __future__ import annotations

import argparse
import glob
import os
import sys

import numpy as np

from experiments.common import provenance, write_json
from jvf.evaluate import wilson
from jvf.logs import LogError, read_log

FIELDS = ("success", "steps", "final_chosen_score", "candidate_spread_median", "min_gripper", "ee_y_abs_max",
          "ee_x_travel", "action_xyz_mean_abs")


def episode_summary(path: str) -> dict:
    log = read_log(path)
    if log.error:
        raise LogError(f"{path}: {log.error}")
    st = log.states()  # [T+1, 7]
    acts = log.actions()  # [T, 7]
    plans = [m.data for m in log.topic("/plan")]
    if not plans or len(st) == 0:
        raise LogError(f"{path}: no /plan or /state messages (not a planning log?)")
    scores = [np.asarray(p["candidate_values"], np.float64) for p in plans]
    return {
        "file": os.path.basename(path),
        "success": bool(log.success),
        "steps": int(len(acts)),
        "final_chosen_score": float(scores[-1][int(plans[-1]["chosen"])]) if int(plans[-1]["chosen"]) >= 0 else None,
        "candidate_spread_median": float(np.median([s.max() - np.median(s) for s in scores])),
        "min_gripper": float(st[:, 6].min()),
        "ee_y_abs_max": float(np.abs(st[:, 1]).max()),
        "ee_x_travel": float(st[:, 0].max() - st[-1, 0]),
        "action_xyz_mean_abs": float(np.abs(acts[:, :3]).mean()) if len(acts) else 0.0,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", help="LABEL=FOLDER of plan-*.mcap logs")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    out = {"provenance": provenance(), "runs": {}}
    for arg in args.runs:
        label, sep, folder = arg.partition("=")
        files = sorted(glob.glob(os.path.join(folder, "*.mcap")))
        if not sep or not label or not files:
            print(f"error: {arg!r} must be LABEL=FOLDER with .mcap logs in FOLDER", file=sys.stderr)
            return 2
        try:
            eps = [episode_summary(f) for f in files]
        except LogError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        means = {k: float(np.mean([e[k] for e in eps if e[k] is not None])) for k in FIELDS}
        k = sum(e["success"] for e in eps)
        out["runs"][label] = {"folder": folder, "successes": k, "wilson95": list(wilson(k, len(eps))),
                              "episodes": eps, "mean": means}
    write_json(args.out, out)
    lines = [f"Closed-loop log summary. Made by `python -m experiments.plan_log_summary {' '.join(args.runs)} "
             f"--out {args.out}` at {out['provenance']['git_revision']}. Means over each run's episodes.", "",
             "| run | successes (95% Wilson) | " + " | ".join(FIELDS[1:]) + " |", "|---|---|" + "---|" * (len(FIELDS) - 1)]
    for label, r in out["runs"].items():
        lo, hi = r["wilson95"]
        lines.append(f"| {label} | {r['successes']}/{len(r['episodes'])} ({lo:.2f}-{hi:.2f}) | "
                     + " | ".join(f"{r['mean'][k]:.3g}" for k in FIELDS[1:]) + " |")
    md = os.path.splitext(args.out)[0] + ".md"
    with open(md + ".tmp", "w") as f:
        f.write("\n".join(lines) + "\n")
    os.replace(md + ".tmp", md)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
