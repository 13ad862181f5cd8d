"""Issue 6: can the held block's colour be read from one pick success frame, and from which features?

    python -m experiments.color_probe --ckpt /tmp/near/ab/front/pick --data data/pick_seg_seed2 \
        --eval-data data/pick_seg_seed3 --out experiments/results/color_probe_pick_cpu.json

The pick value ranks its own instruction first at about chance (1/3) on fresh scenes, and every miss names another
block of the scene. This asks the same question of simpler read-outs, with the instruction's wording taken out: in
every success state of a pick episode's own instruction, which of the scene's three block colours is held? Chance
is 1/3. Probes are fitted on ``--data`` (the training scenes) and scored on every episode of ``--eval-data`` (scenes
no stage has seen).

- ``rule, block masks``: the scene colour whose block shows the fewest pixels, from the renderer's block masks. No
  learning; it bounds what one frame shows.
- ``rule, colour pixels``: the same with pixels counted by colour alone (each saturated pixel goes to the nearest
  palette chromaticity), so a bowl of the held block's colour counts too. No learning.
- ``linear``: ridge on the flattened features, one-hot colour targets, lambda by 4-fold cross-validation over
  training *episodes* (frames of an episode share its layout); features: the checkpoint's frozen encoder tokens, a
  random-init encoder of the same config, the raw pixels average-pooled 2x2.
- ``token MLP``: the same MLP on every token, max- and mean-pooled, then linear to colour logits, trained by
  cross-entropy over the scene's three colours (location-invariant, so it can learn to count colours); tokens: the
  encoder's, and raw pixel patches of 2 and 16 px.

- ``value``: with ``--value-ckpt NAME=DIR`` (repeatable), a trained checkpoint's value ensemble on its own encoder's
  latents, scoring the scene's three "pick up" instructions (as phrased in the episode); its choice is the block of
  the highest-scoring one. This is the value's "own instruction first" restricted to the pick instructions, which
  is where every miss falls.

Accuracy on fresh scenes is also split by whether one of the scene's two bowls has the held block's colour (bowls
and blocks draw from the same palette). Writes the JSON and a markdown table beside it.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from experiments.common import markdown_head, provenance, scored_on, write_json_and_markdown
from jvf import data as data_mod
from jvf import encoder as enc
from jvf import evaluate, pipeline

LAMBDAS = evaluate.RIDGE_LAMBDAS
PIXEL_PATCHES = (2, 16)  # pixel patch sizes whose tokens the token MLP probes
MIN_SATURATION, MAX_CHROMA_DIST = 0.4, 0.25  # what the colour-pixel rule counts as a palette-coloured pixel


def success_states(d: dict, bowl_colors: np.ndarray) -> dict:
    """Every state where a pick episode's own instruction succeeds (t <= valid). d: ``pipeline.load_device_data``'s
    dict, bowl_colors [E, 2]. -> {"ep" [M], "t" [M], "held" [M] colour, "scene" [M, 3] block colours, "bowl" [M]
    bool: a bowl has the held colour}."""
    from envs.tasks import ALL_SPECS, TASK_IDS

    succ, valid = np.asarray(d["success"]), np.asarray(d["valid"])  # [E, T+1, 16], [E]
    instr, colours = np.asarray(d["instruction"]), np.asarray(d["block_colors"])  # [E], [E, 3]
    eps, ts = [np.zeros(0, int)], [np.zeros(0, int)]
    for e in range(len(instr)):
        if ALL_SPECS[instr[e], 0] == TASK_IDS["pick"]:
            t = np.nonzero(succ[e, :, instr[e]] & (np.arange(succ.shape[1]) <= valid[e]))[0]
            eps.append(np.full(len(t), e)), ts.append(t)
    ep, t = np.concatenate(eps), np.concatenate(ts)
    held = colours[ep, ALL_SPECS[instr[ep], 1]]
    return {"ep": ep, "t": t, "held": held, "scene": colours[ep],
            "bowl": (bowl_colors[ep] == held[:, None]).any(1)}


def _pick(scores: np.ndarray, scene: np.ndarray) -> np.ndarray:
    """scores [M, C] over palette colours, scene [M, 3] -> [M] the highest-scoring of the scene's colours."""
    return scene[np.arange(len(scene)), np.take_along_axis(scores, scene, 1).argmax(1)]


