"""Do a dataset's frames, colours and success labels agree? (issue 6: rules out a data bug behind poor grounding)

    python -m experiments.label_consistency --data data/pick_seg_seed3 \
        --out experiments/results/label_consistency_pick_seed3.json

Needs block masks (``block_seg``). Three checks, each against the simulator's own record:

1. colour: the mean colour of each block's mask in the first frame is nearest (in chromaticity) to the palette
   colour ``block_colors`` names for that block (blocks of fewer than 3 visible pixels are skipped);
2. lifted block: in pick episodes whose own instruction succeeds, the highest block (``objects`` z) two steps after
   the first success is the block the instruction names;
3. moved mask: in those states, the block whose mask moved most since the first frame (or vanished, e.g. hidden by
   the fingers) is that block.

Writes the counts as JSON and a markdown table beside it.
"""
from __future__ import annotations

import argparse
import sys

import numpy as np

from experiments.common import markdown_head, provenance, write_json_and_markdown


def _centroid(seg: np.ndarray, i: int) -> np.ndarray:
    ys, xs = np.nonzero(seg == i + 1)
    return np.array([ys.mean(), xs.mean()]) if len(ys) else np.array([np.nan, np.nan])


def check(ds) -> dict:
    from envs.splits import COLOR_RGB
    from envs.tasks import ALL_SPECS, TASK_IDS

    pal = COLOR_RGB[:, :3] / COLOR_RGB[:, :3].max(1, keepdims=True)  # [C, 3] chromaticity
    colour = {"blocks": 0, "match": 0}
    lifted = {"episodes": 0, "highest_is_own": 0, "mask_moved_most_is_own": 0, "own_mask_hidden": 0}
    for g in range(len(ds)):
        ep = ds.episode(g)
        im0 = np.asarray(ep["images"][0], np.float64) / 255.0  # [h, w, 3]
        seg = np.asarray(ep["block_seg"])  # [T+1, h, w]
        bc = np.asarray(ep["block_colors"])
        for i in range(len(bc)):
            m = seg[0] == i + 1
            if m.sum() < 3:
                continue
            rgb = im0[m].mean(0)
            colour["blocks"] += 1
            colour["match"] += int(np.argmin(np.linalg.norm(rgb / max(rgb.max(), 1e-6) - pal, axis=1)) == bc[i])
        j = int(ep["instruction"])
        task, a, _ = ALL_SPECS[j]
        own = np.asarray(ep["success"])[:, j]
        if task != TASK_IDS["pick"] or not own.any():
            continue
        t = min(int(np.argmax(own)) + 2, len(own) - 1)
        z = np.asarray(ep["objects"])[t][:9].reshape(3, 3)[:, 2]  # block heights
        shift = np.array([np.linalg.norm(_centroid(seg[t], i) - _centroid(seg[0], i)) for i in range(3)])
        hidden = np.isnan(shift)
        moved = np.where(hidden, np.inf, shift)  # a vanished mask counts as the most moved
        lifted["episodes"] += 1
        lifted["highest_is_own"] += int(np.argmax(z) == a)
        lifted["mask_moved_most_is_own"] += int(np.argmax(moved) == a)
        lifted["own_mask_hidden"] += int(hidden[a])
    return {"colour": colour, "lifted": lifted}


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ap = argparse.ArgumentParser(prog="python -m experiments.label_consistency", description=__doc__.split("\n")[0])
    ap.add_argument("--data", required=True, help="a dataset with block masks")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    from jvf import data as data_mod

    try:
        ds = data_mod.Dataset(args.data)
    except data_mod.DataError as e:
        print(f"error: dataset: {e}", file=sys.stderr)
        return 2
    if "block_seg" not in ds.optional_fields:
        print(f"error: {args.data} has no block masks (block_seg); regenerate it", file=sys.stderr)
        return 2
    res = {"provenance": dict(provenance(), command="python -m experiments.label_consistency " + " ".join(argv)),
           "data": args.data, **check(ds)}
    c, lf = res["colour"], res["lifted"]
    md = "\n".join(markdown_head(f"Frames, colours and labels of `{args.data}`", res) + [
        f"Git revision {res['provenance']['git_revision']}.", "",
        "| check | agree | of |", "|---|---|---|",
        f"| first-frame mask colour is the palette colour `block_colors` names | {c['match']} | {c['blocks']} |",
        f"| pick success: the highest block is the instruction's block | {lf['highest_is_own']} | {lf['episodes']} |",
        f"| pick success: the most-moved (or vanished) mask is the instruction's block | "
        f"{lf['mask_moved_most_is_own']} | {lf['episodes']} |", "",
        f"In {lf['own_mask_hidden']} of the {lf['episodes']} pick successes the held block has no visible "
        "pixel."]) + "\n"
    write_json_and_markdown(args.out, res, md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
