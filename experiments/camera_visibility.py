"""How much of the blocks each camera shows (issue 6, instruction discrimination): the value can only ground a colour
word in pixels the camera sees.

    python -m experiments.camera_visibility --data data/pick_seg_seed3 data/pick_near_seed3 \
        --out experiments/results/camera_visibility_pick.json

For every dataset (generated with block masks, ``block_seg``) it counts, from the renderer's own segmentation:
- the pixels of each block in the first frame of every episode (the blocks on the table);
- the pixels of the episode's moved block (the instruction's first object, ``specs[:, 1]``) in every step where the
  episode's own instruction succeeds (for pick: the block is held up between the fingers).
Datasets generated with the same env, seed and episode count hold the same episodes, so cameras compare paired.
Writes the JSON (``--out``) and a markdown table beside it.
"""
from __future__ import annotations

import argparse
import sys

import numpy as np

from experiments.common import provenance, write_json_and_markdown
from jvf import data as data_mod


def visibility(ds: data_mod.Dataset) -> dict:
    """-> pixel statistics of one dataset (see the module docstring)."""
    if "block_seg" not in ds.optional_fields:
        raise data_mod.DataError(f"{str(ds.root)!r} has no block masks (block_seg); regenerate it with this jvf")
    table, held = [], []
    for e in range(len(ds)):
        ep = ds.episode(e)
        seg = np.asarray(ep["block_seg"])  # [T+1, H, W] u8: k + 1 where block k shows
        table.extend(int((seg[0] == k + 1).sum()) for k in range(len(ep["block_colors"])))
        moved = int(ep["specs"][1])
        own = np.asarray(ep["success"])[: int(ep["valid_steps"]) + 1, int(ep["instruction"])]  # [<=T+1] bool
        counts = (seg[: own.shape[0]] == moved + 1).reshape(own.shape[0], -1).sum(1)  # [<=T+1]
        held.extend(int(c) for c in counts[own])
    table, held = np.asarray(table), np.asarray(held)

    def stats(x):
        if x.size == 0:
            return {"n": 0}
        return {"n": int(x.size), "mean": float(x.mean()), "median": float(np.median(x)), "min": int(x.min()),
                "frac_at_most_2": float((x <= 2).mean()), "frac_zero": float((x == 0).mean())}

    return {"data": str(ds.root), "camera": ds.config.get("camera", "front"), "env": ds.config["env"],
            "seed": ds.config["seed"], "episodes": len(ds), "image_size": ds.image_size,
            "block_px_first_frame": stats(table), "moved_block_px_in_success": stats(held)}


def markdown(res: dict) -> str:
    lines = ["# Block pixels per camera", "", f"`{res['provenance']['command']}`", "",
             f"Git revision {res['provenance']['git_revision']}. Pixels of a 64x64 frame from the renderer's block "
             "masks. First frame: every block on the table. In success: the instruction's moved block in every "
             "step where the own instruction succeeds.", "",
             "| dataset | camera | episodes | block px, first frame: mean (min) | moved block px in success: "
             "median / mean | share <= 2 px | states |", "|---|---|---|---|---|---|---|"]
    for r in res["datasets"]:
        a, b = r["block_px_first_frame"], r["moved_block_px_in_success"]
        moved = (f"{b['median']:.0f} / {b['mean']:.1f} | {b['frac_at_most_2']:.2f} | {b['n']}" if b["n"]
                 else "- | - | 0")
        lines.append(f"| `{r['data']}` | {r['camera']} | {r['episodes']} | {a['mean']:.1f} ({a['min']}) | {moved} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.camera_visibility", description=__doc__.split("\n")[0])
    ap.add_argument("--data", nargs="+", required=True, help="datasets with block masks")
    ap.add_argument("--out", required=True, help="JSON path (a .md table is written beside it)")
    args = ap.parse_args(argv)
    try:
        rows = [visibility(data_mod.Dataset(d)) for d in args.data]
    except data_mod.DataError as e:
        print(f"camera_visibility: error: {e}", file=sys.stderr)
        return 2
    res = {"provenance": provenance(), "datasets": rows}
    write_json_and_markdown(args.out, res, markdown(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
