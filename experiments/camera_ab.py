"""Camera A/B (issue 6, instruction discrimination): the same episodes rendered from two scene cameras, every stage
trained from scratch on each, the value scored on the same fresh episodes.

    python -m experiments.camera_ab --env pick --config small \
        --train front=data/pick_seg_seed2 near=data/pick_near_seed2 \
        --eval front=data/pick_seg_seed3 near=data/pick_near_seed3 \
        --work /tmp/camera_ab --text-table .jvf_text/minilm_table.npz \
        --out experiments/results/camera_ab_pick_cpu.json

``--train`` and ``--eval`` name one dataset per camera (``camera=dir``). Each dataset must have been generated with
that camera (its manifest says so), and the datasets of one role must hold the same episodes: the same env, seed,
episodes, source and noise, so that only the rendering differs. For each camera, ``jvf.pipeline.run`` trains every
stage into ``--work``/<camera>/<env> (stages already done there are kept), and ``jvf.evaluate.evaluate`` scores the
world model and the value on the last ``--heldout-fraction`` of the eval dataset's episodes, which no stage saw. The
block pixel counts of ``experiments.camera_visibility`` come with each row. Writes the JSON (``--out``) and a markdown
table beside it.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from experiments.camera_visibility import visibility
from experiments.common import provenance, write_json_and_markdown
from experiments.value_objectives import _dirty_files, _fmt
from jvf import data as data_mod
from jvf import evaluate, pipeline

PAIRED = ("env", "seed", "episodes", "shard_episodes", "source", "expert_noise", "split", "steps", "image_size")


class ABError(ValueError):
    pass


def _pairs(items: list[str], what: str) -> dict[str, str]:
    out = {}
    for it in items:
        cam, sep, path = it.partition("=")
        if not sep or not cam or not path:
            raise ABError(f"{what} takes camera=dataset_dir pairs, got {it!r}")
        if cam in out:
            raise ABError(f"{what} names camera {cam!r} twice")
        out[cam] = path
    return out


def open_paired(dirs: dict[str, str], env: str, what: str) -> dict[str, data_mod.Dataset]:
    """-> {camera: Dataset}, after checking each dataset's camera and env, and that all hold the same episodes."""
    out = {}
    for cam, d in dirs.items():
        try:
            ds = data_mod.Dataset(d)
        except data_mod.DataError as e:
            raise ABError(f"{what} {cam}: {e}") from None
        got = ds.config.get("camera", "front")
        if got != cam:
            raise ABError(f"{what} {cam}: {d!r} was rendered with camera {got!r}, not {cam!r}")
        if ds.config["env"] != env:
            raise ABError(f"{what} {cam}: {d!r} is a {ds.config['env']!r} dataset, not {env!r}")
        out[cam] = ds
    first = next(iter(out.values()))
    for cam, ds in out.items():
        differ = [k for k in PAIRED if ds.config.get(k) != first.config.get(k)]
        if differ:
            raise ABError(f"{what}: the datasets must hold the same episodes, but {cam}'s differs in "
                          f"{', '.join(differ)}")
        if not np.array_equal(_reset_keys(ds), _reset_keys(first)):
            raise ABError(f"{what}: the datasets must hold the same episodes, but {cam}'s episodes start from "
                          f"other reset keys")
    return out


def _reset_keys(ds: data_mod.Dataset) -> np.ndarray:
    """-> [E] u64: each episode's reset key (two u32) as one number."""
    k = np.concatenate([np.asarray(sh["reset_keys"]) for sh in ds.shards]).astype(np.uint64)  # [E, 2]
    return (k[:, 0] << np.uint64(32)) | k[:, 1]