def block_mask_rule(d: dict, ss: dict, num_colours: int) -> np.ndarray:
    """-> [M] predicted colour: the scene block with the fewest visible pixels in its mask."""
    seg = np.asarray(d["block_seg"])[ss["ep"], ss["t"]]  # [M, h, w]
    px = np.stack([(seg == b + 1).sum((1, 2)) for b in range(3)], 1)  # [M, 3], blocks in scene order
    return ss["scene"][np.arange(len(px)), px.argmin(1)]


def colour_pixel_rule(frames: np.ndarray, scene: np.ndarray, palette: np.ndarray) -> np.ndarray:
    """frames [M, h, w, 3] u8 -> [M] the scene colour with the fewest pixels nearest its chromaticity."""
    pal = palette / palette.max(1, keepdims=True)  # [C, 3]
    counts = []
    for i in range(0, len(frames), 256):
        im = frames[i:i + 256].astype(np.float64) / 255.0
        mx = np.maximum(im.max(-1, keepdims=True), 1e-6)
        sat = 1.0 - im.min(-1) / mx[..., 0]
        dist = np.linalg.norm((im / mx)[..., None, :] - pal, axis=-1)  # [m, h, w, C]
        ok = (sat > MIN_SATURATION) & (dist.min(-1) < MAX_CHROMA_DIST)
        lab = np.where(ok, dist.argmin(-1), -1)
        counts.append(np.stack([(lab == c).sum((1, 2)) for c in range(len(pal))], 1))
    return _pick(-np.concatenate(counts).astype(np.float64), scene)


def linear_probe(x_tr, ss_tr, x_te, ss_te, num_colours: int, folds: int = 4) -> dict:
    """Ridge on one-hot colours, lambda by accuracy under episode-grouped CV. x [M, F] ->
    {"pred" [M'] on fresh scenes, "train_accuracy", "cv_accuracy", "lambda"}."""
    y = np.eye(num_colours)[ss_tr["held"]]
    groups = ss_tr["ep"]
    uniq = np.unique(groups)
    fold_of = {g: i % min(folds, len(uniq)) for i, g in enumerate(np.random.default_rng(0).permutation(uniq))}
    f = np.array([fold_of[g] for g in groups])
    hits = np.zeros(len(LAMBDAS))
    for i in range(f.max() + 1):
        tr, va = f != i, f == i
        mu, sd, y_mu, ws = evaluate._ridge_fits(x_tr[tr], y[tr], LAMBDAS)
        xv = (x_tr[va] - mu) / sd
        hits += [(_pick(xv @ w + y_mu, ss_tr["scene"][va]) == ss_tr["held"][va]).sum() for w in ws]
    best = int(np.argmax(hits))
    mu, sd, y_mu, (w,) = evaluate._ridge_fits(x_tr, y, (LAMBDAS[best],))
    train = (_pick((x_tr - mu) / sd @ w + y_mu, ss_tr["scene"]) == ss_tr["held"]).mean()
    return {"pred": _pick((x_te - mu) / sd @ w + y_mu, ss_te["scene"]), "train_accuracy": float(train),
            "cv_accuracy": float(hits[best] / len(groups)), "lambda": float(LAMBDAS[best])}


