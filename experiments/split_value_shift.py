"""How the language value reads each scene split of the generalisation metric (envs.splits): the success
probability it gives the reset frame (the instruction not yet met) and the frame where the scripted expert met the
instruction, on the same scenes and instructions as an ``experiments.closed_loop`` run with the same seed.

    python -m experiments.split_value_shift --ckpt checkpoints/drawer --env drawer --episodes 8 --seed 1 \\
        --text-table .jvf_text/minilm_table.npz --out experiments/results/generalization_drawer_cpu/value_shift.json

Per split: the success probability sigmoid(V(z, c)) of the value's planning score (jvf.value.score, the logit that
select ranks candidates by) at the reset frame and at the expert's goal frame
(episodes where the expert met the instruction), their AUC (the probability that a goal frame outscores a reset
frame), and the mean L1 distance of the split's reset latents from split train's (the same reset keys, so the same
layouts where the split keeps them). A value that rates reset frames of a split as successes cannot rank candidates
there: select's imagined futures all score alike.

``--values NAME=DIR,...`` also scores the value stage of each DIR (e.g. a value retrained with an augmentation on the
same frozen encoder, ``jvf.pipeline --stages value``) on the same frames and instructions, under ``values`` per
split. A DIR whose encoder differs from ``--ckpt``'s is refused (its value read other latents).
"""
from __future__ import annotations

import argparse
import sys

import numpy as np

from experiments.common import provenance, write_json
from jvf.evaluate import auc


def _auc(pos: np.ndarray, neg: np.ndarray) -> float | None:
    """jvf.evaluate.auc of positives [P] against negatives [M]; None (JSON null) when either side is empty."""
    if len(pos) == 0 or len(neg) == 0:
        return None
    return auc(np.concatenate([pos, neg]), np.arange(len(pos) + len(neg)) < len(pos))


def _same_encoder(a: str, b: str) -> bool:
    """The encoder stages of two checkpoint dirs hold identical files (``experiments.value_objectives._same_tree``,
    the check its ``prepare`` makes of the copies a retrained value sits on)."""
    from pathlib import Path

    from experiments.value_objectives import _same_tree

    return _same_tree(Path(a) / "encoder", Path(b) / "encoder")


def load_values(ckpt: str, values: dict[str, str], like_cfg) -> dict:
    """{name: DIR} -> {name: value params} of each DIR's value stage; ValueError when a DIR's encoder is not
    ``ckpt``'s or its value config differs from ``like_cfg`` (the loaded agent's)."""
    from jvf import pipeline

    out = {}
    for name, d in values.items():
        if not _same_encoder(ckpt, d):
            raise ValueError(f"{d}: its encoder is not {ckpt}'s, so its value read other latents")
        params, cfg = pipeline.load_stage(d, "value")
        if cfg != like_cfg:
            raise ValueError(f"{d}: value config differs from {ckpt}'s ({cfg} against {like_cfg})")
        out[name] = params
    return out


def _scores(p0: np.ndarray, pg: np.ndarray, reached: np.ndarray) -> dict:
    return {"p_success_reset_mean": float(p0.mean()), "p_success_reset_min": float(p0.min()),
            "p_success_goal_mean": float(pg[reached].mean()) if reached.any() else None,
            "auc_goal_vs_reset": _auc(pg[reached], p0)}