def markdown(res: dict) -> str:
    lines = [f"# Camera A/B on {res['env']}: every stage trained per camera, value scored on fresh episodes", "",
             f"`{res['provenance']['command']}`", "",
             f"Git revision {res['provenance']['git_revision']}; config `{res['config']}`; trained on "
             f"{res['train_episodes']} episodes of each `--train` dataset (the same episodes, rendered per camera), "
             f"scored on the last {res['heldout_episodes']} episodes of each `--eval` dataset (again the same "
             f"episodes; no stage saw them); {res['provenance']['device']} ({res['provenance']['backend']}).", "",
             "| camera | block px, first frame | held block px (median) | AUC real | AUC imagined | own instruction "
             "first | misses: same task, other block | progress rho | WM / copy-last L1, H = 1, 5, 10 | "
             "success states | train s |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in res["rows"]:
        v, w, px = r["value"], r.get("world_model", {}), r["visibility"]
        wm = ", ".join(_fmt(w.get(f"h{h}", {}).get("ratio")) for h in (1, 5, 10)) if w else "-"
        held = px["moved_block_px_in_success"]
        lines.append(f"| {r['camera']} | {px['block_px_first_frame']['mean']:.1f} | "
                     f"{held['median'] if held['n'] else '-'} | {_fmt(v.get('auc_real'))} | "
                     f"{_fmt(v.get('auc_imagined'))} | {_fmt(v.get('own_ranks_first'))} | "
                     f"{_fmt(v.get('not_first_same_task_other_object'))} | {_fmt(v.get('progress_spearman_mean'))} | "
                     f"{wm} | {v.get('success_states')} | {r['train_seconds']:.0f} |")
    if res.get("git_dirty_files"):
        lines += ["", f"Uncommitted tracked files at run time: {', '.join(res['git_dirty_files'])}."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ap = argparse.ArgumentParser(prog="python -m experiments.camera_ab", description=__doc__.split("\n")[0])
    ap.add_argument("--env", required=True)
    ap.add_argument("--config", default="small")
    ap.add_argument("--train", nargs="+", required=True, help="camera=dataset_dir, one per camera")
    ap.add_argument("--eval", nargs="+", required=True, help="camera=dataset_dir, the same cameras, fresh episodes")
    ap.add_argument("--work", required=True, help="checkpoint dirs go to <work>/<camera>/<env>")
    ap.add_argument("--out", required=True, help="result JSON (the markdown table goes beside it)")
    ap.add_argument("--heldout-fraction", type=float, default=0.97,
                    help="share of each eval dataset's last episodes that is scored")
    ap.add_argument("--text-table", default=None)
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    import jvf

    jvf.enable_compilation_cache()
    try:
        if not 0.0 < args.heldout_fraction < 1.0:
            raise ABError(f"--heldout-fraction must be in (0, 1), got {args.heldout_fraction}")
        train_dirs, eval_dirs = _pairs(args.train, "--train"), _pairs(args.eval, "--eval")
        if set(train_dirs) != set(eval_dirs):
            raise ABError(f"--train names cameras {sorted(train_dirs)} but --eval {sorted(eval_dirs)}")
        train_ds = open_paired(train_dirs, args.env, "--train")
        eval_ds = open_paired(eval_dirs, args.env, "--eval")
        for cam in train_ds:
            if np.isin(_reset_keys(eval_ds[cam]), _reset_keys(train_ds[cam])).any():
                raise ABError(f"--eval {cam}: {eval_dirs[cam]!r} shares episodes with {train_dirs[cam]!r}; score on "
                              f"fresh episodes (another --seed)")
        cfg = pipeline.get_config(args.config)
    except (ABError, pipeline.PipelineError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    dirty = _dirty_files()
    rows = []
    for cam in train_dirs:
        out = Path(args.work) / cam / args.env
        print(f"[jvf] camera_ab: {cam}: training every stage into {out}", flush=True)
        t0 = time.perf_counter()
        try:
            man = pipeline.run(args.env, train_dirs[cam], out, cfg, progress=not args.no_progress,
                               text_table=args.text_table,
                               command=" ".join(["python", "-m", "experiments.camera_ab", *argv]))
        except pipeline.PipelineError as e:
            print(f"error: {cam}: {e}", file=sys.stderr)
            return 2
        seconds = sum(s["metrics"]["seconds"] for s in man["stages"].values())
        print(f"[jvf] camera_ab: {cam}: scoring on {eval_dirs[cam]} ({time.perf_counter() - t0:.0f} s so far)",
              flush=True)
        res = evaluate.evaluate(str(out), eval_dirs[cam], text_table=args.text_table, what=("wm", "value"),
                                heldout_fraction=args.heldout_fraction)
        rows.append({"camera": cam, "ckpt": str(out), "train_data": train_dirs[cam], "eval_data": eval_dirs[cam],
                     "train_seconds": seconds, "train_episodes": man["train_episodes"],
                     "world_model": res.get("world_model", {}), "value": res["value"],
                     "visibility": visibility(eval_ds[cam])})
    first = rows[0]
    payload = {"provenance": provenance(), "env": args.env, "config": args.config,
               "train_episodes": first["train_episodes"][1] - first["train_episodes"][0],
               "heldout_episodes": len(pipeline.split_episodes(len(next(iter(eval_ds.values()))),
                                                               args.heldout_fraction)[1]),
               "git_dirty_files": dirty, "rows": rows}
    write_json_and_markdown(args.out, payload, markdown(payload))
    return 0


if __name__ == "__main__":
    sys.exit(main())
