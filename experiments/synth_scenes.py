"""Rendered synthetic scenes: thousands of layouts in success and near-miss configurations, labelled by the envs.

The pick value ranks its own instruction first in about 0.46 of success states with 921 expert scenes, and every
miss names another block of the scene (README, "921 scenes instead of 43"). With perfect vision the same value
grounds pick (``experiments.oracle_value``), and one frame shows which block is held (``experiments.color_probe``).
The scenes come from ``envs.synth`` (thousands of layouts, each posed kinematically in one of six modes, rendered
with the env's renderer and labelled by the envs' predicate; see its docstring).

Two questions, one subcommand each:

``probe``: can a ridge probe read each block's position (keyed by its colour, as ``jvf.evaluate.blocks_by_color``)
from the frozen encoder's tokens once it has thousands of layouts instead of 32? Trained against random-init encoder,
fitted on ``--fit-scenes`` (a list: the curve over layouts) and scored on ``--test-scenes`` fresh ones.

``value``: train the value ensemble (``experiments.oracle_value.train_and_score``: BCE over all 16 instructions
plus the listwise loss, train phrasings) on the frozen encoder's latents of N synthetic scenes, then score it on
fresh synthetic scenes and on the success states of real expert episodes (``--eval-data``, a dataset no stage saw),
both with held-out paraphrases. The real-episode score is the issue's "own instruction first".

    python -m experiments.synth_scenes probe --ckpt checkpoints/pick --fit-scenes 256,1024,4096 \\
        --out experiments/results/synth_probe_pick_cpu.json
    python -m experiments.synth_scenes value --ckpt checkpoints/pick --scenes 4096 --eval-data DATA \\
        --text-table .jvf_text/minilm_table.npz --out experiments/results/synth_value_pick_cpu.json
"""
from __future__ import annotations

import argparse
import sys

import numpy as np

from envs.synth import MODES, generate  # noqa: F401  (the scene generator lives in envs; tests use ss.generate)


def _pooled_pixels(frames: np.ndarray, k: int = 4) -> np.ndarray:
    """uint8 [n, H, W, 3] -> f32 [n, H/k * W/k * 3]: raw pixels average-pooled k x k (768 features at 64 px)."""
    from experiments.color_probe import pixel_tokens as patches

    n = len(frames)
    return patches(frames, k).reshape(n, -1, k * k, 3).mean(2).reshape(n, -1)


def pixel_tokens(frames: np.ndarray, patch: int = 16) -> np.ndarray:
    """uint8 [n, H, W, 3] -> f32 [n, (H/patch) (W/patch), patch * patch * 3]: the raw patches as tokens, scaled to
    [-1, 1]. A value on them sees everything one frame shows, with nothing abstracted or lost."""
    from experiments.color_probe import pixel_tokens as patches

    return 2.0 * patches(frames, patch) - 1.0


def checkpoint_camera(manifest: dict) -> str:
    """The camera a checkpoint's encoder was trained on (its manifest; "front" where it names none)."""
    from jvf import pipeline

    return pipeline.trained_camera(manifest) or "front"


def scene_camera(manifest: dict, camera: str | None, own_encoder: bool) -> str:
    """The camera the synthetic (and real) frames are rendered with: ``camera``, else the checkpoint's trained camera.
    Another camera than the checkpoint's is refused unless the tokens do not come from the checkpoint's encoder
    (``own_encoder`` False: a fresh encoder, or raw pixel patches), since that encoder never saw such frames."""
    from envs.scene import CAMERAS

    trained = checkpoint_camera(manifest)
    if camera is None:
        return trained
    if camera not in CAMERAS:
        raise ValueError(f"unknown camera {camera!r}; cameras: {', '.join(CAMERAS)}")
    if camera != trained and own_encoder:
        raise ValueError(f"camera {camera!r} differs from the checkpoint's ({trained!r}), whose encoder never saw it: "
                         "pass --encoder-config (a fresh encoder) or --tokens pixels")
    return camera