def token_mlp_probe(tok_tr, ss_tr, tok_te, ss_te, num_colours: int, *, steps: int = 1500, batch: int = 128,
                    width: int = 64, seed: int = 0) -> dict:
    """The same MLP on every token, max- and mean-pooled, then linear to palette-colour logits; cross-entropy over
    the scene's three colours. tok [M, N, F] -> {"pred" [M'] on fresh scenes, "train_accuracy", "final_loss"}."""
    mu, sd = tok_tr.mean((0, 1)), tok_tr.std((0, 1)) + 1e-6  # [F]
    norm = lambda t: jnp.asarray((t - mu) / sd, jnp.float32)  # noqa: E731
    F = tok_tr.shape[-1]
    k1, k2, k3 = jax.random.split(jax.random.key(seed), 3)
    params = {"w1": jax.random.normal(k1, (F, width)) / np.sqrt(F), "b1": jnp.zeros(width),
              "w2": jax.random.normal(k2, (width, width)) / np.sqrt(width), "b2": jnp.zeros(width),
              "w3": jax.random.normal(k3, (2 * width, num_colours)) / np.sqrt(2 * width), "b3": jnp.zeros(num_colours)}

    def logits(p, tok):  # tok [B, N, F] -> [B, C]
        h = jax.nn.gelu(jax.nn.gelu(tok @ p["w1"] + p["b1"]) @ p["w2"] + p["b2"])  # [B, N, W]
        return jnp.concatenate([h.max(1), h.mean(1)], -1) @ p["w3"] + p["b3"]

    def loss(p, tok, held, scene):
        among = jnp.take_along_axis(logits(p, tok), scene, 1)  # [B, 3]
        return optax.softmax_cross_entropy(among, (scene == held[:, None]).astype(jnp.float32)).mean()

    opt = optax.adamw(1e-3, weight_decay=1e-2)

    @jax.jit
    def step(p, o, tok, held, scene):
        val, g = jax.value_and_grad(loss)(p, tok, held, scene)
        upd, o = opt.update(g, o, p)
        return optax.apply_updates(p, upd), o, val

    o, val = opt.init(params), jnp.zeros(())
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        i = rng.integers(0, len(tok_tr), batch)
        params, o, val = step(params, o, norm(tok_tr[i]), jnp.asarray(ss_tr["held"][i]), jnp.asarray(ss_tr["scene"][i]))
    score = jax.jit(logits)

    def pred(tok, scene):
        return _pick(np.concatenate([np.asarray(score(params, norm(tok[i:i + 256])))
                                     for i in range(0, len(tok), 256)]), scene)

    return {"pred": pred(tok_te, ss_te["scene"]), "final_loss": float(val), "steps": steps, "width": width,
            "train_accuracy": float((pred(tok_tr, ss_tr["scene"]) == ss_tr["held"]).mean())}


def value_choice(ckpt: Path, frames: np.ndarray, texts: np.ndarray, scene: np.ndarray) -> np.ndarray:
    """A checkpoint's value on its encoder's latents of frames [M, h, w, 3] u8, under each episode's 16 scene texts
    texts [M, 16, 384]; -> [M] the colour of the block whose "pick up" instruction scores highest."""
    from envs.tasks import ALL_SPECS, TASK_IDS
    from jvf import value as value_mod

    man = pipeline._read_manifest(ckpt)
    cfg = pipeline.get_config(man["config"])
    enc_params, ecfg = pipeline.load_stage(ckpt, "encoder", cfg.encoder)
    v_params, vcfg = pipeline.load_stage(ckpt, "value", cfg.value)
    rows = np.nonzero(ALL_SPECS[:, 0] == TASK_IDS["pick"])[0]  # the 3 pick instructions, block ALL_SPECS[r, 1]
    score = jax.jit(jax.vmap(lambda z, cc: jax.vmap(lambda c: value_mod.score(v_params, vcfg, z, c))(cc)))
    z = evaluate._encode_all(enc_params, ecfg, frames)  # [M, N, D]
    v = np.concatenate([np.asarray(score(jnp.asarray(z[i:i + 256]), jnp.asarray(texts[i:i + 256][:, rows])))
                        for i in range(0, len(z), 256)])  # [M, 3]
    return scene[np.arange(len(v)), ALL_SPECS[rows, 1][v.argmax(1)]]


