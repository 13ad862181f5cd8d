"""Env throughput: control steps per second, state-only and with 64x64 rendering, at several batch sizes.

    python -m experiments.bench_env --batches 1024,4096 --out experiments/results/bench_env.json
    python -m experiments.bench_env --batches 1,16 --steps 5 --out experiments/results/bench_env_cpu.json   # CPU

Each measurement runs a jitted lax.scan of ``steps`` control steps (random actions within bounds) over a vmapped
batch, after one warm-up call that compiles it. A control step is 0.1 s of simulated time (20 physics substeps of
5 ms by default; --timestep changes the physics step).
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp

import envs
from envs.render import RenderConfig, Renderer
from experiments.common import provenance, write_json


def bench(env, renderer, batch: int, steps: int, render: bool, render_chunk: int):
    high = jnp.asarray(envs.ACTION_HIGH)

    def run(states, key):
        def body(s, k):
            a = jax.random.uniform(k, (batch, 7), minval=-1.0, maxval=1.0) * high * 0.5
            s = jax.vmap(env.step)(s, a)
            if render:
                frames = jax.lax.map(renderer.render, s, batch_size=min(render_chunk, batch))
                return s, frames[:, 0, 0, 0].astype(jnp.int32).sum()  # keep the frames live, return a scalar
            return s, jnp.int32(0)

        return jax.lax.scan(body, states, jax.random.split(key, steps))

    reset = jax.jit(jax.vmap(env.reset))
    fn = jax.jit(run)
    states = reset(jax.random.split(jax.random.PRNGKey(0), batch))
    jax.block_until_ready(states.obs)
    t0 = time.time()
    out = fn(states, jax.random.PRNGKey(1))
    jax.block_until_ready(out)
    compile_s = time.time() - t0
    t0 = time.time()
    out = fn(out[0], jax.random.PRNGKey(2))
    jax.block_until_ready(out)
    dt = time.time() - t0
    return {"batch": batch, "steps": steps, "render": render, "seconds": round(dt, 4),
            "control_steps_per_s": round(batch * steps / dt, 1),
            "physics_steps_per_s": round(batch * steps * env.n_substeps / dt, 1),
            "first_call_seconds_incl_compile": round(compile_s, 2),
            "diverged": int(jnp.sum(out[0].info["diverged"]))}


def bench_render(renderer, env, batch: int, reps: int, render_chunk: int):
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), batch))
    fn = jax.jit(lambda s: jax.lax.map(renderer.render, s, batch_size=min(render_chunk, batch)))
    t0 = time.time()
    jax.block_until_ready(fn(states))
    compile_s = time.time() - t0
    t0 = time.time()
    for _ in range(reps):
        out = fn(states)
    jax.block_until_ready(out)
    dt = time.time() - t0
    return {"batch": batch, "frames_per_s": round(batch * reps / dt, 1), "reps": reps,
            "first_call_seconds_incl_compile": round(compile_s, 2)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--batches", default=None, help="default: 1024,4096 on GPU, 1,16 on CPU")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--render-chunk", type=int, default=1024)
    ap.add_argument("--modes", default="state,render,render_only",
                    help="comma list of what to time: state (state only), render (step and render), render_only")
    ap.add_argument("--timestep", type=float, default=None,
                    help="physics step in s (default: the env's 0.005); it must divide the 0.1 s control period")
    ap.add_argument("--out", default=None, help="default: experiments/results/bench_env_<backend>.json")
    args = ap.parse_args(argv)
    modes = [m for m in args.modes.split(",") if m]
    if not modes or set(modes) - {"state", "render", "render_only"}:
        ap.error(f"--modes takes state, render and render_only, got {args.modes!r}")
    backend = jax.default_backend()
    if args.batches is None:
        args.batches = "1,16" if backend == "cpu" else "1024,4096"
    if args.out is None:
        args.out = f"experiments/results/bench_env_{backend}.json"
    env = envs.make("pick", **({} if args.timestep is None else {"timestep": args.timestep}))
    renderer = Renderer(env, RenderConfig(args.size, args.size))
    rows = []
    for b in (int(x) for x in args.batches.split(",")):
        for render in [r for r, mode in ((False, "state"), (True, "render")) if mode in modes]:
            print(f"[bench_env] B={b} render={render}: compiling and timing {args.steps} steps", flush=True)
            r = bench(env, renderer, b, args.steps, render, args.render_chunk)
            print(f"[bench_env]   {r['control_steps_per_s']:.0f} control steps/s (compile+first "
                  f"{r['first_call_seconds_incl_compile']} s)", flush=True)
            rows.append(r)
        if "render_only" in modes:
            r = bench_render(renderer, env, b, 5, args.render_chunk)
            print(f"[bench_env] B={b} render only: {r['frames_per_s']:.0f} frames/s", flush=True)
            rows.append(dict(r, kind="render_only"))
        # after every batch size: a run stopped by its time limit keeps the batch sizes it finished
        write_json(args.out, {"provenance": provenance(), "image_size": args.size,
                              "timestep": env.timestep,
                              "substeps_per_control_step": env.n_substeps, "results": rows})


if __name__ == "__main__":
    main()
