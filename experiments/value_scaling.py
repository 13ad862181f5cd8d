"""Value data scaling: how the value's held-out metrics grow with the number of training episodes (issue 6).

    python -m experiments.value_scaling --ckpt checkpoints/pick --data data/pick_cpu --sizes 22,43,86 \
        --out experiments/results/value_scaling_pick_cpu.json

For each size n the value stage is retrained from scratch, exactly as ``jvf.pipeline`` trains it (the checkpoint's
config, objective, steps, batch and stage key), but on the FIRST n training episodes only, on top of the
checkpoint's frozen encoder and world model (trained on all of them; only the value sees fewer). Each value is then
scored by ``jvf.evaluate.value_metrics`` twice: on the held-out episodes (real and imagined latents), and on the
first ``jvf.evaluate.TRAIN_FIT_EPISODES`` training episodes (real latents). The gap between the two is what the
value memorises about the training scenes rather than learns about the instruction. With n = every training
episode the run is the shipped value stage; the JSON says whether its parameters came out identical.

Nothing is written to the checkpoint. Writes the JSON (``--out``) and a markdown table beside it (``.md``).
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time

import jax
import numpy as np

from experiments.common import provenance, write_json
from experiments.value_objectives import _dirty_files, _fmt
from jvf import checkpoint, evaluate, pipeline

KEYS = ("auc_real", "auc_imagined", "own_ranks_first", "not_first_same_task_other_object", "progress_spearman_mean",
        "success_states", "progress_episodes")


def markdown(res: dict) -> str:
    lines = [f"# Value data scaling on `{res['data']}`", "", f"`{res['provenance']['command']}`", "",
             f"Git revision {res['provenance']['git_revision']}; config `{res['config']}`, objective "
             f"`{res['objective']}`, value stage {res['steps']} steps, batch {res['batch']}; encoder and world model "
             f"of `{res['ckpt']}` (frozen, trained on all {res['train_episodes']} training episodes); "
             f"{res['heldout_episodes']} held-out episodes; training-episode metrics on the first "
             f"{res['train_fit_episodes']}; {res['provenance']['device']} ({res['provenance']['backend']}).", "",
             "| value trained on | held-out AUC real | held-out AUC imagined | held-out own first | "
             "misses on the same task, other object | held-out progress rho | training-episode AUC | "
             "training-episode own first | seconds |",
             "|---|---|---|---|---|---|---|---|---|"]
    for row in res["rows"]:
        h, t = row["heldout"], row["train_episodes"]
        lines.append(f"| {row['n']} episodes | {_fmt(h.get('auc_real'))} | {_fmt(h.get('auc_imagined'))} | "
                     f"{_fmt(h.get('own_ranks_first'), 3)} | {_fmt(h.get('not_first_same_task_other_object'), 2)} | "
                     f"{_fmt(h.get('progress_spearman_mean'), 3)} | {_fmt(t.get('auc_real'))} | "
                     f"{_fmt(t.get('own_ranks_first'), 3)} | {_fmt(row['seconds'], 0)} |")
    lines += ["", "Own first: the share of success states in which the episode's own instruction scores highest "
              "of the scene's 16 (target 0.9). The training-episode metrics use episodes the value of each row "
              "trained on (the first rows' fewer episodes are among them).", ""]
    if res.get("full_size_reproduces_shipped") is not None:
        lines.append(f"The row with every training episode vs the shipped value stage: max |param difference| = "
                     f"{res['full_size_max_param_diff_vs_shipped']:.3g}"
                     + (f" (instruction embeddings from the table {res['text_table']}, whose float rounding differs "
                        "from the live MiniLM a pipeline run without --text-table used)." if res.get("text_table")
                        else "."))
    if res.get("git_dirty_files"):
        lines.append(f"Uncommitted tracked files at run time: {', '.join(res['git_dirty_files'])}.")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ap = argparse.ArgumentParser(prog="python -m experiments.value_scaling", description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt", required=True, help="checkpoint dir whose encoder, world model and config are used")
    ap.add_argument("--data", required=True, help="the dataset the checkpoint was trained on")
    ap.add_argument("--sizes", required=True, help="comma-separated numbers of training episodes, e.g. 22,43,86")
    ap.add_argument("--out", required=True, help="result JSON (the markdown table goes beside it)")
    ap.add_argument("--text-table", default=None)
    args = ap.parse_args(argv)
    import jvf
    from jvf import data as data_mod
    from jvf.language import embedder

    jvf.enable_compilation_cache()
    try:
        sizes = [int(x) for x in args.sizes.split(",") if x]
    except ValueError:
        print(f"error: --sizes must be comma-separated integers, got {args.sizes!r}", file=sys.stderr)
        return 2
    src = pipeline._read_manifest(pipeline.Path(args.ckpt))
    if not src or not all(pipeline.stage_done(pipeline.Path(args.ckpt), s) for s in ("encoder", "world_model")):
        print(f"error: {args.ckpt} has no manifest or lacks the encoder and world_model stages", file=sys.stderr)
        return 2
    try:
        cfg = pipeline.get_config(src["config"])
        ds = data_mod.Dataset(args.data)
    except (pipeline.PipelineError, data_mod.DataError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if pipeline.config_mismatch(src.get("configs"), cfg):
        print(f"error: {args.ckpt}'s configs differ from config {src['config']!r} as defined now", file=sys.stderr)
        return 2
    train_eps, held_eps = pipeline.split_episodes(len(ds), cfg.heldout_fraction)
    bad = [n for n in sizes if not 1 <= n <= len(train_eps)]
    if bad:
        print(f"error: sizes {bad} outside 1..{len(train_eps)} (the training episodes)", file=sys.stderr)
        return 2
    embed = embedder(args.text_table)
    enc_params, ecfg = pipeline.load_stage(args.ckpt, "encoder", cfg.encoder)
    wm_params, wcfg = pipeline.load_stage(args.ckpt, "world_model", cfg.wm)
    held = pipeline.load_device_data(ds, held_eps, embed)
    n_fit = min(evaluate.TRAIN_FIT_EPISODES, len(train_eps))
    fit = pipeline.load_device_data(ds, train_eps[:n_fit], embed)
    key = jax.random.fold_in(jax.random.key(cfg.seed), pipeline.STAGES.index("value"))  # the pipeline's stage key
    rows, full_params = [], None
    for n in sizes:
        print(f"[jvf] value on the first {n} of {len(train_eps)} training episodes", flush=True)
        data = pipeline.load_device_data(ds, train_eps[:n], embed)
        t0 = time.perf_counter()
        params, metrics, _ = pipeline.train_value(cfg, data, enc_params, wm_params, key, progress=False)
        secs = time.perf_counter() - t0
        if n == len(train_eps):
            full_params = params
        h = evaluate.value_metrics(params, cfg.value, wm_params, wcfg, enc_params, ecfg, held, H=cfg.value.horizon)
        t = evaluate.value_metrics(params, cfg.value, None, None, enc_params, ecfg, fit, H=cfg.value.horizon)
        rows.append({"n": n, "seconds": secs, "train_final_metrics": metrics,
                     "heldout": {k: h.get(k) for k in KEYS}, "train_episodes": {k: t.get(k) for k in KEYS}})
        print(f"[jvf]   held-out own first {h.get('own_ranks_first')}, training-episode own first "
              f"{t.get('own_ranks_first')}", flush=True)
    res = {"provenance": dict(provenance(), command="python -m experiments.value_scaling " + " ".join(argv)),
           "ckpt": args.ckpt, "data": args.data, "config": cfg.name, "objective": cfg.value_objective,
           "steps": cfg.value_train.steps, "batch": cfg.value_train.batch, "train_episodes": int(len(train_eps)),
           "heldout_episodes": int(len(held_eps)), "train_fit_episodes": n_fit, "text_table": args.text_table,
           "git_dirty_files": _dirty_files(),
           "rows": rows}
    if full_params is not None and pipeline.stage_done(pipeline.Path(args.ckpt), "value"):
        try:
            shipped, _ = pipeline.load_stage(args.ckpt, "value", cfg.value)
        except checkpoint.CheckpointError:
            shipped = None
        if shipped is not None:
            diff = max(float(np.max(np.abs(np.asarray(a) - np.asarray(b)))) for a, b in zip(
                jax.tree_util.tree_leaves(shipped), jax.tree_util.tree_leaves(full_params)))
            res["full_size_max_param_diff_vs_shipped"] = diff
            res["full_size_reproduces_shipped"] = diff == 0.0
    write_json(args.out, res)
    md = args.out[:-5] + ".md" if args.out.endswith(".json") else args.out + ".md"
    with open(md, "w") as f:
        f.write(markdown(res))
    print(markdown(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
