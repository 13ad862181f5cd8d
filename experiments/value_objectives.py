"""Value objectives compared (issue 6, acceptance item 4): BCE, ranking and TD on the offline value metrics 1-3.

    python -m experiments.value_objectives --ckpt checkpoints/drawer --data data/drawer_cpu \
        --out experiments/results/value_objectives_drawer_cpu.json

For every objective of ``jvf.pipeline.VALUE_OBJECTIVES`` (bce_rank: the shipped default, bce, rank, td) the value
stage is trained from scratch into ``--work``/<objective>/ with the checkpoint's own config, seed, steps and batch,
on top of the checkpoint's encoder and world model (copied there, never retrained), by ``jvf.pipeline.run`` with
``stages=["value"]``. Each is then scored by ``jvf.evaluate.value_metrics`` on the dataset's held-out episodes:

  1. success AUC over every (state, scene instruction) pair, on real latents and on world-model-imagined latents;
  2. the share of success states in which the episode's own instruction ranks first among the 16;
  3. the mean Spearman rho of V(z_t, c) with t along successful held-out demos (t = 0 .. first success).

The score evaluated is ``jvf.value.score``, the ensemble-mean V logit, for every objective (each trains V; under
"td" only through its bootstrap). For "td" a second row scores its reward head r the same way (r is a success
classifier trained by BCE, so that row is not a TD result). Finished objectives are reused on a rerun (the pipeline
skips finished stages). Writes the JSON (``--out``) and a markdown table beside it (same name, ``.md``).
"""
from __future__ import annotations

import argparse
import dataclasses
import filecmp
import hashlib
import json
import shutil
import sys
from pathlib import Path

import jax
import numpy as np

from experiments.common import provenance, write_json_and_markdown
from jvf import checkpoint, evaluate, pipeline

FROZEN = ("encoder", "world_model")
SCORES = {"V": "V: ensemble-mean logit (jvf.value.score)", "r": "r: ensemble-mean reward logit (td's BCE head)"}


def _same_tree(a: Path, b: Path) -> bool:
    cmp = filecmp.dircmp(a, b, ignore=[pipeline.TRAIN_STATE])

    def same(c) -> bool:
        if c.left_only or c.right_only or c.diff_files or c.funny_files:
            return False
        _, mismatch, errors = filecmp.cmpfiles(c.left, c.right, c.common_files, shallow=False)
        return not mismatch and not errors and all(same(s) for s in c.subdirs.values())

    return same(cmp)


def prepare(ckpt: Path, out: Path, source_manifest: dict) -> None:
    """Make ``out`` hold the checkpoint's encoder and world model (copies) and a manifest naming where they came
    from; an existing ``out`` must hold identical copies."""
    if out.exists():
        for stage in FROZEN:
            if not (out / stage).is_dir() or not _same_tree(ckpt / stage, out / stage):
                raise SystemExit(f"error: {out / stage} differs from {ckpt / stage}; delete {out} and rerun")
        return
    out.mkdir(parents=True)
    for stage in FROZEN:
        shutil.copytree(ckpt / stage, out / stage, ignore=shutil.ignore_patterns(pipeline.TRAIN_STATE))
    seed = {"copied_from": str(ckpt), "stages": {s: source_manifest["stages"][s] for s in FROZEN
                                                  if s in source_manifest.get("stages", {})},
            # the frozen encoder's camera: jvf.pipeline.run refuses data rendered with another one
            "data_config": {"camera": (source_manifest.get("data_config") or {}).get("camera", "front")}}
    (out / pipeline.MANIFEST).write_text(json.dumps(seed, indent=1))


def _fmt(x, digits=4) -> str:
    return "n/a" if x is None or (isinstance(x, float) and not np.isfinite(x)) else f"{x:.{digits}f}"


