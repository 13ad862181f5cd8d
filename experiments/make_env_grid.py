"""docs/env_grid.png: one frame per task (rows) and split (columns) from jvf's ray-caster, after a few expert steps,
with the instruction text; plus docs/render_fidelity.json: segmentation agreement with MuJoCo's native renderer.

    .venv/bin/python -m experiments.make_env_grid --size 128
"""

from __future__ import annotations

import argparse
import os

import jax
import numpy as np

import envs
from envs import experts, language, render_check, tasks
from envs.render import RenderConfig, Renderer
from experiments.common import provenance, write_json


def instruction_text(state) -> str:
    sc, spec = state.info["scene"], np.asarray(state.info["spec"])
    task = tasks.TASK_NAMES[int(spec[0])]
    b = sc["bowl_color"][spec[2]] if task == "place" else sc["block_color"][spec[2]]
    return language.render_text(task, int(sc["block_color"][spec[1]]), int(b))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--steps", type=int, default=14)
    ap.add_argument("--out", default="docs/env_grid.png")
    args = ap.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    base = envs.make("drawer")
    r = Renderer(base, RenderConfig(args.size, args.size))
    render = jax.jit(r.render)
    act = jax.jit(lambda s, ps, k: experts.expert_act(base, s, ps, k))
    fig, axes = plt.subplots(len(envs.ENV_NAMES), len(envs.SCENE_SPLITS), figsize=(3.2 * 4, 3.5 * 4))
    for i, task in enumerate(envs.ENV_NAMES):
        for j, split in enumerate(envs.SCENE_SPLITS):
            env = envs.make(task, split=split)
            key = jax.random.PRNGKey(100 * i + j)
            s = env.reset(key)
            ps = experts.expert_init(jax.random.fold_in(key, 1))
            for t in range(args.steps):
                a, ps = act(s, ps, jax.random.fold_in(key, 10 + t))
                s = env.step(s, a)
            ax = axes[i, j]
            ax.imshow(np.asarray(render(s)))
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"{task} / {split}\n\"{instruction_text(s)}\"", fontsize=8)
            print(f"[grid] {task}/{split}", flush=True)
    fig.tight_layout()
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    fig.savefig(args.out, dpi=80)
    print(f"[grid] wrote {args.out}")
    fx = np.load(os.path.join("tests", "fixtures", "native_render.npz"), allow_pickle=False)
    agree = render_check.agreement(base, Renderer(base, RenderConfig(64, 64)), fx)
    write_json("docs/render_fidelity.json", {
        "provenance": provenance(), "metric": "per-pixel geom-segmentation agreement with MuJoCo's native "
        "renderer (same states, same geom group, 64x64, camera 'front')",
        "states": len(agree), "mean": float(agree.mean()), "min": float(agree.min()),
        "per_state": dict(zip(fx["labels"].tolist(), agree.round(5).tolist()))})


if __name__ == "__main__":
    main()