def probe(ckpt: str, *, fit_scenes: list[int], test_scenes: int, split: str, seed: int, cache_dir=None,
          encoder_config: str | None = None, encoder_steps: int | None = None, encoder_width: int | None = None,
          camera: str | None = None, log=print) -> dict:
    """Ridge probes (jvf.evaluate.ridge_r2_cv, lambda by 4-fold CV over scenes) of ee xyz, each block's xyz by colour
    and each bowl's xy by colour, on the trained encoder, a random-init one and pooled raw pixels. With
    ``encoder_config`` the trained encoder is a fresh one of that config (``fresh_encoder``: self-supervised on the
    largest fitting set's frames), and the random-init one has its config too."""
    import jax

    from envs.splits import COLOR_NAMES
    from jvf import encoder as enc
    from jvf import evaluate, pipeline

    enc_params, ecfg = pipeline.load_stage(ckpt, "encoder")
    man = pipeline._read_manifest(pipeline.Path(ckpt))
    camera = scene_camera(man, camera, encoder_config is None)
    env_name = man.get("env", "pick")
    n_fit = max(fit_scenes)
    fit = generate(env_name, split, n_fit, seed, image_size=ecfg.image_size, camera=camera,
                   cache_dir=cache_dir, log=log)
    test = generate(env_name, split, test_scenes, seed + 1, image_size=ecfg.image_size, camera=camera,
                   cache_dir=cache_dir, log=log)
    trained_name = "trained encoder"
    encoder_info = None
    if encoder_config is not None:
        enc_params, ecfg, encoder_info = fresh_encoder(encoder_config, fit["image"], image_size=ecfg.image_size,
                                                       steps=encoder_steps, seed=seed, cache_dir=cache_dir,
                                                       width=encoder_width, log=log)
        trained_name = f"fresh {encoder_config} encoder (synthetic frames)"
    feats = {}
    for name, p in ((trained_name, enc_params), ("random-init encoder", enc.init(jax.random.key(seed + 2), ecfg))):
        log(f"[synth] encoding with the {name}")
        feats[name] = [evaluate._encode_all(p, ecfg, d["image"]).reshape(len(d["image"]), -1) for d in (fit, test)]
    feats["pixels, 4x4 pooled"] = [_pooled_pixels(d["image"]) for d in (fit, test)]
    targets = {}
    for d in (fit, test):
        t = {"ee_xyz": d["ee"]}
        for c, (present, xyz) in evaluate.positions_by_color(d["block_pos"], d["block_color"]).items():
            t[f"block_{COLOR_NAMES[c]}"] = (present, xyz)
        for c, (present, xyz) in evaluate.positions_by_color(d["bowl_pos"], d["bowl_color"]).items():
            t[f"bowl_{COLOR_NAMES[c]}"] = (present, xyz[:, :2])
        targets.setdefault("fit", t) if d is fit else targets.setdefault("test", t)
    res = {"ckpt": ckpt, "env": env_name, "split": split, "camera": camera,
           "checkpoint_camera": checkpoint_camera(man),
           "image_size": ecfg.image_size,
           "test_scenes": test_scenes, "seed": seed,
           "encoder": encoder_info or {"from": ckpt, "patch": ecfg.patch, "width": ecfg.dim}, "features": {}}
    for fname, (x_fit, x_te) in feats.items():
        rows = {}
        for n in fit_scenes:
            r = {}
            for key, tgt in targets["fit"].items():
                if key == "ee_xyz":
                    m_tr, y_tr = np.ones(n, bool), tgt[:n]
                    m_te, y_te = np.ones(test_scenes, bool), targets["test"][key]
                else:
                    if key not in targets["test"]:
                        continue
                    m_tr, y_tr = tgt[0][:n], tgt[1][:n]
                    m_te, y_te = targets["test"][key]
                if m_tr.sum() < 8 or m_te.sum() < 8:
                    continue
                fits = evaluate.ridge_r2_cv(x_fit[:n][m_tr], {"y": y_tr[m_tr]}, np.nonzero(m_tr)[0], x_te[m_te],
                                            {"y": y_te[m_te]})
                r2, lam = fits["y"]
                keep = y_te[m_te].std(0) > 1e-6
                r[key] = {"r2": float(r2[keep].mean()), "lambda": lam, "fit": int(m_tr.sum()), "test": int(m_te.sum())}
            blocks = [v["r2"] for k, v in r.items() if k.startswith("block_")]
            bowls = [v["r2"] for k, v in r.items() if k.startswith("bowl_")]
            rows[str(n)] = {"ee_xyz": r.get("ee_xyz", {}).get("r2"),
                            "blocks_xyz_by_color": float(np.mean(blocks)) if blocks else None,
                            "bowls_xy_by_color": float(np.mean(bowls)) if bowls else None, "per_target": r}
            log(f"[synth] probe {fname}, {n} scenes: ee {rows[str(n)]['ee_xyz']:.3f}, blocks by colour "
                f"{rows[str(n)]['blocks_xyz_by_color']:.3f}, bowls by colour {rows[str(n)]['bowls_xy_by_color']:.3f}")
        res["features"][fname] = {"dim": int(x_fit.shape[1]), "by_fit_scenes": rows}
    return res


