"""Issue 4: does a residual output head let the world model beat the copy-last baseline?

    python -m experiments.wm_residual --ckpt checkpoints/pick --data data/pick_cpu --work /tmp/jvf-wm-residual \
        --out experiments/results/wm_residual_pick_cpu.json [--eval-data OTHER_DATASET]

The V-JEPA 2-AC predictor maps its hidden states straight to the next latent. Consecutive latents 0.1 s apart differ
little, so copying the last latent is a strong baseline, and on the small CPU configs the direct head stays above it
at one step (L1 ratio > 1). ``WorldModelConfig.residual`` instead predicts z_{t+1} = LN(z_t + proj(h_t)) with the
projection starting at zero: the untrained predictor *is* copy-last, and training learns the change.

Both arms share the checkpoint's frozen encoder, training episodes, config, seed, steps and batch; they differ only in
``residual``. The direct arm is the checkpoint's own world model (trained by ``jvf.pipeline``); the residual arm is
trained here with the key derivation of ``jvf.pipeline.run`` into ``--work``/residual/world_model, and
``--work``/ckpt_residual/<env> links it with the checkpoint's encoder, prior and value for
``experiments.closed_loop``. ``--rollout-steps k1,k2`` trains one residual arm per rollout-loss length k (and
``--wm-steps`` overrides the step count of every residual arm); an arm other than the checkpoint's k and steps is
written to ``--work``/residual_k<k>_s<steps>. All arms are scored by ``jvf.evaluate.world_model_metrics`` (the same
256 windows) against copy-last, on the checkpoint's held-out episodes or on every episode of ``--eval-data`` (fresh
scenes). Writes the JSON and a markdown table beside it.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

from experiments.common import markdown_head, provenance, scored_on, write_json_and_markdown
from experiments.rq3_rollout_loss import checked_world_model_checkpoint, link_agent_dir, train_world_model_arm
from jvf import data as data_mod
from jvf import evaluate, pipeline

HORIZONS = tuple(range(1, 11))


def markdown(res: dict) -> str:
    lines = markdown_head(f"World model with a direct vs a residual output head, scored on {scored_on(res)}", res) + [
             f"Git revision {res['provenance']['git_revision']}; config `{res['config']}`, batch {res['wm_batch']}; "
             f"the checkpoint's own world model: {res['wm_steps']} steps, rollout loss over {res['rollout_steps']} "
             f"steps; on the frozen encoder of `{res['ckpt']}`; {res['train_episodes']} training and "
             f"{res['eval_episodes']} scored episodes; "
             f"{res['provenance']['device']} ({res['provenance']['backend']}).", "",
             "Latent L1 of the prediction / L1 of copying the last latent (below 1 beats copy-last).", "",
             "| output head | rollout k | steps | " + " | ".join(f"h={h}" for h in HORIZONS) +
             " | final train loss | train s |",
             "|---|" + "---|" * (len(HORIZONS) + 4)]
    for name, r in res["arms"].items():
        wmr, tr = r["world_model"], r["train"]
        ratios = " | ".join(f"{wmr[f'h{h}']['ratio']:.3f}" if f"h{h}" in wmr else "n/a" for h in HORIZONS)
        k, steps = tr.get("rollout_steps", res["rollout_steps"]), tr.get("steps", res["wm_steps"])
        lines.append(f"| {name} | {k} | {steps} | {ratios} | {tr.get('loss', float('nan')):.4f} | "
                     f"{tr.get('seconds', float('nan')):.0f} |")
    direct = res["arms"]["direct"]["world_model"]
    lines += ["", "Copy-last L1: " + ", ".join(f"h={h} {direct[f'h{h}']['copy_last_l1']:.4f}"
                                              for h in HORIZONS if f"h{h}" in direct)]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.wm_residual", description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt", required=True, help="a jvf.pipeline output dir with encoder and world_model stages")
    ap.add_argument("--data", required=True, help="the dataset the checkpoint was trained on")
    ap.add_argument("--eval-data", default=None, help="score on every episode of this other dataset of the same env")
    ap.add_argument("--work", required=True, help="where the residual arm's checkpoint is written")
    ap.add_argument("--text-table", default=None)
    ap.add_argument("--out", required=True)
    ap.add_argument("--rollout-steps", default=None,
                    help="comma list of rollout-loss lengths k, one residual arm each (default: the checkpoint's)")
    ap.add_argument("--wm-steps", type=int, default=None, help="training steps of the residual arms")
    args = ap.parse_args(argv)

    def fail(msg: str) -> int:
        print(f"error: {msg}", file=sys.stderr, flush=True)
        return 2

    ckpt = Path(args.ckpt)
    try:
        man, cfg, ds, digest = checked_world_model_checkpoint(ckpt, args.data)
        eval_ds = data_mod.Dataset(args.eval_data) if args.eval_data else ds
    except data_mod.DataError as e:
        return fail(f"dataset: {e}")
    except ValueError as e:
        return fail(str(e))
    if cfg.wm.residual:
        return fail(f"{ckpt}'s world model is already residual")
    if eval_ds is not ds and (pipeline.dataset_digest(eval_ds) == digest or eval_ds.config["env"] != man["env"]):
        return fail("--eval-data must be another dataset of the checkpoint's env")
    try:
        pipeline.require_same_camera(man, eval_ds, str(ckpt), args.eval_data or args.data)
    except pipeline.PipelineError as e:
        return fail(str(e))
    from jvf.language import embedder

    embed = embedder(args.text_table)
    train_eps, held_eps = pipeline.split_episodes(len(ds), cfg.heldout_fraction)
    if eval_ds is not ds:
        held_eps = np.arange(len(eval_ds))
    enc_params, ecfg = pipeline.load_stage(ckpt, "encoder", cfg.encoder)

    try:
        ks = [int(k) for k in args.rollout_steps.split(",")] if args.rollout_steps else [cfg.wm.rollout_steps]
    except ValueError:
        return fail(f"--rollout-steps must be a comma list of integers, got {args.rollout_steps!r}")
    steps = cfg.wm_train.steps if args.wm_steps is None else args.wm_steps
    if min(ks) < 1 or steps < 1:
        return fail("--rollout-steps and --wm-steps must be >= 1")
    direct, _ = pipeline.load_stage(ckpt, "world_model", cfg.wm)
    arms = {"direct": (direct, cfg.wm, {"source": str(ckpt / "world_model"),
                                        **man["stages"]["world_model"]["metrics"]})}
    agent = None
    for k in ks:
        res_cfg = dataclasses.replace(cfg, wm=dataclasses.replace(cfg.wm, residual=True, rollout_steps=k),
                                      wm_train=dataclasses.replace(cfg.wm_train, steps=steps))
        own = k == cfg.wm.rollout_steps and steps == cfg.wm_train.steps
        name = "residual" if own else f"residual_k{k}_s{steps}"
        res_dir = Path(args.work) / name / "world_model"
        print(f"[jvf] training the {name} world model (k={k}, {steps} steps) -> {res_dir}", flush=True)
        res_params, res_info = train_world_model_arm(res_cfg, ds, train_eps, embed, enc_params, res_dir)
        arms[name] = (res_params, res_cfg.wm, dict(res_info, rollout_steps=k, steps=steps))
        if own:
            agent = link_agent_dir(ckpt, res_dir, Path(args.work) / "ckpt_residual" / man["env"])
            print(f"[jvf] closed loop with it: python -m experiments.closed_loop --ckpt {agent} ...", flush=True)

    held = pipeline.load_device_data(eval_ds, held_eps, embed)
    results = {}
    for name, (p, wcfg, info) in arms.items():
        print(f"[jvf] scoring the {name} world model on {len(held_eps)} episodes", flush=True)
        t0 = time.time()
        results[name] = {"world_model": evaluate.world_model_metrics(p, wcfg, enc_params, ecfg, held,
                                                                      horizons=HORIZONS, seed=0),
                         "train": info, "eval_seconds": time.time() - t0}
    command = "python -m experiments.wm_residual " + " ".join(argv if argv is not None else sys.argv[1:])
    res = {"provenance": dict(provenance(), command=command), "ckpt": str(ckpt), "env": man["env"],
           "data": args.data, "data_digest": digest, "eval_data": args.eval_data or args.data,
           "config": cfg.name, "wm_steps": cfg.wm_train.steps, "wm_batch": cfg.wm_train.batch,
           "rollout_steps": cfg.wm.rollout_steps, "train_episodes": int(len(train_eps)),
           "eval_episodes": int(len(held_eps)), "residual_agent_dir": str(agent) if agent else None,
           "arms": results}
    write_json_and_markdown(args.out, res, markdown(res))
    return 0


if __name__ == "__main__":
    import jvf

    jvf.enable_compilation_cache()
    raise SystemExit(main())
