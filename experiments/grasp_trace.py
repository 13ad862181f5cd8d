"""Where does the scripted pick lose the block? A per-control-step trace of the nominal pick expert.

The 10 ms physics step fails the pick expert (``expert_success_10ms_cpu.md``: 2/16 against 1.000 at 5 ms) although
every episode runs its whole script. This records, for each control step of a few vmapped episodes, the expert's
phase, the target block's position and speed, the gripper opening and the block's distance from the pad midpoint, and
summarises per episode: the step the grasp closed, the step the block left the hand, the block's highest point and
how far from the grasp point it ended.

    python -m experiments.grasp_trace --timestep 0.01 --episodes 4 --out experiments/results/grasp_trace_10ms_cpu.json
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

import envs
from envs import experts, tasks
from experiments.common import provenance, write_json


def make_trace(env, steps):
    """-> jitted fn(keys [E, 2]) -> dict of [E, T] / [E, T, 3] arrays, one row per control step."""
    core, cfg = env.core, experts.NOMINAL

    def episode(key):
        k0, k1, k2 = jax.random.split(key, 3)
        s = core.reset(env.params, k0)
        ps = experts.expert_init(k1, cfg)

        def body(c, k):
            s, ps = c
            a, ps = experts.expert_act(env, s, ps, k, cfg)
            s = core.step(s, a)
            obj = core.object_state(s.pipeline_state)
            i = s.info["spec"][1]  # the instruction's block
            row = {"phase": ps["phase"], "block_pos": obj.block_pos[i], "block_speed": jnp.linalg.norm(obj.block_vel[i]),
                   "grip": obj.grip, "pad_dist": jnp.linalg.norm(obj.block_pos[i] - obj.pad_mid),
                   "held": tasks.held(obj, i), "success": s.info["success"]}
            return (s, ps), row

        _, rows = jax.lax.scan(body, (s, ps), jax.random.split(k2, steps))
        return rows

    return jax.jit(jax.vmap(episode))


def summarise(tr: dict, e: int) -> dict:
    """One episode's trace [T, ...] -> where the grasp closed, where the block left the hand, how far it flew."""
    held = tr["held"][e]  # [T] bool, tasks.held of the instruction's block
    z = tr["block_pos"][e, :, 2]
    first_held = int(np.argmax(held)) if held.any() else None
    lost = None
    if first_held is not None:
        after = np.nonzero(~held[first_held:])[0]
        lost = first_held + int(after[0]) if after.size else None
    out = {"first_held_step": first_held, "lost_step": lost, "success": bool(tr["success"][e, -1]),
           "block_z_start": round(float(z[0]), 4), "block_z_max": round(float(z.max()), 4),
           "block_z_max_step": int(z.argmax()), "block_speed_max": round(float(tr["block_speed"][e].max()), 3),
           "final_phase": int(tr["phase"][e, -1])}
    if first_held is not None:
        xy0 = tr["block_pos"][e, first_held, :2]
        out["final_xy_from_grasp_m"] = round(float(np.linalg.norm(tr["block_pos"][e, -1, :2] - xy0)), 4)
    if lost is not None:
        out["phase_when_lost"] = int(tr["phase"][e, lost])
        lo, hi = max(0, lost - 3), min(len(z), lost + 4)
        out["around_loss"] = [{"step": t, "phase": int(tr["phase"][e, t]), "block_z": round(float(z[t]), 4),
                               "block_speed": round(float(tr["block_speed"][e, t]), 3),
                               "grip": round(float(tr["grip"][e, t]), 3),
                               "pad_dist": round(float(tr["pad_dist"][e, t]), 4)} for t in range(lo, hi)]
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--timestep", type=float, default=0.005, help="physics step in s; divides the 0.1 s control period")
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--split", default="train")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    if args.episodes < 1:
        raise SystemExit("--episodes must be >= 1")
    try:
        env = envs.make("pick", split=args.split, timestep=args.timestep)
    except envs.core.EnvError as e:
        raise SystemExit(f"grasp_trace: {e}")
    t0 = time.time()
    print(f"[grasp_trace] pick at {args.timestep * 1e3:g} ms ({env.n_substeps} substeps): compiling + running "
          f"{args.episodes} episodes of {env.episode_steps} steps", flush=True)
    keys = jax.random.split(jax.random.PRNGKey(args.seed), args.episodes)
    tr = {k: np.asarray(v) for k, v in make_trace(env, env.episode_steps)(keys).items()}
    eps = [summarise(tr, e) for e in range(args.episodes)]
    for e, s in enumerate(eps):
        print(f"[grasp_trace] ep {e}: held from step {s['first_held_step']}, lost at {s['lost_step']} "
              f"(phase {s.get('phase_when_lost')}), block z max {s['block_z_max']} at step {s['block_z_max_step']}, "
              f"max speed {s['block_speed_max']} m/s, ends {s.get('final_xy_from_grasp_m')} m from the grasp point, "
              f"success {s['success']}", flush=True)
    write_json(args.out, {
        "provenance": provenance(),
        "timestep": env.timestep, "substeps_per_control_step": env.n_substeps, "split": args.split, "seed": args.seed,
        "held_definition": "envs.tasks.held: the block within 0.03 m of the pad midpoint and grip < 0.75",
        "seconds_incl_compile": round(time.time() - t0, 1), "episodes": eps,
        "trace": {k: (v.round(4) if v.dtype.kind == "f" else v).tolist() for k, v in tr.items()}})


if __name__ == "__main__":
    main()