def _camera_text(res: dict) -> str:
    """"camera near", plus the checkpoint's own camera where --camera chose another."""
    own = res.get("checkpoint_camera", res["camera"])
    return f"camera {res['camera']}" + ("" if own == res["camera"] else f" (--camera; the checkpoint's frames: {own})")


def probe_markdown(res: dict) -> str:
    from experiments.common import markdown_head

    ns = list(next(iter(res["features"].values()))["by_fit_scenes"])
    lines = markdown_head("Linear probes on rendered synthetic scenes", res) + [
        f"Checkpoint `{res['ckpt']}` ({res['env']}, {_camera_text(res)}, {res['image_size']} px"
        + ("" if "fresh" not in str((res.get("encoder") or {}).get("from", "")) else
           f"; its encoder replaced by a {res['encoder']['from']} one, trained on the synthetic fitting frames")
        + "). Ridge, lambda by "
        f"4-fold CV over scenes, scored on {res['test_scenes']} fresh scenes of split `{res['split']}` (R^2, mean over "
        "dims and colours). Each scene is a reset layout posed in one of the modes " + ", ".join(MODES) + ".", "",
        "| features (dim) | fit scenes | ee xyz | blocks xyz by colour | bowls xy by colour |", "|---|---|---|---|---|"]
    for fname, f in res["features"].items():
        for n in ns:
            r = f["by_fit_scenes"][n]
            lines.append(f"| {fname} ({f['dim']}) | {n} | " + " | ".join(
                "-" if r[k] is None else f"{r[k]:.3f}" for k in ("ee_xyz", "blocks_xyz_by_color", "bowls_xy_by_color"))
                + " |")
    return "\n".join(lines) + "\n"