def markdown(res: dict) -> str:
    lines = [f"# Value objectives on `{res['data']}` (held-out episodes)", "",
             f"`{res['provenance']['command']}`", "",
             f"Git revision {res['provenance']['git_revision']}; config `{res['config']}`, value stage "
             f"{res['steps']} steps, batch {res['batch']}, seed {res['seed']}, on the encoder and world model of "
             f"`{res['ckpt']}`; {res['heldout_episodes']} held-out episodes; {res['provenance']['device']} "
             f"({res['provenance']['backend']}).", "",
             "| objective | score evaluated | AUC real | AUC imagined | own instruction first | progress rho "
             "| value-stage seconds |",
             "|---|---|---|---|---|---|---|"]
    for row in res["rows"]:
        m = row["metrics"]
        own = f"{_fmt(m.get('own_ranks_first'), 3)} ({m.get('success_states', 0)} states)"
        rho = f"{_fmt(m.get('progress_spearman_mean'), 3)} ({m.get('progress_episodes', 0)} episodes)"
        secs = _fmt(row.get("train_seconds"), 0) if row["score"] == "V" else "(same run)"
        lines.append(f"| {row['objective']} | {SCORES[row['score']]} | {_fmt(m.get('auc_real'), 5)} | "
                     f"{_fmt(m.get('auc_imagined'), 5)} | {own} | {rho} | {secs} |")
    lines += ["", "Metrics (jvf.evaluate.value_metrics): 1. success AUC over every (state, scene instruction) pair; "
              "2. share of success states where the own instruction scores highest of the 16; 3. mean Spearman rho "
              "of the score with t along successful held-out demos, t = 0 .. first success.", ""]
    if res.get("git_dirty_files"):
        lines.append(f"Uncommitted tracked files at run time: {', '.join(res['git_dirty_files'])}.")
    if res.get("bce_rank_reproduces_shipped") is not None:
        lines.append(f"Retrained bce_rank vs the shipped value stage: max |param difference| = "
                     f"{res['bce_rank_max_param_diff_vs_shipped']:.3g}.")
    return "\n".join(lines) + "\n"


