"""RQ3, first table: world-model latent L1 on held-out episodes at horizons 1..10, with and without the rollout loss.

    python -m experiments.rq3_rollout_loss --ckpt checkpoints/drawer --data data/drawer_cpu \
        --work /tmp/jvf-rq3 --out experiments/results/rq3_rollout_loss_drawer_cpu.json

Both arms share the checkpoint's frozen encoder, training episodes, config, seed, steps and batch; they differ only
in ``WorldModelConfig.rollout_loss``. The arm that matches the checkpoint's own world-model config is read from the
checkpoint (it was trained by ``jvf.pipeline`` with exactly these settings); the other is trained here with the same
key derivation as ``jvf.pipeline.run`` and saved under ``--work``. Evaluation is ``jvf.evaluate.world_model_metrics``
(same 256 held-out windows for both arms) against the copy-last-latent baseline. Writes the JSON and a markdown table
beside it.
"""
from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import jax

from experiments import common
from experiments.common import provenance, write_json
from jvf import checkpoint, evaluate, pipeline
from jvf import data as data_mod

HORIZONS = tuple(range(1, 11))


def _arm_name(rollout_loss: bool) -> str:
    return "teacher_forcing+rollout" if rollout_loss else "teacher_forcing_only"


def link_agent_dir(ckpt: Path, world_model_dir: Path, dst: Path) -> Path:
    """A checkpoint dir for ``experiments.closed_loop --ckpt``: the encoder, prior and value of ``ckpt`` (symlinks)
    with another world model. -> dst."""
    return common.link_agent_dir(ckpt, {"world_model": world_model_dir}, dst)


def checked_world_model_checkpoint(ckpt: Path, data_dir: str):
    """What an experiment that retrains a checkpoint's world model needs to hold: a manifest and a finished
    world_model stage, and ``data_dir`` being the dataset it was trained on. The config is the one the manifest
    stores (so step overrides such as ``--wm-steps`` carry over); a manifest without one reads its named config.
    -> (manifest, PipelineConfig, Dataset, dataset digest); ValueError naming what does not hold (DataError for an
    unreadable dataset)."""
    man = pipeline._read_manifest(ckpt)
    if not man or not pipeline.stage_done(ckpt, "world_model"):
        raise ValueError(f"{ckpt} has no manifest or no finished world_model stage")
    if man.get("configs") is not None:  # what the stages were trained with, --<stage>-steps overrides included
        try:
            cfg = checkpoint.config_from_json(man["configs"], pipeline.PipelineConfig, f"{ckpt} manifest configs")
        except checkpoint.CheckpointError as e:
            raise ValueError(str(e)) from None
    else:
        cfg = pipeline.get_config(man["config"])
    ds = data_mod.Dataset(data_dir)
    digest = pipeline.dataset_digest(ds)
    if man.get("data_digest") != digest:
        raise ValueError(f"{data_dir} is not the dataset {ckpt} was trained on")
    return man, cfg, ds, digest


