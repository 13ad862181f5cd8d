"""Markdown table of the generalisation metric: closed-loop success per scene split (envs.splits: train,
heldout_color, heldout_layout, heldout_light) for each planner, from experiments.closed_loop JSONs.

    python -m experiments.split_table experiments/results/generalization_drawer_cpu

Reads every ``*.json`` in the folder that is an ``experiments.closed_loop`` result (its ``split``, ``seed`` and
``results``; the seed of files written before the field existed is read from the recorded command). One row per
planner, K, split and seed: the successes with the 95% Wilson interval, mean episode steps, and Fisher's exact test
(two-sided, unpaired: the JSONs hold no per-episode outcomes) against the same planner, K and seed on split
``train``. Rows of runs cut by a time limit (``complete`` false) are marked and get no test.
"""
from __future__ import annotations

import json
import re
import sys
from pathlib import Path

from scipy import stats

from envs.splits import SCENE_SPLITS
from experiments.common import folder_table_main
from jvf.evaluate import wilson

_SEED = re.compile(r"--seed[ =](\d+)")


def _seed(doc: dict) -> int:
    if "seed" in doc:
        return int(doc["seed"])
    m = _SEED.search(str(doc.get("provenance", {}).get("command", "")))
    return int(m.group(1)) if m else 0  # closed_loop's default seed


def load(folder: Path) -> dict:
    """-> {(planner, K, split, seed): (result, device, file name)}; raises ValueError on a closed_loop-shaped file
    whose fields are broken, on two files giving the same key, and when the folder holds no result."""
    runs = {}
    for path in sorted(folder.glob("*.json")):
        try:
            doc = json.loads(path.read_text())
        except (OSError, ValueError) as e:
            raise ValueError(f"{path}: cannot read ({e})") from None
        if not isinstance(doc, dict) or "results" not in doc or "split" not in doc:
            continue  # another kind of JSON (a manifest, a table's source)
        if doc["split"] not in SCENE_SPLITS:
            raise ValueError(f"{path}: split {doc['split']!r} is not one of {', '.join(SCENE_SPLITS)}")
        device = doc.get("provenance", {}).get("device", "?")
        for planner, res in doc["results"].items():
            try:
                int(res["successes"]), int(res["episodes"]), float(res["mean_steps"])
            except (KeyError, TypeError, ValueError) as e:
                raise ValueError(f"{path}: planner {planner!r} is not a closed_loop result ({e})") from None
            key = (planner, int(res.get("K", 0)), doc["split"], _seed(doc))
            if key in runs:
                raise ValueError(f"{path} and {runs[key][2]} both hold {planner} K={key[1]} on {key[2]}, seed {key[3]}")
            runs[key] = (res, device, path.name)
    if not runs:
        raise ValueError(f"no experiments.closed_loop result in {folder}")
    return runs


def table(runs: dict) -> str:
    lines = ["| planner | K | split | seed | successes | 95% Wilson | mean steps | device | vs train (Fisher p) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for key in sorted(runs, key=lambda k: (k[0], k[1], k[3], SCENE_SPLITS.index(k[2]))):
        planner, K, split, seed = key
        res, device, _ = runs[key]
        k, n = int(res["successes"]), int(res["episodes"])
        lo, hi = wilson(k, n)
        base = runs.get((planner, K, "train", seed))
        p = ""
        if split != "train" and base and res.get("complete") and base[0].get("complete"):
            kb, nb = int(base[0]["successes"]), int(base[0]["episodes"])
            p = f"{stats.fisher_exact([[k, n - k], [kb, nb - kb]]).pvalue:.2g}"
        cut = "" if res.get("complete") else " (cut)"
        lines.append(f"| {planner} | {K} | {split} | {seed} | {k}/{n}{cut} | {lo:.3f}-{hi:.3f} | "
                     f"{float(res['mean_steps']):.1f} | {device} | {p} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    return folder_table_main(argv, "python -m experiments.split_table", __doc__, load, table)


if __name__ == "__main__":
    sys.exit(main())