def measure(ckpt: str, env_name: str, splits: list[str], episodes: int, seed: int, language_split: str,
            text_table: str | None, values: dict[str, str] | None = None) -> dict:
    import jax
    import jax.numpy as jnp

    import envs
    from jvf import language, mpc

    agent = mpc.load_agent(ckpt, "select", K=16)
    embed = language.TextTable(text_table).embed if text_table else language.embed
    k_reset, k_text, _ = jax.random.split(jax.random.key(seed), 3)  # as mpc.Runner.run splits its key
    terminal = jax.jit(jax.vmap(lambda p, z, c: agent.models.terminal(p, z, c), in_axes=(None, 0, 0)))
    if values:
        from jvf import pipeline
        extra = load_values(ckpt, values, pipeline.load_stage(ckpt, "value")[1])
    else:
        extra = {}
    out, z_train = {}, None
    for split in splits:
        runner = mpc.Runner(envs.make(env_name, split), agent)
        encode = jax.jit(lambda e, st, r=runner: e.encode_batch(jax.vmap(r.renderer.render)(st)))  # [E, N, D]
        print(f"[jvf] {split}: resetting {episodes} episode(s), running the scripted expert to each goal "
              f"(the first split compiles the reset, render, encoder, expert and value programs)", flush=True)
        states = runner.reset(k_reset, episodes)
        texts = runner.sample_texts(jax.device_get(states.info), k_text, language_split)
        c = jnp.asarray(embed(texts), jnp.float32)  # [E, 384]
        z0 = encode(agent.encoder, states)
        goal = runner.goal(states, jax.random.fold_in(jax.random.key(seed), 7))
        def probs(params):  # -> P(success) at the reset frames [E] and at the expert's goal frames [E]
            return (np.asarray(jax.nn.sigmoid(terminal(params, z0, c)), np.float64),
                    np.asarray(jax.nn.sigmoid(terminal(params, jnp.asarray(goal["z"]), c)), np.float64))

        p0, pg = probs(agent.models.params)
        reached = np.asarray(goal["reached"], bool)
        by_value = {name: _scores(*probs(dict(agent.models.params, value=vp)), reached) for name, vp in extra.items()}
        z0 = np.asarray(z0, np.float64)
        if z_train is None and split == "train":
            z_train = z0
        out[split] = {"episodes": episodes, "expert_reached": int(reached.sum()), **_scores(p0, pg, reached),
                      "reset_latent_l1_from_train": (float(np.mean(np.abs(z0 - z_train)))
                                                     if z_train is not None else None),
                      "texts": texts, **({"values": by_value} if by_value else {})}
        for name, r in [(ckpt, out[split])] + list(by_value.items()):
            g = r["p_success_goal_mean"]
            print(f"[jvf] {split}, value of {name}: P(success) reset {r['p_success_reset_mean']:.3f}, goal "
                  f"{g if g is None else round(g, 3)}, AUC {r['auc_goal_vs_reset']}, expert reached "
                  f"{out[split]['expert_reached']}/{episodes}", flush=True)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.split_value_shift", description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt", required=True)
    ap.add_argument("--env", default="drawer")
    ap.add_argument("--splits", default="train,heldout_color,heldout_layout,heldout_light",
                    help="comma-separated; put train first for the latent-shift column")
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--language-split", default="heldout_paraphrase")
    ap.add_argument("--text-table", default=None)
    ap.add_argument("--values", default="",
                    help="NAME=DIR,...: also score each DIR's value stage (same frozen encoder) on the same frames")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    import envs

    splits = [s for s in args.splits.split(",") if s]
    bad = [s for s in splits if s not in envs.SCENE_SPLITS]
    if bad or not splits or args.episodes < 1:
        print(f"error: splits must be among {', '.join(envs.SCENE_SPLITS)} (got {args.splits!r}) and episodes >= 1",
              file=sys.stderr)
        return 2
    pairs = [v.split("=", 1) for v in args.values.split(",") if v]
    values = {p[0]: p[1] for p in pairs if len(p) == 2}
    if len(values) != len(pairs) or any(not n or not d for n, d in values.items()):
        print(f"error: --values takes NAME=DIR,... with distinct names (got {args.values!r})", file=sys.stderr)
        return 2
    prov = provenance()
    try:
        res = measure(args.ckpt, args.env, splits, args.episodes, args.seed, args.language_split, args.text_table,
                      values)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    write_json(args.out, {"provenance": prov, "env": args.env, "ckpt": args.ckpt, "seed": args.seed,
                          "language_split": args.language_split, "values": values, "splits": res})
    return 0


if __name__ == "__main__":
    sys.exit(main())