def fresh_encoder(config: str, frames: np.ndarray, *, image_size: int, steps: int | None, seed: int, train: bool = True,
                  cache_dir: str | None = None, width: int | None = None, log=print):
    """Train the encoder stage of pipeline config ``config`` self-supervised on ``frames`` (uint8 [n, H, W, 3]), each
    frame a one-step episode. -> (frozen params (the EMA target), EncoderConfig, info dict). ``train=False`` only
    returns the config (params None). ``width`` overrides the encoder's token width (the JEPA predictor keeps its
    own). With cache_dir the trained encoder is kept as a jvf checkpoint named by the
    config, steps, seed and a digest of the frames, and read back (checked against the config) on the next call."""
    import dataclasses
    import hashlib
    import json
    import os

    import jax
    import jax.numpy as jnp

    from jvf import checkpoint, encoder as enc, pipeline

    cfg = pipeline.get_config(config, encoder_train=steps)
    if width is not None:
        try:
            cfg = dataclasses.replace(cfg, jepa=dataclasses.replace(
                cfg.jepa, encoder=dataclasses.replace(cfg.encoder, width=int(width))))
        except ValueError as e:
            raise ValueError(f"--encoder-width {width}: {e}") from None
    if cfg.encoder.image_size != image_size:
        raise ValueError(f"config {config!r} takes {cfg.encoder.image_size}px frames, the scenes are {image_size}px")
    name = config if width is None else f"{config}, width {cfg.encoder.dim}"
    info = {"from": f"fresh, config {name}", "patch": cfg.encoder.patch, "width": cfg.encoder.dim,
            "grid": list(cfg.encoder.grid), "trained_on_scenes": int(len(frames)) if train else 0}
    if not train:
        return None, cfg.encoder, info
    where = None
    if cache_dir:
        digest = hashlib.sha256(np.ascontiguousarray(frames).tobytes()).hexdigest()[:12]
        where = os.path.join(cache_dir, f"encoder_{config}{'' if width is None else f'_w{width}'}_steps{cfg.encoder_train.steps}_seed{seed}_n{len(frames)}"
                                        f"_{digest}")
        if checkpoint.latest_step(where) is not None:
            params, _, meta = checkpoint.load(where, cfg_cls=enc.EncoderConfig, expected_cfg=cfg.encoder)
            log(f"[synth] fresh {config} encoder read from {where}")
            return params, cfg.encoder, dict(info, train_metrics=meta.get("metrics") or {}, cached=where)
    data = {"images": jnp.asarray(frames)[:, None], "valid": jnp.zeros(len(frames), jnp.int32)}  # [n, 1, H, W, 3]
    log(f"[synth] training a fresh {config} encoder ({cfg.encoder.grid[0]}x{cfg.encoder.grid[1]} tokens of "
        f"{cfg.encoder.patch} px) on {len(frames)} synthetic frames, {cfg.encoder_train.steps} JEPA steps")
    params, metrics, _ = pipeline.train_encoder(cfg, data, jax.random.key(seed + 3), progress=True, log_every=250)
    info["train_metrics"] = {k: float(v) for k, v in metrics.items() if np.ndim(v) == 0}
    params = jax.device_get(params)
    if where:
        checkpoint.save(where, int(metrics["steps_done"]), params, cfg.encoder, metrics=info["train_metrics"])
        log(f"[synth] fresh encoder kept in {where} ({json.dumps(info['train_metrics'])[:120]})")
    return params, cfg.encoder, info


def data_camera(eval_data: str) -> str:
    """The camera a jvf dataset was rendered with (its manifest's config; "front" where it names none)."""
    from jvf import data as data_mod

    return str(data_mod.Dataset(eval_data).config.get("camera", "front"))


def real_success_states(eval_data: str) -> dict:
    """Every state t <= valid of every episode of a jvf dataset where the episode's own instruction succeeds ->
    {"frames" [M, H, W, 3] u8, "success" [M, 16], "own" [M], "block_color" [M, 3], "bowl_color" [M, 2],
    "ep" [M], "episodes"}."""
    from jvf import data as data_mod

    ds = data_mod.Dataset(eval_data)
    parts = {k: [] for k in ("frames", "success", "own", "block_color", "bowl_color", "ep")}
    for g in range(len(ds)):
        e = ds.episode(g)
        v = int(ds.valid_steps[g])
        succ = np.asarray(e["success"][:v + 1]).astype(bool)  # [t, 16]
        own = int(e["instruction"])
        ts = np.nonzero(succ[:, own])[0]
        if not len(ts):
            continue
        parts["frames"].append(np.asarray(e["images"][ts]))
        parts["success"].append(succ[ts])
        parts["own"].append(np.full(len(ts), own))
        parts["block_color"].append(np.repeat(np.asarray(e["block_colors"])[None], len(ts), 0))
        parts["bowl_color"].append(np.repeat(np.asarray(e["bowl_colors"])[None], len(ts), 0))
        parts["ep"].append(np.full(len(ts), g))
    if not parts["frames"]:
        raise ValueError(f"{eval_data!r} has no success state of an episode's own instruction")
    out = {k: np.concatenate(v) for k, v in parts.items()}
    out["episodes"] = len(ds)
    return out


