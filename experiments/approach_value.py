"""Can the value learn a gradient towards the named block from posed approach scenes? (issue 7, item 2: what limits
the closed loop; issue 6: "give a gradient far from success", "smaller distance to the target object beats larger".)

``experiments.candidate_fidelity`` found that in the approach phase select's score is uncorrelated with progress to
the named block (Spearman 0.03 to 0.16): the value, trained on expert episodes, rises mostly once the block is
grasped, and says little about which of two hands still in the air is closer. This experiment teaches it that from
scenes posed without simulating (``envs.synth.make_approach_generator``: per layout, the open hand at several places
around the named block a, the frames differing only in where the hand is, as select's candidate futures from one
state do) and asks whether it carries over to select's imagined futures.

    python -m experiments.approach_value --ckpt checkpoints/pick --layouts 512 --hands 4 --mode-scenes 1024 \
        --steps 600 --text-table .jvf_text/minilm_table.npz --work /tmp/approach \
        --out experiments/results/approach_value_pick_cpu.json
    python -m experiments.candidate_fidelity --ckpt /tmp/approach/agent/pick ...   # the same states, this value

Steps:
1. scenes: ``--layouts`` approach layouts of ``--hands`` poses each and ``--mode-scenes`` scenes in the six modes of
   ``envs.synth.make_generator`` (successes and near misses of every task) for fitting; ``--test-layouts`` and
   ``--test-mode-scenes`` fresh ones (seed + 1) for scoring; all rendered as the checkpoint's encoder was trained;
2. every frame through the checkpoint's frozen encoder, z [N, D];
3. the checkpoint's value ensemble, from its trained params, fine-tuned ``--steps`` steps on

       L = rank_weight * -log sigmoid(V(z_i, c_a) - V(z_j, c_a))  over same-layout pairs with d_i + margin < d_j
         + BCE(V(z, c_k), mean_e sigmoid(V0_e(z, c_k)))            over the mode scenes and all 16 instructions

   where d is the distance from the finger-pad midpoint to block a, c_a "pick block a" with one random train
   phrasing per layout, and V0 the checkpoint's value (distillation: what it did on success and near-miss states
   is kept, the ranking only adds an order among states it called failures alike);
4. scored before and after, with held-out paraphrases: on the test layouts, per layout the Spearman rho over its
   hands of V(z, c_a) with -d (mean over layouts) and the accuracy over pairs more than ``--margin`` apart; on the
   test mode scenes the success AUC over all 16 instructions and own-first (``experiments.oracle_value``);
5. the fine-tuned value saved as a checkpoint (``--work``/value) and an agent dir (``--work``/agent/<env>: the
   checkpoint's encoder, world model and prior, this value) for ``experiments.candidate_fidelity`` and
   ``experiments.closed_loop``.

Compiles five programs (two scene generators, the encoder, the scorer, the train step).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from scipy import stats

from envs import synth
from experiments import common
from experiments import oracle_value as ov
from experiments.common import markdown_head, provenance, write_json_and_markdown
from experiments.synth_scenes import checkpoint_camera


def hand_pairs(M: int) -> tuple[np.ndarray, np.ndarray]:
    """All ordered pairs (i, j), i != j, of M hands -> (i [M(M-1)], j [M(M-1)])."""
    i, j = np.nonzero(~np.eye(M, dtype=bool))
    return i, j


def pair_weights(dist: np.ndarray, margin: float) -> np.ndarray:
    """dist [B, M] -> [B, M(M-1)] float: 1 where hand i is closer to the named block than hand j by more than margin
    (i the preferred side), else 0, over ``hand_pairs(M)``."""
    i, j = hand_pairs(dist.shape[1])
    return (dist[:, i] + margin < dist[:, j]).astype(np.float32)


def approach_metrics(v: np.ndarray, dist: np.ndarray, margin: float) -> dict:
    """v, dist [n, M] (the own instruction's score and the distance to the named block per hand) -> mean per-layout
    Spearman rho of v with -dist (layouts with constant v or dist skipped), and the accuracy of v over the pairs more
    than margin apart (ties count half)."""
    rhos = [stats.spearmanr(a, -b).statistic for a, b in zip(v, dist) if np.ptp(a) > 0 and np.ptp(b) > 0]
    i, j = hand_pairs(v.shape[1])
    w = pair_weights(dist, margin) > 0  # [n, P]: hand i closer
    dv = (v[:, i] - v[:, j])[w]
    return {"rho_score_progress": float(np.mean(rhos)) if rhos else None, "layouts": int(len(v)),
            "pairs": int(w.sum()), "pair_accuracy": float(np.mean((dv > 0) + 0.5 * (dv == 0))) if dv.size else None}


def approach_texts(tx: ov.Texts, scenes: dict, split: str, rng: np.random.Generator) -> np.ndarray:
    """-> [n] text rows of "pick block a" (a = scenes["target"]), one phrasing per layout, shared by its hands."""
    rows = tx.index(ov.instruction_colors(scenes), split, rng)  # [n, 16]
    return rows[np.arange(len(rows)), scenes["own"]]


def finetune(v_params, vcfg, z_app, dist, c_app_rows, z_mode, cols_mode, tx: ov.Texts, *, steps: int, batch: int,
             rank_weight: float, margin: float, lr: float, seed: int, log=print, instr_pairs=None,
             instr_weight: float = 0.0):
    """Fine-tune the value (step 3 of the module docstring). z_app [n, M, N, D], dist [n, M], c_app_rows [n],
    z_mode [m, N, D], cols_mode [m, 16, 2]. -> (params, last metrics).

    ``instr_pairs`` (with ``instr_weight`` > 0) adds ``instr_weight`` x a ranking loss between two instructions in one
    state: a host function (rng, batch) -> {"z_i" [batch, N, D], "pos", "neg" [batch] text rows of ``tx``, "w_i"
    [batch] pair weights}, drawn after the other batch parts of each step; without it the rng stream is unchanged."""
    import jax
    import jax.numpy as jnp

    from jvf import train as train_mod
    from jvf import value as value_mod

    table = jnp.asarray(tx.vecs)  # [T, 384]
    v0 = jax.tree_util.tree_map(jnp.asarray, v_params)
    M = z_app.shape[1]
    pi, pj = hand_pairs(M)

    def loss_fn(params, b, key):
        B = b["z_app"].shape[0]
        c = table[b["c_app"]]  # [B, 384]
        rank = value_mod.v_rank_loss(params, vcfg, {  # every ordered pair of each layout's hands, weighted
            "z_pos": b["z_app"][:, pi].reshape((-1,) + b["z_app"].shape[2:]),
            "z_neg": b["z_app"][:, pj].reshape((-1,) + b["z_app"].shape[2:]),
            "c": jnp.repeat(c, len(pi), axis=0),
            "mask": jnp.broadcast_to(b["w"].reshape(1, B * len(pi)), (vcfg.ensemble_size, B * len(pi)))})
        cs = table[b["ti_mode"]]  # [Bm, 16, 384]
        y = jax.nn.sigmoid(jax.lax.stop_gradient(value_mod.instruction_logits(v0, vcfg, b["z_mode"], cs))).mean(0)
        distill, _ = value_mod.instruction_grid_losses(params, vcfg, {"z": b["z_mode"], "c": cs, "y": y})
        if "z_i" not in b:
            return rank_weight * rank + distill, {"rank": rank, "distill": distill}
        instr = value_mod.v_rank_loss(params, vcfg, {  # one latent, two texts: the nearer block's beats the other's
            "z_pos": b["z_i"], "z_neg": b["z_i"], "c_pos": table[b["pos"]], "c_neg": table[b["neg"]],
            "mask": jnp.broadcast_to(b["w_i"][None], (vcfg.ensemble_size,) + b["w_i"].shape)})
        return rank_weight * rank + distill + instr_weight * instr, {"rank": rank, "distill": distill, "instr": instr}

    ocfg = train_mod.OptimConfig(lr=lr, warmup_steps=min(50, steps // 10), decay_steps=steps)
    opt = train_mod.make_optimizer(ocfg)
    step = train_mod.make_train_step(loss_fn, opt, compute_dtype=jnp.float32)
    state = train_mod.init_train_state(jax.random.key(seed), v0, opt)
    rng = np.random.default_rng(seed)
    w_all = pair_weights(dist, margin)  # [n, P]
    t0, met = time.time(), {}
    for k in range(steps):
        ia, im = rng.integers(len(z_app), size=batch), rng.integers(len(z_mode), size=batch)
        b = {"z_app": jnp.asarray(z_app[ia]), "c_app": jnp.asarray(c_app_rows[ia]), "w": jnp.asarray(w_all[ia]),
             "z_mode": jnp.asarray(z_mode[im]), "ti_mode": jnp.asarray(tx.index(cols_mode[im], "train", rng))}
        if instr_pairs is not None and instr_weight > 0:
            b.update({k: jnp.asarray(v) for k, v in instr_pairs(rng, batch).items()})
        if k == 0:
            log("[approach_value] compiling the train step")
        state, met = step(state, b)
        if k == 0 or (k + 1) % max(steps // 10, 1) == 0:
            log(f"[approach_value]   step {k + 1}/{steps}: rank {float(met['rank']):.4f} distill "
                f"{float(met['distill']):.4f}" + (f" instr {float(met['instr']):.4f}" if "instr" in met else "")
                + f" ({time.time() - t0:.0f} s)")
    return jax.device_get(state.params), {k: float(v) for k, v in met.items()}


def score_sets(params, vcfg, tx: ov.Texts, test: dict) -> dict:
    """The value's scores on the test sets (held-out paraphrases) -> {"approach": approach_metrics, "modes": AUC and
    own-first of ``ov.instruction_metrics``}."""
    n, M = test["dist"].shape
    rows = np.repeat(test["ti_app"][:, None], M, 1).reshape(-1)  # [n * M]
    z = test["z_app"].reshape((n * M,) + test["z_app"].shape[2:])
    v = ov.score_all(params, vcfg, z, np.repeat(rows[:, None], 16, 1), tx.vecs)[:, 0].reshape(n, M)
    modes = ov.instruction_metrics(ov.score_all(params, vcfg, test["z_mode"], test["ti_mode"], tx.vecs),
                                   test["mode"]["success"], test["mode"]["own"], test["ti_mode"], tx,
                                   "heldout_paraphrase")
    return {"approach": approach_metrics(v, test["dist"], test["margin"]), "modes": modes}


def markdown(res: dict) -> str:
    lines = markdown_head(f"Approach-scene value fine-tuning: {res['env']}, `{res['ckpt']}`", res)
    lines += [f"{res['layouts']} approach layouts x {res['hands']} hands and {res['mode_scenes']} mode scenes to fit; "
              f"scored on {res['test_layouts']} fresh layouts and {res['test_mode_scenes']} fresh mode scenes, "
              f"held-out paraphrases. {res['steps']} steps, rank weight {res['rank_weight']}, margin "
              f"{res['margin']} m, radius power {res.get('radius_power', 1.0)}; the hands of the fitting layouts "
              f"are {res['fit_dist_m']['p10']:.3f} / {res['fit_dist_m']['p50']:.3f} / {res['fit_dist_m']['p90']:.3f} "
              "m (10th / 50th / 90th percentile) from the named block.", "",
              "| value | approach: rho(V, progress) per layout | approach: pair accuracy | modes: AUC (16 instr.) | "
              "modes: own first, pick / place / stack |", "|---|---|---|---|---|"]

    def f(x):
        return "-" if x is None else f"{x:.3f}"

    for name, key in (("checkpoint's", "before"), ("fine-tuned", "after")):
        a, m = res[key]["approach"], res[key]["modes"]
        own = " / ".join(f(m["tasks"].get(t, {}).get("own_ranks_first")) for t in ("pick", "place", "stack"))
        lines.append(f"| {name} | {f(a['rho_score_progress'])} | {f(a['pair_accuracy'])} | {f(m.get('auc'))} | "
                     f"{own} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ckpt", required=True)
    ap.add_argument("--layouts", type=int, default=512)
    ap.add_argument("--hands", type=int, default=4)
    ap.add_argument("--mode-scenes", type=int, default=1024)
    ap.add_argument("--test-layouts", type=int, default=128)
    ap.add_argument("--test-mode-scenes", type=int, default=512)
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--batch", type=int, default=32, help="layouts (and mode scenes) per step")
    ap.add_argument("--rank-weight", type=float, default=1.0)
    ap.add_argument("--radius-power", type=float, default=1.0,
                    help="hands' horizontal offset = 25 cm x u ** power (u uniform): above 1, more hands near the block")
    ap.add_argument("--margin", type=float, default=0.02, help="m: pairs closer in distance than this are not ranked")
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--split", default="train")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--text-table", default=None)
    ap.add_argument("--work", required=True, help="folder for the fine-tuned value and the agent dir")
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    if min(a.layouts, a.mode_scenes, a.test_layouts, a.test_mode_scenes, a.steps, a.batch) < 1 or a.hands < 2:
        print("error: --hands needs >= 2, and the counts, --steps and --batch >= 1", file=sys.stderr)
        return 2
    from jvf import checkpoint, pipeline
    from jvf import evaluate
    from jvf.language import embedder

    try:
        enc_params, ecfg = pipeline.load_stage(a.ckpt, "encoder")
        v_params, vcfg = pipeline.load_stage(a.ckpt, "value")
        man = pipeline._read_manifest(Path(a.ckpt))
        tx = ov.Texts(embedder(a.text_table))
    except (checkpoint.CheckpointError, pipeline.PipelineError, ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    env_name, camera, prov, t_start = man.get("env", "pick"), checkpoint_camera(man), provenance(), time.time()
    kw = dict(image_size=ecfg.image_size, camera=camera)
    sets = {}
    for name, n, m, seed in (("fit", a.layouts, a.mode_scenes, a.seed), ("test", a.test_layouts, a.test_mode_scenes,
                                                                         a.seed + 1)):
        app = synth.generate_approach(env_name, a.split, n, seed, hands=a.hands, radius_power=a.radius_power, **kw)
        mode = synth.generate(env_name, a.split, m, seed, **kw)
        print(f"[approach_value] {name}: encoding {n * a.hands} approach frames and {m} mode scenes", flush=True)
        z_app = evaluate._encode_all(enc_params, ecfg, app["image"].reshape((-1,) + app["image"].shape[2:]))
        sets[name] = {"app": app, "mode": mode, "dist": app["dist"], "margin": a.margin,
                      "z_app": z_app.reshape((n, a.hands) + z_app.shape[1:]),
                      "z_mode": evaluate._encode_all(enc_params, ecfg, mode["image"]),
                      "hand_err_p95": float(np.percentile(app["hand_err"], 95))}
    rng = np.random.default_rng(a.seed + 7)
    fit, test = sets["fit"], sets["test"]
    test["ti_app"] = approach_texts(tx, test["app"], "heldout_paraphrase", rng)
    test["ti_mode"] = tx.index(ov.instruction_colors(test["mode"]), "heldout_paraphrase", rng)
    before = score_sets(v_params, vcfg, tx, test)
    print(f"[approach_value] the checkpoint's value: {before['approach']}", flush=True)
    params, last = finetune(v_params, vcfg, fit["z_app"], fit["dist"],
                            approach_texts(tx, fit["app"], "train", np.random.default_rng(a.seed)), fit["z_mode"],
                            ov.instruction_colors(fit["mode"]), tx, steps=a.steps, batch=a.batch,
                            rank_weight=a.rank_weight, margin=a.margin, lr=a.lr, seed=a.seed)
    after = score_sets(params, vcfg, tx, test)
    print(f"[approach_value] fine-tuned: {after['approach']}", flush=True)
    work = Path(a.work)
    metrics = {"steps_done": a.steps, **last, "approach_rho_after": after["approach"]["rho_score_progress"]}
    checkpoint.save(str(work / "value"), a.steps, params, vcfg, metrics=metrics,
                    extra={"command": prov["command"], "git_revision": prov.get("git_revision"), "from": a.ckpt})
    agent = common.link_agent_dir(a.ckpt, {"value": work / "value"}, work / "agent" / env_name,
                                  note={"value_note": "the checkpoint's value fine-tuned by experiments.approach_value"})
    res = {"provenance": prov, "env": env_name, "ckpt": a.ckpt, "camera": camera, "split": a.split,
           "layouts": a.layouts, "hands": a.hands, "mode_scenes": a.mode_scenes, "test_layouts": a.test_layouts,
           "test_mode_scenes": a.test_mode_scenes, "steps": a.steps, "batch": a.batch, "rank_weight": a.rank_weight,
           "margin": a.margin, "radius_power": a.radius_power, "lr": a.lr, "seed": a.seed, "agent_dir": str(agent),
           "fit_dist_m": {q: float(np.percentile(fit["dist"], p)) for q, p in (("p10", 10), ("p50", 50), ("p90", 90))},
           "hand_err_p95_m": {k: sets[k]["hand_err_p95"] for k in sets}, "last_batch": last,
           "before": before, "after": after, "seconds_incl_compile": round(time.time() - t_start, 1)}
    write_json_and_markdown(a.out, res, markdown(res))
    return 0


if __name__ == "__main__":
    import jvf

    jvf.enable_compilation_cache()
    raise SystemExit(main())
