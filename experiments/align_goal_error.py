"""How far baseline B2's language-aligned goal latent lands from B1's expert goal latent, on closed-loop reset states.

For the episodes ``experiments.closed_loop`` runs with the same ``--seed`` and ``--batch`` (same reset states, same
sampled instruction texts), this computes
- z_b2 = A(z_0, c), the aligner's goal latent (planner cem-lang, ``jvf.align``), from the reset frame and the text;
- z_b1, the encoded frame of the state the scripted expert reaches from the same reset state (planner cem-image);
- z_0, the encoded reset frame itself;
and reports mean |z_b2 - z_b1| against mean |z_0 - z_b1| (the aligner against "nothing moves") and against
mean |z_bar - z_b1|, with z_bar the mean of the B1 goals over the episodes (a goal that ignores the scene). No MPC
step runs: ``Runner.run(..., max_replans=0)`` only resets and makes the goals.

    python -m experiments.align_goal_error --ckpt checkpoints/drawer --env drawer --episodes 8 --seed 1 \
        --text-table .jvf_text/minilm_table.npz --out experiments/results/b2_language_latent_drawer_cpu/goal_error.json
"""
from __future__ import annotations

import argparse
import sys

import numpy as np


def main(argv=None) -> int:
    import jax

    import envs
    from jvf import checkpoint, mpc
    from experiments.common import provenance, write_json

    ap = argparse.ArgumentParser(prog="python -m experiments.align_goal_error", description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt", required=True)
    ap.add_argument("--env", default="drawer")
    ap.add_argument("--split", default="train")
    ap.add_argument("--language-split", default="heldout_paraphrase")
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--batch", type=int, default=8, help="as experiments.closed_loop's --batch (it sets the keys)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--text-table", default=None)
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    embed = None
    if args.text_table:
        from jvf.language import TextTable

        embed = TextTable(args.text_table).embed
    prov = provenance()
    try:
        b2 = mpc.load_agent(args.ckpt, "cem-lang", K=4)
        b1 = mpc.load_agent(args.ckpt, "cem-image", K=4)
    except (mpc.AgentError, checkpoint.CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    env = envs.make(args.env, args.split)
    cfg = mpc.MPCConfig(image_size=b2.encoder.cfg.image_size)
    r2, r1 = mpc.Runner(env, b2, cfg), mpc.Runner(env, b1, cfg)
    rows = {"b2": [], "b1": [], "z0": [], "reached": [], "texts": []}
    done = 0
    while done < args.episodes:
        n = min(args.batch, args.episodes - done)
        key = jax.random.fold_in(jax.random.key(args.seed), done)  # experiments.closed_loop's key of this batch
        g2 = r2.run(key, n, language_split=args.language_split, text_embed=embed, max_replans=0)
        g1 = r1.run(key, n, language_split=args.language_split, text_embed=embed, max_replans=0)
        if g2["texts"] != g1["texts"]:
            raise RuntimeError("the two runners sampled different instruction texts for the same key")
        states = r2.reset(jax.random.split(key, 3)[0], n)  # Runner.run's reset key
        frames = jax.vmap(r2.renderer.render)(states)
        rows["z0"].append(np.asarray(b2.encoder.encode_batch(frames)))
        rows["b2"].append(g2["goal"]["z"])
        rows["b1"].append(g1["goal"]["z"])
        rows["reached"].extend(np.asarray(g1["goal"]["reached"]).tolist())
        rows["texts"].extend(g2["texts"])
        done += n
    z2, z1, z0 = (np.concatenate(rows[k]) for k in ("b2", "b1", "z0"))  # [E, N, D]
    l1 = lambda a, b: np.mean(np.abs(a - b), axis=(-2, -1))  # noqa: E731  [E]
    per = {"aligned": l1(z2, z1), "copy_reset_frame": l1(z0, z1), "mean_expert_goal": l1(z1.mean(0, keepdims=True), z1)}
    out = {"provenance": prov, "env": args.env, "split": args.split, "language_split": args.language_split,
           "ckpt": args.ckpt, "seed": args.seed, "episodes": int(len(z1)),
           "expert_goals_reached": int(np.sum(rows["reached"])),
           "l1_to_expert_goal_mean": {k: float(v.mean()) for k, v in per.items()},
           "l1_to_expert_goal_per_episode": {k: [float(x) for x in v] for k, v in per.items()},
           "aligned_closer_than_copy": int(np.sum(per["aligned"] < per["copy_reset_frame"])),
           "texts": rows["texts"]}
    write_json(args.out, out)
    m = out["l1_to_expert_goal_mean"]
    print(f"[jvf] mean L1 to the expert's goal latent over {len(z1)} episodes: aligned (B2) {m['aligned']:.4f}, "
          f"reset frame {m['copy_reset_frame']:.4f}, mean expert goal {m['mean_expert_goal']:.4f}; aligned closer "
          f"than the reset frame in {out['aligned_closer_than_copy']}/{len(z1)}", flush=True)
    return 0


if __name__ == "__main__":
    import jvf

    jvf.enable_compilation_cache()
    sys.exit(main())