def value(ckpt: str, *, scenes: list[int], test_scenes: int, eval_data: str | None, text_table: str | None,
          split: str, steps: int, batch: int, listwise: float, seed: int, tokens: str = "encoder", cache_dir=None,
          encoder_config: str | None = None, encoder_steps: int | None = None, encoder_width: int | None = None,
          value_width: int = 64, eval_steps: tuple[int, ...] = (), camera: str | None = None, log=print) -> dict:
    """Train the value (experiments.oracle_value.train_value) on the frozen encoder's latents of synthetic scenes;
    score it on fresh synthetic scenes and on the success states of the real episodes of eval_data, with held-out
    paraphrases. The checkpoint's own value stage is scored on the same real states and texts, as the reference.

    ``encoder_config`` (a ``jvf.pipeline`` config name, e.g. ``small_p8``): instead of the checkpoint's encoder, train
    a fresh one of that config self-supervised (``pipeline.train_encoder``, its JEPA stage, ``encoder_steps`` steps
    or the config's) on the frames of the synthetic fitting scenes alone, then freeze it. With ``tokens="pixels"`` it
    only sets the patch size. Neither the synthetic test scenes nor eval_data reach the encoder.

    ``eval_steps``: also score the value at these steps of its run (arm["curve"]); ``value_width``: its trunk width W.
    ``camera`` (``scene_camera``): render the scenes with another camera than the checkpoint's; eval_data must have
    been rendered with the same one."""
    from experiments import oracle_value as ov
    from jvf import evaluate, pipeline
    from jvf.language import embedder

    enc_params, ecfg = pipeline.load_stage(ckpt, "encoder")
    man = pipeline._read_manifest(pipeline.Path(ckpt))
    camera = scene_camera(man, camera, tokens == "encoder" and encoder_config is None)
    if eval_data and data_camera(eval_data) != camera:  # before any scene is rendered
        raise ValueError(f"--eval-data {eval_data!r} was rendered with camera {data_camera(eval_data)!r}, the scenes "
                         f"with {camera!r}")
    env_name = man.get("env", "pick")
    tx = ov.Texts(embedder(text_table))
    log(f"[synth] {len(tx.texts)} instruction texts embedded")
    fit = generate(env_name, split, max(scenes), seed, image_size=ecfg.image_size, camera=camera,
                   cache_dir=cache_dir, log=log)
    test = generate(env_name, split, test_scenes, seed + 1, image_size=ecfg.image_size, camera=camera,
                   cache_dir=cache_dir, log=log)
    encoder_info = None
    if encoder_config is not None:
        enc_params, ecfg, encoder_info = fresh_encoder(encoder_config, fit["image"], image_size=ecfg.image_size,
                                                       steps=encoder_steps, seed=seed, train=tokens == "encoder",
                                                       cache_dir=cache_dir, width=encoder_width, log=log)
    if tokens == "encoder":
        featurize = lambda frames: evaluate._encode_all(enc_params, ecfg, frames)  # noqa: E731  [n, N, D]
    else:  # "pixels": raw patches of the encoder's patch size
        featurize = lambda frames: pixel_tokens(frames, ecfg.patch)  # noqa: E731
    z_fit, z_te = (featurize(d["image"]) for d in (fit, test))
    cols_fit, cols_te = (ov.instruction_colors(d) for d in (fit, test))
    real = None
    if eval_data:
        real = real_success_states(eval_data)
        real["z"] = featurize(real["frames"])
        real["cols"] = ov.instruction_colors(real)
        real["ti"] = tx.index(real["cols"], "heldout_paraphrase", np.random.default_rng(seed + 11))
    ti_te = tx.index(cols_te, "heldout_paraphrase", np.random.default_rng(seed + 7))
    res = {"ckpt": ckpt, "env": env_name, "split": split, "camera": camera,
           "checkpoint_camera": checkpoint_camera(man), "test_scenes": test_scenes,
           "eval_data": eval_data, "steps": steps, "batch": batch, "listwise_weight": listwise, "seed": seed,
           "modes": list(MODES), "tokens": tokens, "token_shape": list(z_fit.shape[1:]), "value_width": value_width,
           "encoder": encoder_info or {"from": ckpt, "patch": ecfg.patch, "width": ecfg.dim}, "arms": {}}

    def score_real(params, vcfg) -> dict:
        s = ov.score_all(params, vcfg, real["z"], real["ti"], tx.vecs)
        m = ov.instruction_metrics(s, real["success"], real["own"], real["ti"], tx, "heldout_paraphrase")
        m["episodes"] = int(real["episodes"])
        m["episodes_with_success"] = int(len(np.unique(real["ep"])))
        return m

    if real is not None and tokens == "encoder" and encoder_config is None and pipeline.stage_done(pipeline.Path(ckpt), "value"):
        v_params, vcfg = pipeline.load_stage(ckpt, "value")
        res["checkpoint_value_on_real"] = score_real(v_params, vcfg)
        log("[synth] the checkpoint's own value on the real success states: own first "
            + ", ".join(f"{k} {v['own_ranks_first']:.3f}" for k, v in res["checkpoint_value_on_real"]["tasks"].items()))
    for n in scenes:
        log(f"[synth] value on {n} synthetic scenes: compiling and training ({steps} steps)")

        def scored(params, vcfg) -> dict:
            a = {"synthetic_test": ov.instruction_metrics(ov.score_all(params, vcfg, z_te, ti_te, tx.vecs),
                                                          test["success"], test["own"], ti_te, tx,
                                                          "heldout_paraphrase")}
            if real is not None:
                a["real"] = score_real(params, vcfg)
            return a

        curve, last = [], {}

        def on_step(k, params, vcfg, loss):
            if k == steps:  # the last step: only its batch loss (the final params are scored below)
                last["batch_loss"] = loss
                return
            a = scored(params, vcfg)
            curve.append({"step": k, "batch_loss": loss, **a})
            log(f"[synth]   step {k}: synthetic own first " + ", ".join(
                f"{t} {v['own_ranks_first']:.3f}" for t, v in a["synthetic_test"]["tasks"].items())
                + ("" if real is None else f"; real pick {a['real']['tasks']['pick']['own_ranks_first']:.3f}"
                   if "pick" in a["real"]["tasks"] else ""))

        params, vcfg = ov.train_value(z_fit[:n], fit["success"][:n], cols_fit[:n], tx.vecs, tx, steps=steps,
                                      batch=batch, listwise=listwise, seed=seed, width=value_width, log=log,
                                      tag="synth", on_step=on_step,
                                      report_at=tuple(k for k in eval_steps if k < steps) + (steps,))
        arm = dict(scored(params, vcfg), **last)
        if curve:
            arm["curve"] = curve
        res["arms"][str(n)] = arm
        log(f"[synth] {n} scenes: synthetic own first " + ", ".join(
            f"{k} {v['own_ranks_first']:.3f}" for k, v in arm["synthetic_test"]["tasks"].items())
            + ("" if real is None else "; real own first " + ", ".join(
                f"{k} {v['own_ranks_first']:.3f}" for k, v in arm["real"]["tasks"].items())))
    return res