def train_world_model_arm(cfg: pipeline.PipelineConfig, ds, train_eps, embed, enc_params, out_dir: Path):
    """Train the world model of ``cfg`` on episodes ``train_eps`` of ``ds`` over the frozen encoder, with the key
    derivation of ``jvf.pipeline.run``, into ``out_dir`` (resumable: a finished checkpoint there is loaded, an
    interrupted run continues). -> (params, info {"source", the training metrics})."""
    if checkpoint.latest_step(str(out_dir)) is None:
        data = pipeline.load_device_data(ds, train_eps, embed)
        key = jax.random.fold_in(jax.random.key(cfg.seed), pipeline.STAGES.index("world_model"))
        resume = pipeline.Resume(out_dir / pipeline.TRAIN_STATE, 200)
        params, metrics, _ = pipeline.train_world_model(cfg, data, enc_params, key, progress=False, resume=resume)
        checkpoint.save(str(out_dir), metrics["steps_done"], jax.device_get(params), cfg.wm, metrics=metrics)
        resume.clear()
        del data
    params, _, meta = checkpoint.load(str(out_dir), cfg_cls=type(cfg.wm), expected_cfg=cfg.wm)
    return jax.tree_util.tree_map(jax.numpy.asarray, params), {"source": str(out_dir), **(meta.get("metrics") or {})}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.rq3_rollout_loss", description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt", required=True, help="a jvf.pipeline output dir with encoder and world_model stages")
    ap.add_argument("--data", required=True, help="the dataset the checkpoint was trained on")
    ap.add_argument("--work", required=True, help="where the other arm's checkpoint is written")
    ap.add_argument("--text-table", default=None)
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    ckpt = Path(args.ckpt)
    try:
        man, cfg, ds, digest = checked_world_model_checkpoint(ckpt, args.data)
    except ValueError as e:
        raise SystemExit(f"rq3: {e}") from None
    from jvf.language import embedder

    embed = embedder(args.text_table)
    train_eps, held_eps = pipeline.split_episodes(len(ds), cfg.heldout_fraction)
    enc_params, ecfg = pipeline.load_stage(ckpt, "encoder", cfg.encoder)
    held = pipeline.load_device_data(ds, held_eps, embed)

    arms = {}
    shipped, _ = pipeline.load_stage(ckpt, "world_model", cfg.wm)
    arms[_arm_name(cfg.wm.rollout_loss)] = (shipped, cfg.wm, {"source": str(ckpt / "world_model"),
                                                             **man["stages"]["world_model"]["metrics"]})
    other_cfg = dataclasses.replace(cfg, wm=dataclasses.replace(cfg.wm, rollout_loss=not cfg.wm.rollout_loss,
                                                                teacher_forcing=True))
    other_dir = Path(args.work) / _arm_name(other_cfg.wm.rollout_loss) / "world_model"
    params, info = train_world_model_arm(other_cfg, ds, train_eps, embed, enc_params, other_dir)
    arms[_arm_name(other_cfg.wm.rollout_loss)] = (params, other_cfg.wm, info)

    agent_dir = link_agent_dir(ckpt, other_dir, Path(args.work) / f"ckpt_{_arm_name(other_cfg.wm.rollout_loss)}"
                               / man["env"])
    print(f"[rq3] closed loop with the other world model: python -m experiments.closed_loop --ckpt {agent_dir} ...")
    results = {}
    for name, (p, wcfg, info) in sorted(arms.items()):
        t0 = time.time()
        results[name] = {"world_model": evaluate.world_model_metrics(p, wcfg, enc_params, ecfg, held,
                                                                      horizons=HORIZONS, seed=0),
                         "train": info, "eval_seconds": time.time() - t0}
    report = {"provenance": provenance(), "ckpt": str(ckpt), "data": args.data, "data_digest": digest,
              "config": cfg.name, "wm_steps": cfg.wm_train.steps, "wm_batch": cfg.wm_train.batch,
              "rollout_steps": cfg.wm.rollout_steps, "heldout_episodes": [int(held_eps[0]), int(held_eps[-1]) + 1],
              "arms": results}
    write_json(args.out, report)
    lines = [f"RQ3: held-out latent L1 / copy-last L1 (lower is better; {cfg.name} config, {cfg.wm_train.steps} "
             f"steps, rollout loss over {cfg.wm.rollout_steps} steps). Made by `{report['provenance']['command']}` "
             f"at {report['provenance']['git_revision']}.", "",
             "| arm | " + " | ".join(f"h={h}" for h in HORIZONS) + " |",
             "|---|" + "---|" * len(HORIZONS)]
    for name, r in sorted(results.items()):
        wmr = r["world_model"]
        lines.append(f"| {name} | " + " | ".join(f"{wmr[f'h{h}']['ratio']:.3f}" for h in HORIZONS if f"h{h}" in wmr)
                     + " |")
    Path(args.out).with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    import jvf

    jvf.enable_compilation_cache()
    raise SystemExit(main())
