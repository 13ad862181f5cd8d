"""Is the frozen JEPA encoder what limits the value's grounding (issues 4 and 6)? Swap it for a pixel encoder.

    python -m experiments.pixel_encoder --ckpt /tmp/near/ab/front/pick --data data/pick_seg_seed2 \
        --eval-data data/pick_seg_seed3 --heldout-fraction 0.97 --work /tmp/pixel_enc \
        --out experiments/results/pixel_encoder_pick_cpu.json

The *pixel encoder* learns nothing from the frames' dynamics: every token is the PCA projection of its normalised
8x8x3 patch onto the first D principal components of the training frames' patches (D = the encoder width), through
the affine-free final layer norm that every jvf encoder ends with. It is built as an ordinary ``jvf.encoder`` ViT
checkpoint whose transformer blocks are the identity (their attention and MLP weights are zero), so every stage and
``jvf.evaluate`` load it unchanged. Nothing about a block's colour or place is lost, and nothing is abstracted.

The world model and the value are then trained on top of it by ``jvf.pipeline.run``, with the config, seed, steps and
training episodes of ``--ckpt`` (the control: its stages sit on its trained JEPA encoder, trained on the same
``--data``). Both checkpoints are scored by ``jvf.evaluate.evaluate`` on the same episodes of ``--eval-data`` (fresh
scenes): the world model's rollout error, and the value's
success AUC, own-instruction-first rate and progress rho. If the pixel encoder's value ranks the own instruction
first far more often, the trained encoder's latents are what lose the colour binding; if not, it is the value's data
or training. Linear probes (the encoder against a random-init ViT) are fitted on the training episodes of ``--data``
and scored on its held-out ones (the checkpoints' own split). The prior stage is not trained (nothing here scores
it). An existing ``--work``/<env> from an earlier run of this experiment is continued, not rebuilt.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from experiments.common import provenance, write_json_and_markdown
from experiments.value_objectives import _dirty_files, _fmt
from jvf import checkpoint, evaluate, logs, pipeline
from jvf import encoder as enc

STAGES = ("encoder", "world_model", "value")


class PixelError(ValueError):
    """Bad input to the pixel-encoder experiment."""


def pixel_encoder(cfg: enc.EncoderConfig, frames: np.ndarray, key) -> tuple[dict, dict]:
    """ViT parameters whose encode(frame) = LN(PCA_D(patch - mean)) per patch token.

    frames [F, H, W, 3] uint8 (the PCA's fitting frames). -> (params, stats): the patch dense holds the first
    cfg.width principal directions [p*p*3, D] and bias -mean @ W; every block's attention and MLP weights are zero, so
    each pre-norm block is the identity (x + 0). stats: the variance share the D components keep."""
    patch_dim = cfg.patch * cfg.patch * cfg.channels
    if cfg.width > patch_dim:
        raise PixelError(f"encoder width {cfg.width} exceeds the patch dimension {patch_dim}; PCA cannot fill it")
    patches = jax.vmap(lambda f: enc.patchify(cfg, enc.normalize_pixels(f)))(jnp.asarray(frames))  # [F, N, P]
    x = np.asarray(patches, np.float64).reshape(-1, patch_dim)
    mean = x.mean(0)
    cov = np.cov(x - mean, rowvar=False)  # [P, P]
    evals, evecs = np.linalg.eigh(cov)  # ascending
    order = np.argsort(evals)[::-1]
    evals, evecs = evals[order], evecs[:, order]
    w = evecs[:, :cfg.width].astype(np.float32)  # [P, D]
    params = enc.init(key, cfg)
    params["patch"] = {"w": jnp.asarray(w), "b": jnp.asarray(-(mean @ w).astype(np.float32))}
    params["blocks"] = [dict(bp, attn=jax.tree_util.tree_map(jnp.zeros_like, bp["attn"]),
                             mlp=jax.tree_util.tree_map(jnp.zeros_like, bp["mlp"])) for bp in params["blocks"]]
    kept = float(evals[:cfg.width].sum() / evals.sum())
    return params, {"pca_variance_kept": kept, "pca_patches": int(x.shape[0]), "pca_frames": int(frames.shape[0])}


def build(ds, out: Path, cfg: pipeline.PipelineConfig, *, frames: int, seed: int, command: str) -> dict:
    """Write the pixel encoder as ``out``/encoder plus a seed manifest (its camera, its stage record)."""
    train_eps, _ = pipeline.split_episodes(len(ds), cfg.heldout_fraction)
    rng = np.random.default_rng(seed)
    eps = rng.choice(train_eps, size=frames)
    imgs = []
    for e in eps:
        ep_images = ds.episode(int(e))["images"]  # [T+1, H, W, 3] u8, memory-mapped
        imgs.append(np.asarray(ep_images[rng.integers(0, len(ep_images))]))
    imgs = np.stack(imgs)  # [F, H, W, 3] u8
    t0 = time.perf_counter()
    params, stats = pixel_encoder(cfg.encoder, imgs, jax.random.key(seed))
    stats.update(seconds=time.perf_counter() - t0, steps_done=0)
    checkpoint.save(str(out / "encoder"), 0, jax.device_get(params), cfg.encoder, metrics=stats)
    manifest = {"stages": {"encoder": {"metrics": stats, "kind": "pixel_pca", "git_revision": logs.git_revision(),
                                       "command": command}},
                "data_config": {"camera": ds.config.get("camera", "front")}}
    checkpoint.atomic_write(str(out / pipeline.MANIFEST), json.dumps(manifest, indent=1).encode())
    return stats


def markdown(res: dict) -> str:
    lines = [f"# Pixel encoder vs the trained JEPA encoder on `{res['env']}`: value grounding", "",
             f"`{res['provenance']['command']}`", "",
             f"Git revision {res['provenance']['git_revision']}; config `{res['config']}`; both trained on the same "
             f"{res['train_episodes']} episodes of `{res['data']}` and scored on {res['eval_episodes']} episodes of "
             f"`{res['eval_data']}` that no stage saw; the pixel encoder keeps {res['pca']['pca_variance_kept']:.4f} "
             f"of the patch variance; {res['provenance']['device']} ({res['provenance']['backend']}).", "",
             "| encoder | probe R^2 ee xyz | probe R^2 block xyz (by colour) | WM / copy-last L1, H = 1, 5, 10 | "
             "AUC real | AUC imagined | own instruction first | misses: same task, other block | progress rho | "
             "success states |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in res["rows"]:
        p, v, w = r["probe"].get("trained", {}), r["value"], r.get("world_model", {})
        ratio = ", ".join(_fmt(w.get(f"h{h}", {}).get("ratio"), 3) for h in (1, 5, 10)) if w else "n/a"
        lines.append(f"| {r['encoder']} | {_fmt(p.get('ee_xyz'), 3)} | {_fmt(p.get('blocks_xyz_by_color'), 3)} | "
                     f"{ratio} | {_fmt(v.get('auc_real'))} | {_fmt(v.get('auc_imagined'))} | "
                     f"{_fmt(v.get('own_ranks_first'))} | {_fmt(v.get('not_first_same_task_other_object'))} | "
                     f"{_fmt(v.get('progress_spearman_mean'))} | {v.get('success_states')} |")
    rnd = res["rows"][0]["probe"].get("random", {})
    lines += ["", f"Probes: ridge on the flattened tokens, fitted on the training episodes of `{res['data']}`, R^2 "
                  f"on its held-out ones. A random-init ViT's probes on the same frames: ee xyz "
                  f"{_fmt(rnd.get('ee_xyz'), 3)}, block xyz (by colour) {_fmt(rnd.get('blocks_xyz_by_color'), 3)}."]
    if res.get("git_dirty_files"):
        lines += ["", f"Uncommitted tracked files at run time: {', '.join(res['git_dirty_files'])}."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ap = argparse.ArgumentParser(prog="python -m experiments.pixel_encoder", description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt", required=True, help="the control: a jvf.pipeline checkpoint trained on --data")
    ap.add_argument("--data", required=True, help="the dataset --ckpt was trained on")
    ap.add_argument("--eval-data", required=True, help="fresh episodes of the same env (another seed)")
    ap.add_argument("--heldout-fraction", type=float, default=0.97, help="share of --eval-data scored (its last)")
    ap.add_argument("--work", required=True, help="where the pixel-encoder checkpoint goes (<work>/<env>)")
    ap.add_argument("--out", required=True, help="result JSON (the markdown table goes beside it)")
    ap.add_argument("--pca-frames", type=int, default=2048)
    ap.add_argument("--what", default="probe,wm,value", help="jvf.evaluate parts to score")
    ap.add_argument("--text-table", default=None)
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    import jvf
    from jvf import data as data_mod

    jvf.enable_compilation_cache()
    command = "python -m experiments.pixel_encoder " + " ".join(argv)
    try:
        ckpt, data_dir = Path(args.ckpt), Path(args.data)
        src = pipeline._read_manifest(ckpt)
        if not src or any(not pipeline.stage_done(ckpt, s) for s in STAGES):
            raise PixelError(f"{ckpt} has no manifest or lacks one of the stages {', '.join(STAGES)}")
        ds, eval_ds = data_mod.Dataset(data_dir), data_mod.Dataset(args.eval_data)
        if src.get("data_digest") != pipeline.dataset_digest(ds):
            raise PixelError(f"{ckpt} was not trained on {data_dir}; the control must share the training episodes")
        if eval_ds.config["env"] != ds.config["env"] or pipeline.dataset_digest(eval_ds) == src["data_digest"]:
            raise PixelError("--eval-data must be another dataset of the same env")
        if not 0.0 < args.heldout_fraction < 1.0 or args.pca_frames < 1:
            raise PixelError("--heldout-fraction must be in (0, 1) and --pca-frames positive")
        cfg = checkpoint.config_from_json(src["configs"], pipeline.PipelineConfig, f"{ckpt} manifest configs")
        env = src["env"]
        out = Path(args.work) / env
        if out.exists():  # a run of this experiment: continue it (pipeline.run skips the finished stages)
            done = pipeline._read_manifest(out).get("stages", {}).get("encoder", {})
            if done.get("kind") != "pixel_pca":
                raise PixelError(f"{out} exists and holds no pixel encoder; choose another --work or delete it")
            pca = done["metrics"]
        else:
            pca = build(ds, out, cfg, frames=args.pca_frames, seed=cfg.seed, command=command)
        print(f"[jvf] pixel encoder: PCA keeps {pca['pca_variance_kept']:.4f} of the patch variance; training "
              f"world_model and value into {out}", flush=True)
        man = pipeline.run(env, data_dir, out, cfg, stages=list(STAGES), text_table=args.text_table,
                           progress=not args.no_progress, command=command)
        if man["train_episodes"] != src["train_episodes"]:
            raise PixelError(f"the control trained on episodes {src['train_episodes']}, this run on "
                             f"{man['train_episodes']}")
        rows = []
        what = tuple(args.what.split(","))
        for name, d in (("trained JEPA (control)", ckpt), ("pixel PCA", out)):
            print(f"[jvf] scoring {name} on {args.eval_data}", flush=True)
            res = evaluate.evaluate(str(d), args.eval_data, text_table=args.text_table,
                                    what=tuple(w for w in what if w != "probe"),
                                    heldout_fraction=args.heldout_fraction)
            if "probe" in what:  # fitted on the training episodes, scored on the checkpoint's held-out ones
                print(f"[jvf] probing {name} on {data_dir}'s own split", flush=True)
                res["probe"] = evaluate.evaluate(str(d), str(data_dir), text_table=args.text_table,
                                                 what=("probe",))["probe"]
            rows.append({"encoder": name, "ckpt": str(d), "probe": res.get("probe", {}),
                         "world_model": res.get("world_model", {}), "value": res.get("value", {}),
                         "stage_seconds": {s: st["metrics"].get("seconds") for s, st in
                                           pipeline._read_manifest(d)["stages"].items()}})
    except (PixelError, pipeline.PipelineError, data_mod.DataError, checkpoint.CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    eval_eps = pipeline.split_episodes(len(eval_ds), args.heldout_fraction)[1]
    payload = {"provenance": dict(provenance(), command=command), "env": env, "config": cfg.name,
               "data": str(data_dir), "eval_data": args.eval_data,
               "train_episodes": src["train_episodes"][1] - src["train_episodes"][0],
               "eval_episodes": int(len(eval_eps)), "pca": pca, "git_dirty_files": _dirty_files(), "rows": rows}
    write_json_and_markdown(args.out, payload, markdown(payload))
    return 0


if __name__ == "__main__":
    sys.exit(main())
