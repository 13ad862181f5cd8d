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


def measure(ckpt: str, env_name: str, splits: list[str], episodes: int, seed: int, language_split: str,
            text_table: str | None) -> dict:
    import jax
    import jax.numpy as jnp

    import envs
    from jvf import language, mpc

    agent = mpc.load_agent(ckpt, "select", K=16)
    embed = language.TextTable(text_table).embed if text_table else language.embed
    k_reset, k_text, _ = jax.random.split(jax.random.key(seed), 3)  # as mpc.Runner.run splits its key
    terminal = jax.jit(jax.vmap(lambda p, z, c: agent.models.terminal(p, z, c), in_axes=(None, 0, 0)))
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
        p0 = np.asarray(jax.nn.sigmoid(terminal(agent.models.params, z0, c)), np.float64)  # [E]
        pg = np.asarray(jax.nn.sigmoid(terminal(agent.models.params, jnp.asarray(goal["z"]), c)), np.float64)
        reached = np.asarray(goal["reached"], bool)
        z0 = np.asarray(z0, np.float64)
        if z_train is None and split == "train":
            z_train = z0
        out[split] = {"episodes": episodes, "expert_reached": int(reached.sum()),
                      "p_success_reset_mean": float(p0.mean()), "p_success_reset_min": float(p0.min()),
                      "p_success_goal_mean": float(pg[reached].mean()) if reached.any() else None,
                      "auc_goal_vs_reset": _auc(pg[reached], p0),
                      "reset_latent_l1_from_train": (float(np.mean(np.abs(z0 - z_train)))
                                                     if z_train is not None else None),
                      "texts": texts}
        r = out[split]
        print(f"[jvf] {split}: P(success) reset {r['p_success_reset_mean']:.3f}, goal "
              f"{r['p_success_goal_mean'] if r['p_success_goal_mean'] is None else round(r['p_success_goal_mean'], 3)}"
              f", AUC {r['auc_goal_vs_reset']}, expert reached {r['expert_reached']}/{episodes}", flush=True)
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
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    import envs

    splits = [s for s in args.splits.split(",") if s]
    bad = [s for s in splits if s not in envs.SCENE_SPLITS]
    if bad or not splits or args.episodes < 1:
        print(f"error: splits must be among {', '.join(envs.SCENE_SPLITS)} (got {args.splits!r}) and episodes >= 1",
              file=sys.stderr)
        return 2
    prov = provenance()
    res = measure(args.ckpt, args.env, splits, args.episodes, args.seed, args.language_split, args.text_table)
    write_json(args.out, {"provenance": prov, "env": args.env, "ckpt": args.ckpt, "seed": args.seed,
                          "language_split": args.language_split, "splits": res})
    return 0


if __name__ == "__main__":
    sys.exit(main())