def pixel_tokens(frames: np.ndarray, q: int) -> np.ndarray:
    """frames [M, h, w, 3] u8 -> [M, (h/q)(w/q), q*q*3] f32 in [0, 1]: non-overlapping q x q patches."""
    M, h, w, _ = frames.shape
    x = frames.astype(np.float32).reshape(M, h // q, q, w // q, q, 3).transpose(0, 1, 3, 2, 4, 5) / 255.0
    return x.reshape(M, (h // q) * (w // q), q * q * 3)


def scored(pred: np.ndarray, ss: dict, **extra) -> dict:
    """Accuracy of predicted colours [M] on fresh scenes, overall and split by whether a bowl has the held colour."""
    hit = pred == ss["held"]
    return {"accuracy": float(hit.mean()), "accuracy_bowl_same_colour": float(hit[ss["bowl"]].mean()),
            "accuracy_no_bowl_same_colour": float(hit[~ss["bowl"]].mean()), **extra}


def markdown(res: dict) -> str:
    fmt = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
    lines = markdown_head(f"Which block is held? Read-outs of one pick success frame, scored on {scored_on(res)}",
                          res) + [
        f"Git revision {res['provenance']['git_revision']}; encoder of `{res['ckpt']}` (config `{res['config']}`); "
        f"fitted on {res['train_episodes']} episodes of `{res['data']}` ({res['train_success_states']} success "
        f"states), scored on {res['eval_episodes']} episodes ({res['eval_success_states']} success states; in "
        f"{res['eval_bowl_share']:.2f} of them a bowl has the held block's colour).", "",
        "Accuracy: the held block's colour is the predicted one of the scene's three (chance 1/3).", "",
        "| read-out | features | fresh scenes | a bowl has the held colour | no bowl has it | training scenes |",
        "|---|---|---|---|---|---|"]
    for r in res["probes"]:
        lines.append(f"| {r['probe']} | {r['features']} | {fmt(r['accuracy'])} | "
                     f"{fmt(r['accuracy_bowl_same_colour'])} | {fmt(r['accuracy_no_bowl_same_colour'])} | "
                     f"{fmt(r.get('train_accuracy'))} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.color_probe", description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt", required=True, help="a jvf.pipeline output dir with an encoder stage")
    ap.add_argument("--data", required=True, help="pick dataset with block masks to fit on")
    ap.add_argument("--eval-data", required=True, help="another pick dataset with block masks to score on")
    ap.add_argument("--mlp-steps", type=int, default=1500)
    ap.add_argument("--value-ckpt", action="append", default=[], metavar="NAME=DIR",
                    help="also score this checkpoint's value on the same states (repeatable)")
    ap.add_argument("--text-table", default=None, help="MiniLM table for --value-ckpt (see jvf.language)")
    ap.add_argument("--skip-probes", action="store_true", help="only the rules and --value-ckpt")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)

    def fail(msg: str) -> int:
        print(f"error: {msg}", file=sys.stderr, flush=True)
        return 2

    from envs.splits import COLOR_NAMES, COLOR_RGB

    try:
        man = pipeline._read_manifest(Path(args.ckpt))
        cfg = pipeline.get_config(man["config"])
        enc_params, ecfg = pipeline.load_stage(Path(args.ckpt), "encoder", cfg.encoder)
        ds, eval_ds = data_mod.Dataset(args.data), data_mod.Dataset(args.eval_data)
        for d in (ds, eval_ds):
            pipeline.require_same_camera(man, d, args.ckpt, str(d.root))
        values = dict(v.split("=", 1) for v in args.value_ckpt)
        if len(values) != len(args.value_ckpt):
            raise ValueError("--value-ckpt takes NAME=DIR with distinct names")
        no_text = lambda texts: np.zeros((len(texts), 1), np.float32)  # noqa: E731 (no probe reads the texts)
        if values:
            from jvf.language import embedder

            text_embed = embedder(args.text_table)
            for d in values.values():
                pipeline.require_same_camera(pipeline._read_manifest(Path(d)), eval_ds, d, str(eval_ds.root))
        tr = pipeline.load_device_data(ds, np.arange(len(ds)), no_text, block_seg=True)
        te = pipeline.load_device_data(eval_ds, np.arange(len(eval_ds)), text_embed if values else no_text,
                                       block_seg=True)
    except (data_mod.DataError, pipeline.PipelineError, ValueError, KeyError, OSError) as e:
        return fail(str(e))
    C = len(COLOR_NAMES)
    bowls = [np.stack([np.asarray(x.episode(g)["bowl_colors"]) for g in range(len(x))]) for x in (ds, eval_ds)]
    ss_tr, ss_te = success_states(tr, bowls[0]), success_states(te, bowls[1])
    if len(ss_tr["ep"]) == 0 or len(ss_te["ep"]) == 0:
        return fail("both datasets need successful pick episodes")
    fr_tr = np.asarray(tr["images"])[ss_tr["ep"], ss_tr["t"]]  # [M, h, w, 3] u8
    fr_te = np.asarray(te["images"])[ss_te["ep"], ss_te["t"]]
    probes = [dict(probe="rule, block masks", features="renderer's block masks",
                   **scored(block_mask_rule(te, ss_te, C), ss_te)),
              dict(probe="rule, colour pixels", features="pixels by nearest palette chromaticity",
                   **scored(colour_pixel_rule(fr_te, ss_te["scene"], COLOR_RGB[:, :3]), ss_te))]
    for name, d in values.items():
        print(f"[jvf] value of {name}", flush=True)
        try:
            pred = value_choice(Path(d), fr_te, np.asarray(te["text"])[ss_te["ep"]], ss_te["scene"])
        except (pipeline.PipelineError, ValueError, KeyError, OSError) as e:
            return fail(f"--value-ckpt {name}: {e}")
        probes.append(dict(probe="value", features=f"{name} (`{d}`)", **scored(pred, ss_te)))
    for p in probes:
        print(f"[jvf] {p['probe']}: {p['accuracy']:.3f}", flush=True)
    if args.skip_probes:
        return finish(args, argv, cfg, ds, eval_ds, ss_tr, ss_te, probes)
    rand_params = enc.init(jax.random.key(cfg.seed + 1), ecfg)
    token_sets = {"trained encoder tokens": lambda f: evaluate._encode_all(enc_params, ecfg, f),
                  "random encoder tokens": lambda f: evaluate._encode_all(rand_params, ecfg, f)}
    for name, tok in token_sets.items():
        print(f"[jvf] linear probe on {name}", flush=True)
        t_tr, t_te = np.asarray(tok(fr_tr), np.float64), np.asarray(tok(fr_te), np.float64)
        r = linear_probe(t_tr.reshape(len(t_tr), -1), ss_tr, t_te.reshape(len(t_te), -1), ss_te, C)
        probes.append(dict(probe="linear", features=name, **scored(r.pop("pred"), ss_te, **r)))
        print(f"[jvf] token MLP on {name}", flush=True)
        r = token_mlp_probe(t_tr.astype(np.float32), ss_tr, t_te.astype(np.float32), ss_te, C, steps=args.mlp_steps)
        probes.append(dict(probe="token MLP", features=name, **scored(r.pop("pred"), ss_te, **r)))
    print("[jvf] linear probe on pixels (2x2 average-pooled)", flush=True)
    px_tr = pixel_tokens(fr_tr, 2).reshape(len(fr_tr), -1, 2 * 2, 3).mean(2).reshape(len(fr_tr), -1)
    px_te = pixel_tokens(fr_te, 2).reshape(len(fr_te), -1, 2 * 2, 3).mean(2).reshape(len(fr_te), -1)
    r = linear_probe(px_tr.astype(np.float64), ss_tr, px_te.astype(np.float64), ss_te, C)
    probes.append(dict(probe="linear", features="pixels, 2x2 average-pooled", **scored(r.pop("pred"), ss_te, **r)))
    for q in PIXEL_PATCHES:
        print(f"[jvf] token MLP on {q}x{q} pixel patches", flush=True)
        r = token_mlp_probe(pixel_tokens(fr_tr, q), ss_tr, pixel_tokens(fr_te, q), ss_te, C, steps=args.mlp_steps)
        probes.append(dict(probe="token MLP", features=f"pixel patches {q}x{q}", **scored(r.pop("pred"), ss_te, **r)))
    for p in probes:
        if "train_accuracy" in p:
            print(f"[jvf] {p['probe']} / {p['features']}: {p['accuracy']:.3f} (training scenes "
                  f"{p['train_accuracy']:.3f})", flush=True)
    return finish(args, argv, cfg, ds, eval_ds, ss_tr, ss_te, probes)


def finish(args, argv, cfg, ds, eval_ds, ss_tr, ss_te, probes) -> int:
    command = "python -m experiments.color_probe " + " ".join(argv if argv is not None else sys.argv[1:])
    res = {"provenance": dict(provenance(), command=command), "ckpt": args.ckpt, "config": cfg.name,
           "data": args.data, "eval_data": args.eval_data, "train_episodes": len(ds), "eval_episodes": len(eval_ds),
           "train_success_states": int(len(ss_tr["ep"])), "eval_success_states": int(len(ss_te["ep"])),
           "eval_bowl_share": float(ss_te["bowl"].mean()), "probes": probes}
    write_json_and_markdown(args.out, res, markdown(res))
    return 0


if __name__ == "__main__":
    import jvf

    jvf.enable_compilation_cache()
    raise SystemExit(main())