def _features_text(res: dict) -> str:
    enc = res.get("encoder") or {}
    if res.get("tokens", "encoder") != "encoder":
        return f"Raw pixel patches (no encoder) of {enc.get('patch', '?')} px, scenes of `{res['ckpt']}`'s env"
    if str(enc.get("from", "")).startswith("fresh"):
        return (f"A fresh encoder ({enc['from']}: {enc['grid'][0]}x{enc['grid'][1]} tokens of {enc['patch']} px, "
                f"width {enc['width']}) trained self-supervised on the {enc['trained_on_scenes']} synthetic fitting "
                f"frames only, then frozen; scenes of `{res['ckpt']}`'s env")
    return f"Frozen encoder of `{res['ckpt']}`"


def value_markdown(res: dict) -> str:
    from experiments.common import markdown_head
    from envs.tasks import TASK_NAMES

    lines = markdown_head("The value trained on rendered synthetic scenes", res) + [
        _features_text(res) + f" ({_camera_text(res)}; tokens "
        f"{res.get('token_shape')}); value ensemble trained on N synthetic scenes "
        f"(modes {', '.join(res['modes'])}; trunk width {res.get('value_width', 64)}), {res['steps']} steps of "
        f"{res['batch']} scenes x 16 instructions, listwise "
        f"weight {res['listwise_weight']}, seed {res['seed']}. Scored with held-out paraphrases on "
        f"{res['test_scenes']} fresh synthetic scenes and on every success state of the episodes' own instruction in "
        f"`{res['eval_data']}` (real expert episodes no stage saw).", "",
        "| value | scored on | AUC | own first: " + " / ".join(TASK_NAMES[1:]) + " | success states |",
        "|---|---|---|---|---|"]

    def row(name, where, m):
        t = m["tasks"]
        lines.append(f"| {name} | {where} | {m['auc']:.3f} | " + " / ".join(
            f"{t[k]['own_ranks_first']:.3f}" if k in t else "-" for k in TASK_NAMES[1:]) + " | " + " / ".join(
            str(t[k]["success_states"]) if k in t else "-" for k in TASK_NAMES[1:]) + " |")

    if "checkpoint_value_on_real" in res:
        row("the checkpoint's value stage (real expert data)", "real", res["checkpoint_value_on_real"])
    for n, arm in res["arms"].items():
        for c in arm.get("curve", []):
            row(f"{n} synthetic scenes, at step {c['step']} (batch loss {c['batch_loss']:.3f})", "synthetic",
                c["synthetic_test"])
            if "real" in c:
                row(f"{n} synthetic scenes, at step {c['step']}", "real", c["real"])
        end = "" if "batch_loss" not in arm else f" (batch loss {arm['batch_loss']:.3f})"
        row(f"{n} synthetic scenes" + (f", at step {res['steps']}" if arm.get("curve") else "") + end, "synthetic",
            arm["synthetic_test"])
        if "real" in arm:
            row(f"{n} synthetic scenes" + (f", at step {res['steps']}" if arm.get("curve") else ""), "real",
                arm["real"])
    return "\n".join(lines) + "\n"


