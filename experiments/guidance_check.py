"""Guidance check: what gradient guidance (Ours-B) does to the candidates that sample-then-select (Ours-A) sees.

    python -m experiments.guidance_check --ckpt checkpoints/drawer --data data/drawer_cpu --alphas 0,0.0005,0.002 \
        --out experiments/results/guidance_check_drawer_cpu.json

On held-out states of the checkpoint's dataset (frames encoded by its frozen encoder, the episode's own instruction)
both planners run with the same key, so with alpha = 0 guided proposes exactly select's K prior samples (the JSON
records that the chunks match). For each alpha it reports, against select at the same state:

  * the best predicted score among the K candidates (``jvf.value.score`` of the imagined terminal latent), and the
    gain over select's best;
  * how far the chosen chunk moves: the mean |delta| of its actions, xyz and gripper, in raw units.

A large predicted gain with no matching gain in closed-loop success (``experiments.closed_loop``) is the world model
and value being exploited: guidance climbs the score off the prior's data, where neither model was trained.
Writes the JSON and a markdown table beside it.
"""
from __future__ import annotations

import argparse
import sys

import jax
import jax.numpy as jnp
import numpy as np

from experiments.common import provenance, write_json
from jvf import evaluate, pipeline


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ap = argparse.ArgumentParser(prog="python -m experiments.guidance_check", description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt", required=True)
    ap.add_argument("--data", required=True, help="the dataset the checkpoint was trained on (held-out states)")
    ap.add_argument("--alphas", default="0,0.0005,0.002", help="guidance alphas (raw action units)")
    ap.add_argument("--K", type=int, default=16)
    ap.add_argument("--states", type=int, default=16, help="held-out states, spread over the episodes' steps")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--text-table", default=None)
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    import jvf
    from jvf import data as data_mod
    from jvf import mpc, planners
    from jvf.language import embedder
    from jvf.planners import guided, select

    jvf.enable_compilation_cache()
    try:
        alphas = [float(a) for a in args.alphas.split(",") if a]
        ds = data_mod.Dataset(args.data)
        agent = mpc.load_agent(args.ckpt, "select", K=args.K)
    except (ValueError, mpc.AgentError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    man = pipeline._read_manifest(pipeline.Path(args.ckpt))
    frac = float(man.get("configs", {}).get("fields", {}).get("heldout_fraction", 0.1))
    _, held_eps = pipeline.split_episodes(len(ds), frac)
    held = pipeline.load_device_data(ds, held_eps, embedder(args.text_table))
    enc_params, ecfg = pipeline.load_stage(args.ckpt, "encoder")
    H = agent.planner_cfg.H
    rng = np.random.default_rng(args.seed)
    valid = np.asarray(held["valid"])
    ep = rng.integers(0, len(valid), args.states)
    t = np.array([rng.integers(0, max(1, v - 1)) for v in valid[ep]])  # [S] steps with an action after them
    z = jnp.asarray(evaluate._encode_all(enc_params, ecfg, np.asarray(held["images"])[ep, t]))  # [S, N, D]
    s = jnp.asarray(np.asarray(held["states"])[ep, t])  # [S, 7]
    c = jnp.asarray(np.asarray(held["text"])[ep, np.asarray(held["instruction"])[ep]])  # [S, 384]
    keys = jax.random.split(jax.random.key(args.seed), args.states)
    sel_cfg = planners.SelectConfig(K=args.K, H=H)
    print(f"[jvf] select at {args.states} held-out states (compiling)", flush=True)
    run_sel = jax.jit(jax.vmap(lambda zz, ss, cc, kk: select.plan(sel_cfg, agent.models, {}, {"z": zz, "s": ss},
                                                                 cc, kk)))
    ch_s, _, info_s = run_sel(z, s, c, keys)
    best_s = np.asarray(info_s["scores"]).max(-1)  # [S]
    rows = []
    for a in alphas:
        g_cfg = planners.GuidedConfig(K=args.K, H=H, alpha_schedule=a)
        print(f"[jvf] guided alpha={a} (compiling)", flush=True)
        run_g = jax.jit(jax.vmap(lambda zz, ss, cc, kk: guided.plan(g_cfg, agent.models, {}, {"z": zz, "s": ss},
                                                                   cc, kk)))
        ch_g, _, info_g = run_g(z, s, c, keys)
        best_g = np.asarray(info_g["scores"]).max(-1)
        d = np.abs(np.asarray(ch_g) - np.asarray(ch_s))  # [S, H, 7]
        rows.append({"alpha": a, "best_score_mean": float(best_g.mean()), "select_best_score_mean": float(best_s.mean()),
                     "gain_mean": float((best_g - best_s).mean()), "gain_median": float(np.median(best_g - best_s)),
                     "chunk_delta_xyz_mean": float(d[..., :3].mean()), "chunk_delta_rot_mean": float(d[..., 3:6].mean()),
                     "chunk_delta_gripper_mean": float(d[..., 6].mean()),
                     "chunks_equal_select": bool(np.array_equal(np.asarray(ch_g), np.asarray(ch_s)))})
        print(f"[jvf]   {rows[-1]}", flush=True)
    res = {"provenance": dict(provenance(), command="python -m experiments.guidance_check " + " ".join(argv)),
           "ckpt": args.ckpt, "data": args.data, "K": args.K, "H": H, "states": args.states,
           "heldout_episodes": int(len(held_eps)), "rows": rows}
    write_json(args.out, res)
    lines = [f"# Guidance check on `{args.ckpt}` ({args.states} held-out states of `{args.data}`, K={args.K}, H={H})",
             "", f"`{res['provenance']['command']}`", "", f"Git revision {res['provenance']['git_revision']}; "
             f"{res['provenance']['device']} ({res['provenance']['backend']}).", "",
             "| alpha | best predicted score, guided | best predicted score, select | mean gain | "
             "chosen chunk mean abs change, xyz / rot / gripper | chunks equal select's |", "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['alpha']:g} | {r['best_score_mean']:.2f} | {r['select_best_score_mean']:.2f} | "
                     f"{r['gain_mean']:.2f} | {r['chunk_delta_xyz_mean']:.4f} / {r['chunk_delta_rot_mean']:.4f} / "
                     f"{r['chunk_delta_gripper_mean']:.3f} | {r['chunks_equal_select']} |")
    md = args.out[:-5] + ".md" if args.out.endswith(".json") else args.out + ".md"
    with open(md, "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
