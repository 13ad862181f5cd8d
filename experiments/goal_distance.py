"""How close each episode's observed latents came to its goal image's latent: the quantity B1 (cem-image) minimises
through the world model, measured on what the camera really saw.

    python -m experiments.goal_distance --ckpt checkpoints/drawer --logs /tmp/logs/cem-image /tmp/logs/select \
        --out experiments/results/goal_distance_drawer_cpu.json

Each --logs folder holds the MCAP episode logs of one planner (``experiments.closed_loop --log-dir``). Every log must
carry a goal image (``/goal/image``); a folder of another planner's logs takes the goal images of the cem-image logs of
the same episodes (matched by reset key), so that every planner is measured against the same goals. For every camera
frame the frozen encoder's latent z_t [N, D] is compared with the goal latent z_g: d_t = mean |z_t - z_g| (the
planner's L1 energy, averaged over tokens and channels). Per planner it reports d at the first frame, the minimum over
the episode and at the last frame, with success, and the mean over episodes.
"""
from __future__ import annotations

import argparse
import glob
import os
import sys

import numpy as np

from experiments.common import provenance, write_json
from jvf.logs import LogError, read_log


def _logs(folder: str) -> list:
    paths = sorted(glob.glob(os.path.join(folder, "**", "*.mcap"), recursive=True))
    if not paths:
        raise ValueError(f"no .mcap logs under {folder!r}")
    out = []
    for p in paths:
        log = read_log(p)
        if log.error is not None:
            raise ValueError(f"{p}: damaged log ({log.error})")
        out.append(log)
    return out


def distances(encode, frames: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """frames [T, h, w, 3] u8, goal [h, w, 3] u8 -> d [T]: mean |E(frame_t) - E(goal)|."""
    z = np.asarray(encode(np.concatenate([goal[None], frames], 0)), np.float64)  # [1 + T, N, D]
    return np.mean(np.abs(z[1:] - z[:1]), axis=(1, 2))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.goal_distance", description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt", required=True, help="the checkpoint whose frozen encoder made the goal latents")
    ap.add_argument("--logs", nargs="+", required=True, help="one folder of MCAP logs per planner")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    try:
        folders = {f: _logs(f) for f in args.logs}
    except (ValueError, LogError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    goals = {}  # reset key -> goal image, from every log that has one
    for logs in folders.values():
        for log in logs:
            g = log.goal_image()
            if g is not None:
                goals[tuple(log.info["reset_key"])] = g
    if not goals:
        print("error: none of the logs has a goal image (/goal/image); include a cem-image folder", file=sys.stderr)
        return 2
    for logs in folders.values():
        for log in logs:
            if tuple(log.info["reset_key"]) not in goals:
                print(f"error: {log.path}: no goal image for its reset key {list(log.info['reset_key'])}",
                      file=sys.stderr)
                return 2

    import jax.numpy as jnp

    from jvf import encoder as enc
    from jvf import pipeline

    e_params, e_cfg = pipeline.load_stage(args.ckpt, "encoder")
    frozen = enc.frozen(e_params, e_cfg)
    encode = lambda x: frozen.encode_batch(jnp.asarray(x))  # noqa: E731

    results = {}
    for folder, logs in folders.items():
        eps = []
        for log in logs:
            d = distances(encode, log.images(), goals[tuple(log.info["reset_key"])])
            eps.append({"log": os.path.basename(log.path), "planner": log.info.get("planner"),
                        "success": bool(log.success), "d_first": float(d[0]), "d_min": float(d.min()),
                        "d_last": float(d[-1]), "frames": int(len(d))})
        name = eps[0]["planner"] or folder
        results[name] = {"folder": folder, "episodes": eps,
                         **{f"mean_{k}": float(np.mean([e[k] for e in eps])) for k in ("d_first", "d_min", "d_last")},
                         "successes": int(sum(e["success"] for e in eps))}
        r = results[name]
        print(f"[jvf] {name}: {r['successes']}/{len(eps)} succeeded; mean L1 to the goal latent: first frame "
              f"{r['mean_d_first']:.4f}, minimum {r['mean_d_min']:.4f}, last frame {r['mean_d_last']:.4f}", flush=True)
    write_json(args.out, {"provenance": provenance(), "ckpt": args.ckpt, "results": results})
    return 0


if __name__ == "__main__":
    import jvf

    jvf.enable_compilation_cache()
    raise SystemExit(main())