def _dirty_files() -> list[str]:
    import subprocess

    try:
        out = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True,
                             check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return []
    return [line[3:] for line in out.splitlines() if line.strip()]


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ap = argparse.ArgumentParser(prog="python -m experiments.value_objectives", description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt", required=True, help="checkpoint dir whose encoder and world model are reused")
    ap.add_argument("--data", required=True, help="the dataset the checkpoint was trained on")
    ap.add_argument("--out", required=True, help="result JSON (the markdown table goes beside it)")
    ap.add_argument("--work", default=None, help="where the per-objective checkpoint dirs go "
                                                 "(default runs/value_objectives/<data dir name>)")
    ap.add_argument("--objectives", default=",".join(pipeline.VALUE_OBJECTIVES))
    ap.add_argument("--value-steps", type=int, default=None, help="default: the checkpoint config's")
    ap.add_argument("--text-table", default=None)
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    import jvf
    from jvf import data as data_mod

    jvf.enable_compilation_cache()

    ckpt, data_dir = Path(args.ckpt), Path(args.data)
    objectives = [o for o in args.objectives.split(",") if o]
    bad = [o for o in objectives if o not in pipeline.VALUE_OBJECTIVES]
    if bad:
        print(f"error: unknown objective(s) {bad}; choose from {', '.join(pipeline.VALUE_OBJECTIVES)}", file=sys.stderr)
        return 2
    src = pipeline._read_manifest(ckpt)
    if not src or any(not pipeline.stage_done(ckpt, s) for s in FROZEN):
        print(f"error: {ckpt} has no manifest or lacks the {' and '.join(FROZEN)} stages", file=sys.stderr)
        return 2
    ds = data_mod.Dataset(data_dir)
    digest = hashlib.sha256(json.dumps(ds.manifest["shards"], sort_keys=True).encode()).hexdigest()
    if digest != src.get("data_digest"):
        print(f"error: {data_dir} is not the dataset {ckpt} was trained on (digest {digest[:12]} vs "
              f"{str(src.get('data_digest'))[:12]})", file=sys.stderr)
        return 2
    base = pipeline.get_config(src["config"], value_train=args.value_steps)
    if pipeline.config_mismatch(src.get("configs"), dataclasses.replace(base, value_train=pipeline.get_config(
            src["config"]).value_train)):
        print(f"error: {ckpt}'s configs differ from config {src['config']!r} as defined now", file=sys.stderr)
        return 2
    work = Path(args.work) if args.work else Path("runs") / "value_objectives" / data_dir.name
    command = "python -m experiments.value_objectives " + " ".join(argv)
    env = src["env"]

    runs = {}
    for obj in objectives:
        out = work / obj
        prepare(ckpt, out, src)
        cfg = dataclasses.replace(base, value_objective=obj)
        print(f"[jvf] value objective {obj!r} -> {out}", flush=True)
        try:
            man = pipeline.run(env, data_dir, out, cfg, stages=["value"], text_table=args.text_table,
                               progress=not args.no_progress, command=command)
        except (pipeline.PipelineError, checkpoint.CheckpointError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        runs[obj] = {"dir": str(out), "stage": man["stages"]["value"]}

    # Held-out episodes exactly as jvf.evaluate picks them.
    frac = float(src["configs"]["fields"]["heldout_fraction"])
    _, held_eps = pipeline.split_episodes(len(ds), frac)
    from jvf.language import embedder

    embed = embedder(args.text_table)
    held = pipeline.load_device_data(ds, held_eps, embed)
    enc_params, ecfg = pipeline.load_stage(ckpt, "encoder")
    wm_params, wcfg = pipeline.load_stage(ckpt, "world_model")
    rows = []
    for obj in objectives:
        v_params, vcfg = pipeline.load_stage(runs[obj]["dir"], "value", base.value)
        heads = [("V", v_params)]
        if obj == "td":  # the reward head scored through the same code: r's weights in V's place
            heads.append(("r", dict(v_params, value=v_params["reward"])))
        for score, p in heads:
            print(f"[jvf] evaluating {obj} ({score})", flush=True)
            m = evaluate.value_metrics(p, vcfg, wm_params, wcfg, enc_params, ecfg, held, H=vcfg.horizon, seed=0)
            st = runs[obj]["stage"]
            rows.append({"objective": obj, "score": score, "score_evaluated": SCORES[score], "metrics": m,
                         "train_seconds": st["metrics"]["seconds"], "train_steps": st["metrics"]["steps_done"],
                         "train_final_metrics": st["metrics"], "train_git_revision": st["git_revision"],
                         "train_command": st["command"], "checkpoint_dir": runs[obj]["dir"]})

    res = {"provenance": dict(provenance(), command=command), "ckpt": str(ckpt), "data": str(data_dir),
           "data_digest": digest, "config": base.name, "steps": base.value_train.steps,
           "batch": base.value_train.batch, "seed": base.seed, "heldout_episodes": int(len(held_eps)),
           "frozen_stages_from": {s: src["stages"].get(s, {}).get("git_revision") for s in FROZEN},
           "git_dirty_files": _dirty_files(), "objectives": objectives, "rows": rows}
    if "bce_rank" in objectives and pipeline.stage_done(ckpt, "value") and \
            base.value_train == pipeline.get_config(src["config"]).value_train:
        a, _ = pipeline.load_stage(ckpt, "value")
        b, _ = pipeline.load_stage(runs["bce_rank"]["dir"], "value")
        diff = max(float(np.abs(np.asarray(x) - np.asarray(y)).max())
                   for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))
        res["bce_rank_max_param_diff_vs_shipped"] = diff
        res["bce_rank_reproduces_shipped"] = diff == 0.0
    write_json_and_markdown(args.out, res, markdown(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
