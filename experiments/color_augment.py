"""Colour augmentation for the value (issue 6, instruction discrimination): does repainting the blocks help the value
tell the wrong-colour distractors from the episode's own instruction?

    python -m experiments.color_augment --ckpt checkpoints/pick --data data/pick_seg_seed2 --augment 0,0.5 \
        --heldout-fraction 0.25 --out experiments/results/color_augment_pick_cpu.json

For each share p of ``--augment`` the value stage is trained from scratch into ``--work``/aug_<p>/ by
``jvf.pipeline.run`` (``stages=["value"]``) with the checkpoint's config, seed, objective, steps and batch and
``color_augment = p``, on top of the checkpoint's frozen encoder and world model (copied there, never retrained). p = 0
is the baseline: the same training without augmentation. ``--trunk attention,film_max`` trains every share with
each value trunk (``jvf.value.ValueConfig.trunk``; work dirs aug_<p>_<trunk>, and aug_<p> for the default
attention). ``--data`` must hold block masks (datasets generated since ``block_seg`` exists); it need not be the
checkpoint's training data (the encoder and world model are then scored on scenes they never saw, which the JSON
records). Every variant trains on the same first episodes of ``--data`` and is
scored by ``jvf.evaluate.value_metrics`` on its last ``--heldout-fraction`` (never trained on by any variant), or
with ``--eval-data`` on every episode of another dataset (fresh scenes):
success AUC (real and imagined latents), own instruction first among the 16 scene instructions in success states
(with the share of misses that pick the same task on another block), and progress rho. Own-first is also scored with
every scene instruction in its task's first template (the colour words alone differ) and on the training episodes
(what the value learned, against what generalises). Writes the JSON (``--out``) and a markdown table beside it.

``--synth FILE --synth-weights 0,1`` also crosses every variant with the weights of the synthetic-scene term
(``jvf.pipeline.synth_value_loss`` on a scene file of ``envs.synth``; weight 0 trains without the scenes; work dirs
get a ``_synth<w>`` suffix for w > 0):

    python -m experiments.color_augment --ckpt checkpoints/pick --data DATA --augment 0 --synth SCENES.npz \
        --synth-weights 0,1 --eval-data OTHER_DATA --out experiments/results/synth_pipeline_value_pick_cpu.json

``--distance-weights 0,1`` crosses every variant with the weight of the distance pairs
(``jvf.pipeline.distance_batch``: the hand nearer the block an instruction names beats the farther one; work dirs
get a ``_dist<w>`` suffix for w > 0). Every row also reports ``jvf.evaluate.nearer_block_accuracy`` on real and
imagined latents: before success, how often the instruction whose block is nearer the hand scores higher.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

from experiments.common import markdown_head, provenance, scored_on, write_json_and_markdown
from experiments.value_objectives import FROZEN, _dirty_files, _fmt, prepare
from jvf import checkpoint, evaluate, pipeline


def _synth_cell(r: dict) -> str:
    s = r.get("synth")
    return "none" if not s else f"{s['scenes']} ({r['synth_weight']:g})"


def _near(m: dict, which: str) -> str:
    return _fmt((m.get(f"nearer_block_first_{which}") or {}).get("accuracy"))


def markdown(res: dict) -> str:
    what = "Colour augmentation" + (" and synthetic scenes" if any(r.get("synth") for r in res["rows"]) else "")
    lines = markdown_head(f"{what} of the value trained on `{res['data']}`, scored on {scored_on(res)}", res) + [
             f"Git revision {res['provenance']['git_revision']}; config `{res['config']}`, objective "
             f"`{res['objective']}`, value stage {res['steps']} steps, batch {res['batch']}, seed {res['seed']}, on the "
             f"frozen encoder and world model of `{res['ckpt']}` (trained on this dataset: "
             f"{res['same_data_as_ckpt']}); {res['train_episodes']} training and {res['heldout_episodes']} held-out "
             f"episodes (scored); {res['provenance']['device']} ({res['provenance']['backend']}).", "",
             "| value trunk | color_augment | shift px | paraphrase | synthetic scenes (weight) | distance pairs "
             "(weight) | AUC real | AUC imagined | own instruction first | own first, one template per task | own first, "
             "training episodes | misses: same task, other block | progress rho | nearer block first, real / imagined "
             "| success states | train s |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in res["rows"]:
        m = r["metrics"]
        mode = "" if not r["color_augment"] or r.get("color_augment_mode", "permute") == "permute" else " (palette)"
        lines.append(f"| {r.get('trunk', 'attention')} | {r['color_augment']}{mode} | {r.get('shift_augment', 0)} | "
                     f"{r.get('paraphrase_augment', 0)} | {_synth_cell(r)} | {r.get('distance_weight', 0):g} | "
                     f"{_fmt(m.get('auc_real'))} | "
                     f"{_fmt(m.get('auc_imagined'))} | "
                     f"{_fmt(m.get('own_ranks_first'))} | {_fmt(r.get('own_first_fixed_phrasing'))} | "
                     f"{_fmt(r.get('own_first_training_episodes'))} | "
                     f"{_fmt(m.get('not_first_same_task_other_object'))} | "
                     f"{_fmt(m.get('progress_spearman_mean'))} | {_near(m, 'real')} / {_near(m, 'imagined')} | "
                     f"{m.get('success_states')} | "
                     f"{r['train_seconds']:.0f} |")
    if res.get("git_dirty_files"):
        lines += ["", f"Uncommitted tracked files at run time: {', '.join(res['git_dirty_files'])}."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ap = argparse.ArgumentParser(prog="python -m experiments.color_augment", description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt", required=True, help="checkpoint dir whose encoder and world model are reused, frozen")
    ap.add_argument("--data", required=True, help="a dataset with block masks (block_seg)")
    ap.add_argument("--out", required=True, help="result JSON (the markdown table goes beside it)")
    ap.add_argument("--work", default=None, help="where the per-variant checkpoint dirs go "
                                                 "(default runs/color_augment/<data dir name>)")
    ap.add_argument("--augment", default="0,0.5", help="comma-separated color_augment shares, e.g. 0,0.5")
    ap.add_argument("--trunk", default="attention",
                    help="comma-separated value trunks (jvf.value.ValueConfig.trunk), each trained with every share, "
                         "e.g. attention,film_max")
    ap.add_argument("--shift-augment", type=int, default=0,
                    help="every variant also translates frames by up to this many pixels "
                         "(PipelineConfig.shift_augment)")
    ap.add_argument("--paraphrase-augment", type=float, default=0.0,
                    help="every variant also re-phrases this share of the texts (PipelineConfig.paraphrase_augment)")
    ap.add_argument("--color-augment-mode", default="permute", choices=pipeline.COLOR_AUGMENT_MODES,
                    help="how the augmented variants recolour (PipelineConfig.color_augment_mode)")
    ap.add_argument("--value-steps", type=int, default=None, help="default: the checkpoint config's")
    ap.add_argument("--value-objective", default=None, help="default: the checkpoint config's")
    ap.add_argument("--heldout-fraction", type=float, default=None, help="default: the checkpoint config's")
    ap.add_argument("--seed", type=int, default=None, help="value-stage seed (default: the checkpoint config's)")
    ap.add_argument("--eval-data", default=None,
                    help="score on every episode of this other dataset (fresh scenes) instead of --data's held-out "
                         "episodes")
    ap.add_argument("--synth", default=None, help="a scene file of `python -m envs.synth` for --synth-weights > 0")
    ap.add_argument("--synth-weights", default="0",
                    help="comma-separated weights of the synthetic-scene term, each crossed with every variant "
                         "(0: without the scenes; > 0 needs --synth)")
    ap.add_argument("--distance-weights", default="0",
                    help="comma-separated weights of the distance pairs (PipelineConfig.distance_weight), e.g. 0,1")
    ap.add_argument("--text-table", default=None)
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    import jvf
    from jvf import data as data_mod

    jvf.enable_compilation_cache()

    def fail(msg: str) -> int:
        print(f"error: {msg}", file=sys.stderr)
        return 2

    def numbers(flag: str, text: str, ok, what: str) -> list[float] | None:
        """A comma-separated list of numbers, each passing ``ok``; None (after the error) when it does not parse."""
        try:
            xs = [float(x) for x in text.split(",") if x]
        except ValueError:
            xs = []
        if not xs or any(not ok(x) for x in xs):
            fail(f"{flag} must be comma-separated numbers {what}, got {text!r}")
            return None
        return xs

    shares = numbers("--augment", args.augment, lambda p: 0.0 <= p <= 1.0, "in [0, 1]")
    synth_ws = numbers("--synth-weights", args.synth_weights, lambda w: w >= 0, ">= 0")
    dist_ws = numbers("--distance-weights", args.distance_weights, lambda w: w >= 0, ">= 0")
    if shares is None or synth_ws is None or dist_ws is None:
        return 2
    if any(w > 0 for w in synth_ws) and args.synth is None:
        return fail("--synth-weights > 0 needs --synth FILE (python -m envs.synth)")
    ckpt, data_dir = Path(args.ckpt), Path(args.data)
    src = pipeline._read_manifest(ckpt)
    if not src or any(not pipeline.stage_done(ckpt, s) for s in FROZEN):
        return fail(f"{ckpt} has no manifest or lacks the {' and '.join(FROZEN)} stages")
    try:
        ds = data_mod.Dataset(data_dir)
    except data_mod.DataError as e:
        return fail(f"dataset: {e}")
    if "block_seg" not in ds.optional_fields:
        return fail(f"{data_dir} has no block masks (written before block_seg existed); regenerate it")
    try:
        # The checkpoint's own config where its manifest stores one (e.g. a residual world model, 6,000 value
        # steps), else the named config's defaults; the world model is imagined with it.
        if src.get("configs"):
            base = checkpoint.config_from_json(src["configs"], pipeline.PipelineConfig, "the checkpoint's configs")
        else:
            base = pipeline.get_config(src["config"])
        if args.value_steps is not None:
            base = dataclasses.replace(base, value_train=dataclasses.replace(base.value_train,
                                                                             steps=int(args.value_steps)))
        if args.value_objective is not None:
            base = dataclasses.replace(base, value_objective=args.value_objective)
        if args.seed is not None:
            base = dataclasses.replace(base, seed=args.seed)
        if args.heldout_fraction is not None:
            if not 0.0 < args.heldout_fraction < 1.0:
                raise pipeline.PipelineError(f"--heldout-fraction must be in (0, 1), got {args.heldout_fraction}")
            base = dataclasses.replace(base, heldout_fraction=args.heldout_fraction)
        base = dataclasses.replace(base, shift_augment=args.shift_augment,
                                   paraphrase_augment=args.paraphrase_augment,
                                   color_augment_mode=args.color_augment_mode)
        trunks = [t for t in args.trunk.split(",") if t]
        for t in trunks:
            pipeline.with_value_trunk(base, t)
        if not trunks:
            raise pipeline.PipelineError("--trunk names no trunk")
    except (pipeline.PipelineError, checkpoint.CheckpointError) as e:
        return fail(str(e))
    try:  # an objective the distance pairs cannot join is refused before any variant trains
        for dw in dist_ws:
            dataclasses.replace(base, distance_weight=dw)
    except pipeline.PipelineError as e:
        return fail(str(e))
    digest = pipeline.dataset_digest(ds)
    eval_ds, eval_digest = ds, digest
    if args.eval_data is not None:
        try:
            eval_ds = data_mod.Dataset(args.eval_data)
        except data_mod.DataError as e:
            return fail(f"--eval-data: {e}")
        eval_digest = pipeline.dataset_digest(eval_ds)
        if eval_digest == digest or eval_ds.config["env"] != ds.config["env"]:
            return fail("--eval-data must be another dataset of the same env")
    work = Path(args.work) if args.work else Path("runs") / "color_augment" / data_dir.name
    synth_digest = None
    if args.synth is not None and any(w > 0 for w in synth_ws):
        from envs import synth as synth_mod

        if not Path(args.synth).is_file():
            return fail(f"no scene file {args.synth!r} (make one with `python -m envs.synth`)")
        synth_digest = synth_mod.file_digest(args.synth)
    command = "python -m experiments.color_augment " + " ".join(argv)

    runs = []
    for trunk, p, w, dw in ((t, p, w, dw) for t in trunks for p in shares for w in synth_ws for dw in dist_ws):
        out = work / (f"aug_{p:g}" + ("" if trunk == "attention" else f"_{trunk}")
                      + (f"_synth{w:g}" if w > 0 else "") + (f"_dist{dw:g}" if dw > 0 else "")
                      + (f"_shift{base.shift_augment}" if base.shift_augment else "")
                      + (f"_para{base.paraphrase_augment:g}" if base.paraphrase_augment else "")
                      + ("_palette" if p > 0 and base.color_augment_mode == "palette" else ""))
        prepare(ckpt, out, src)
        cfg = dataclasses.replace(pipeline.with_value_trunk(base, trunk), color_augment=p, synth_weight=w,
                                  distance_weight=dw)
        print(f"[jvf] value stage with trunk {trunk}, color_augment={p:g}, synth weight {w:g}, distance weight "
              f"{dw:g} -> {out}", flush=True)
        try:
            man = pipeline.run(src["env"], data_dir, out, cfg, stages=["value"], text_table=args.text_table,
                               progress=not args.no_progress, command=command, synth=args.synth if w > 0 else None)
        except (pipeline.PipelineError, checkpoint.CheckpointError) as e:
            return fail(str(e))
        st = man["stages"]["value"]
        if w > 0 and (st.get("synth") or {}).get("sha256") != synth_digest:  # a finished stage of other scenes
            return fail(f"{out} holds a value stage trained on other synthetic scenes than {args.synth!r}; delete it "
                        "or choose another --work")
        runs.append((trunk, p, w, dw, cfg.value, out, st))

    train_eps, held_eps = pipeline.split_episodes(len(ds), base.heldout_fraction)
    from jvf.language import embedder

    if eval_ds is not ds:
        held_eps = np.arange(len(eval_ds))
    embed = embedder(args.text_table)
    held = pipeline.load_device_data(eval_ds, held_eps, embed, phrasings=True)
    # The same states with every scene instruction in its task's first template ("pick up the {a} block", ...):
    # own-first then measures the colour (and object) words alone, with no wording differences between the texts.
    held_fixed = dict(held, text=pipeline.phrased_texts(held, 0))
    train_data = pipeline.load_device_data(ds, train_eps, embed)
    enc_params, ecfg = pipeline.load_stage(ckpt, "encoder")
    wm_params, wcfg = pipeline.load_stage(ckpt, "world_model")
    rows = []
    for trunk, p, w, dw, expected, out, st in runs:
        v_params, vcfg = pipeline.load_stage(out, "value", expected)
        print(f"[jvf] evaluating trunk {trunk}, color_augment={p:g}, distance weight {dw:g} on {len(held_eps)} held-out episodes, then "
              f"with one template per task, then on the {len(train_eps)} training episodes", flush=True)

        def score(d):
            return evaluate.value_metrics(v_params, vcfg, wm_params, wcfg, enc_params, ecfg, d, H=vcfg.horizon, seed=0)

        m, m_fixed, m_train = score(held), score(held_fixed), score(train_data)
        rows.append({"trunk": trunk, "color_augment": p, "color_augment_mode": base.color_augment_mode,
                     "shift_augment": base.shift_augment,
                     "paraphrase_augment": base.paraphrase_augment, "synth_weight": w, "synth": st.get("synth"),
                     "distance_weight": dw,
                     "metrics": m,
                     "own_first_fixed_phrasing": m_fixed.get("own_ranks_first"),
                     "own_first_training_episodes": m_train.get("own_ranks_first"),
                     "train_seconds": st["metrics"]["seconds"],
                     "train_steps": st["metrics"]["steps_done"], "train_final_metrics": st["metrics"],
                     "train_git_revision": st["git_revision"], "train_command": st["command"],
                     "checkpoint_dir": str(out)})

    res = {"provenance": dict(provenance(), command=command), "ckpt": str(ckpt), "data": str(data_dir),
           "data_digest": digest, "same_data_as_ckpt": digest == src.get("data_digest"), "config": base.name,
           "objective": base.value_objective, "steps": base.value_train.steps, "batch": base.value_train.batch,
           "seed": base.seed, "heldout_fraction": base.heldout_fraction, "train_episodes": int(len(train_eps)),
           "heldout_episodes": int(len(held_eps)), "eval_data": args.eval_data or str(data_dir),
           "eval_data_digest": eval_digest,
           "frozen_stages_from": {s: src["stages"].get(s, {}).get("git_revision") for s in FROZEN},
           "git_dirty_files": _dirty_files(), "rows": rows}
    write_json_and_markdown(args.out, res, markdown(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