def _ints(text: str, flag: str) -> list[int]:
    try:
        v = [int(x) for x in text.split(",") if x]
    except ValueError:
        raise SystemExit(f"error: {flag} must be comma-separated integers, got {text!r}")
    if not v or min(v) < 16:
        raise SystemExit(f"error: {flag} must name scene counts of at least 16, got {text!r}")
    return v


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.synth_scenes", description=__doc__.split("\n")[0])
    ap.add_argument("what", choices=("probe", "value"))
    ap.add_argument("--ckpt", required=True, help="pipeline checkpoint directory (its encoder, camera and env)")
    ap.add_argument("--fit-scenes", default="256,1024,4096", help="probe: fitting-set sizes (the curve)")
    ap.add_argument("--scenes", default="4096", help="value: training-set sizes, one value per size")
    ap.add_argument("--test-scenes", type=int, default=1024)
    ap.add_argument("--eval-data", default=None, help="value: a jvf dataset of real episodes no stage saw")
    ap.add_argument("--text-table", default=None, help="MiniLM table (else the live model)")
    ap.add_argument("--split", default="train", help="scene split of the synthetic scenes")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--listwise", type=float, default=1.0)
    ap.add_argument("--value-width", type=int, default=64, help="value: trunk width W of the value ensemble")
    ap.add_argument("--eval-steps", default="",
                    help="value: comma-separated steps at which to score the value too (a learning curve in one run)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tokens", choices=("encoder", "pixels"), default="encoder",
                    help="value: what the value reads, the checkpoint's frozen encoder latents or raw pixel patches")
    ap.add_argument("--encoder-config", default=None,
                    help="train a fresh encoder of this jvf.pipeline config (e.g. small_p8) on the synthetic fitting "
                         "frames instead of using the checkpoint's (kept in --cache-dir); value with --tokens pixels: "
                         "only its patch size")
    ap.add_argument("--encoder-steps", type=int, default=None, help="JEPA steps of --encoder-config (its default)")
    ap.add_argument("--encoder-width", type=int, default=None,
                    help="token width of the --encoder-config encoder (its default); the JEPA predictor keeps its own")
    ap.add_argument("--cache-dir", default=None, help="keep the generated scenes here (probe and value share them)")
    ap.add_argument("--camera", default=None,
                    help="render the scenes (and expect --eval-data) with this camera of envs.scene.CAMERAS instead of "
                         "the checkpoint's; needs --encoder-config or --tokens pixels")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    if not args.out.endswith(".json"):
        ap.error("--out must end in .json (a .md table is written beside it)")
    if args.encoder_width is not None and args.encoder_config is None:
        ap.error("--encoder-width needs --encoder-config (it sets the width of a fresh encoder)")
    if args.test_scenes < 16 or args.steps < 1 or args.batch < 1:
        ap.error("--test-scenes must be >= 16, --steps and --batch >= 1")
    if args.value_width < 4 or args.value_width % 4:
        ap.error(f"--value-width must be a positive multiple of 4 (the pooling's heads), got {args.value_width}")
    try:
        eval_steps = tuple(sorted({int(x) for x in args.eval_steps.split(",") if x.strip()}))
    except ValueError:
        ap.error(f"--eval-steps must be comma-separated integers, got {args.eval_steps!r}")
    if eval_steps and args.what != "value":
        ap.error("--eval-steps is for value")
    if args.value_width != 64 and args.what != "value":
        ap.error("--value-width is for value")
    if eval_steps and (eval_steps[0] < 1 or eval_steps[-1] >= args.steps):
        ap.error(f"--eval-steps must lie in [1, --steps) (the last step is always scored), got {args.eval_steps!r}")
    import jvf
    from experiments.common import provenance, write_json_and_markdown
    from jvf import pipeline

    jvf.enable_compilation_cache()
    if not pipeline.stage_done(pipeline.Path(args.ckpt), "encoder"):
        ap.error(f"--ckpt {args.ckpt!r} has no encoder stage")
    try:  # the camera and the eval data's camera are checked before any scene is rendered
        camera = scene_camera(pipeline._read_manifest(pipeline.Path(args.ckpt)), args.camera,
                              args.encoder_config is None and (args.what == "probe" or args.tokens == "encoder"))
    except ValueError as e:
        ap.error(str(e))
    if args.what == "value" and args.eval_data:
        from jvf.data import DataError

        try:
            real_camera = data_camera(args.eval_data)
        except DataError as e:
            ap.error(f"--eval-data: {e}")
        if real_camera != camera:
            ap.error(f"--eval-data {args.eval_data!r} was rendered with camera {real_camera!r}, the scenes would be "
                     f"with {camera!r} (--camera)")
    command = "python -m experiments.synth_scenes " + " ".join(sys.argv[1:] if argv is None else argv)
    if args.what == "probe":
        res = probe(args.ckpt, fit_scenes=_ints(args.fit_scenes, "--fit-scenes"), test_scenes=args.test_scenes,
                    split=args.split, seed=args.seed, cache_dir=args.cache_dir, encoder_config=args.encoder_config,
                    encoder_steps=args.encoder_steps, encoder_width=args.encoder_width, camera=args.camera)
        md = probe_markdown
    else:
        res = value(args.ckpt, scenes=_ints(args.scenes, "--scenes"), test_scenes=args.test_scenes,
                    eval_data=args.eval_data, text_table=args.text_table, split=args.split, steps=args.steps,
                    batch=args.batch, listwise=args.listwise, seed=args.seed, tokens=args.tokens,
                    cache_dir=args.cache_dir, encoder_config=args.encoder_config,
                    encoder_steps=args.encoder_steps, encoder_width=args.encoder_width,
                    value_width=args.value_width, eval_steps=eval_steps, camera=args.camera)
        md = value_markdown
    res = {"provenance": dict(provenance(), command=command), **res}
    write_json_and_markdown(args.out, res, md(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
