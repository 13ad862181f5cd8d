"""Benchmarks of the models and planners (not tests): world-model training throughput and MFU, rollout latency,
prior sampling latency, and per-step planning latency of every planner.

    python -m experiments.bench_models --what wm,prior,plan [--ckpt checkpoints/drawer] [--out FILE]
    python -m experiments.bench_models --what value_grid --config small    # the value's states x instructions loss

Timings are medians of ``--iters`` calls after one warm-up call (compilation excluded and reported separately),
with ``block_until_ready``. FLOPs come from XLA's cost analysis of the compiled program (the work XLA will actually
do, not a formula). MFU = FLOPs per step / step time / the card's dense bf16 peak (NVIDIA datasheets: H100 SXM and
H200 989 TFLOP/s); on CPU no MFU is reported. Without --ckpt the models are randomly initialised at the default
config's sizes (timing does not depend on the weights).
"""
from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments.common import provenance, write_json
from jvf import encoder as enc
from jvf import flow as flow_mod
from jvf import nn
from jvf import pipeline, planners, train
from jvf import value as value_mod
from jvf import world_model as wm

PEAK_BF16 = {"H100": 989e12, "H200": 989e12, "A100": 312e12}


def _peak() -> float | None:
    kind = getattr(jax.devices()[0], "device_kind", "")
    for k, v in PEAK_BF16.items():
        if k in kind:
            return v
    return None


def _time(fn, *args, iters: int = 10):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    compile_s = time.perf_counter() - t0
    ts = []
    for _ in range(iters):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)), compile_s


def _flops(jitted, *args) -> float | None:
    try:
        ca = jitted.lower(*args).compile().cost_analysis()
        ca = ca[0] if isinstance(ca, (list, tuple)) else ca
        return float(ca.get("flops")) if ca and ca.get("flops") else None
    except Exception:  # cost analysis is best-effort across backends
        return None


def _models(cfg: pipeline.PipelineConfig, ckpt: str | None):
    if ckpt:
        return {s: pipeline.load_stage(ckpt, s)[0] for s in pipeline.STAGES}
    k = jax.random.key(0)
    return {"encoder": enc.init(k, cfg.encoder), "world_model": wm.init(k, cfg.wm),
            "prior": flow_mod.init(k, cfg.flow), "value": value_mod.init(k, cfg.value)}


def wm_train_model_flops(wcfg: wm.WorldModelConfig, T: int, B: int) -> float:
    """Model FLOPs of one world-model train step on B windows of T steps (forward + backward = 3 x forward; matmuls
    only, a multiply-add counted as 2): teacher forcing over T * L tokens with full L x L attention (the mask is dense,
    as the einsum computes it), plus the rollout loss's k = min(rollout_steps, T) cached steps of L tokens against a
    cache of k * L slots. L = tokens per step. The analytic count of the PaLM-style MFU: unlike XLA's cost analysis it
    does not depend on how the backend counts loops (a lax.scan body counts once there) or library calls."""
    d, L, r = wcfg.width, wcfg.tokens_per_step, wcfg.mlp_ratio
    N, D = wcfg.num_patches, wcfg.embed_dim
    dense_per_token = 2 * d * d * (4 + 2 * r)  # q, k, v, o and the two MLP layers, per block
    io_per_step = 2 * N * (D * d + d * D) + 2 * (wcfg.state_dim + wcfg.action_dim) * d  # patch embed + head; s/a
    tokens_tf = T * L
    tf = wcfg.depth * (tokens_tf * dense_per_token + 2 * 2 * tokens_tf * tokens_tf * d) + T * io_per_step
    k = min(wcfg.rollout_steps, T)
    S = k * L
    roll = k * (wcfg.depth * (L * dense_per_token + 2 * 2 * L * S * d) + io_per_step)
    fwd = tf + roll  # both terms run whatever the loss switches (the loss reports both)
    return float(3 * B * fwd)


def _bench_train_step(wcfg: wm.WorldModelConfig, opt, T: int, B: int, iters: int) -> dict:
    """Time one jitted world-model train step on a random batch [B, T(+1), ...]; FLOPs both from XLA's cost analysis
    (flops_per_step, mfu) and from the analytic count wm_train_model_flops (model_flops_per_step, mfu_model)."""
    dtype = train.default_compute_dtype()
    rng = np.random.default_rng(0)
    batch = {"z": jnp.asarray(rng.standard_normal((B, T + 1, wcfg.num_patches, wcfg.embed_dim)), jnp.float32),
             "s": jnp.asarray(rng.standard_normal((B, T + 1, 7)), jnp.float32),
             "a": jnp.asarray(rng.standard_normal((B, T, 7)), jnp.float32)}
    step = train.world_model_train_step(wcfg, opt, jnp.dtype(dtype).name)
    state = train.init_world_model_state_jit(jax.random.key(1), wcfg, opt)
    flops = _flops(step, state, batch)
    t0 = time.perf_counter()
    state, m = step(state, batch)
    jax.block_until_ready(m)
    compile_s = time.perf_counter() - t0
    ts = []
    for _ in range(iters):
        t0 = time.perf_counter()
        state, m = step(state, batch)
        jax.block_until_ready(m)
        ts.append(time.perf_counter() - t0)
    dt = float(np.median(ts))
    peak = _peak()
    model_flops = wm_train_model_flops(wcfg, T, B)
    return {"step_ms": 1e3 * dt, "tokens_per_s": B * T * wcfg.tokens_per_step / dt, "flops_per_step": flops,
            "achieved_tflops": flops / dt / 1e12 if flops else None,
            "mfu": flops / dt / peak if (flops and peak) else None,  # from XLA's cost analysis
            "model_flops_per_step": model_flops, "mfu_model": model_flops / dt / peak if peak else None,
            "compile_s": compile_s, "compute_dtype": jnp.dtype(dtype).name}


def bench_wm(cfg, params, *, batches=(64, 256), iters=10) -> dict:
    out = {"config": {"width": cfg.wm.width, "depth": cfg.wm.depth, "tokens_per_step": cfg.wm.tokens_per_step,
                      "window": cfg.window}}
    opt = cfg.wm_train.optim()
    for B in batches:
        out[f"train_B{B}"] = _bench_train_step(cfg.wm, opt, cfg.window, B, iters)
    z0 = jnp.zeros((cfg.wm.num_patches, cfg.wm.embed_dim), jnp.float32)
    s0 = jnp.zeros((7,), jnp.float32)
    for K in (64, 256):
        u = jnp.zeros((K, cfg.flow.H, 7), jnp.float32)
        roll = jax.jit(jax.vmap(lambda uu, p: wm.rollout(p, cfg.wm, z0, s0, uu), in_axes=(0, None)))
        for name, p in (("f32", params), ("bf16", train.cast_floating(params, jnp.bfloat16))):
            dt, c = _time(roll, u, p, iters=iters)
            out[f"rollout_K{K}_H{cfg.flow.H}_{name}"] = {"ms": 1e3 * dt, "compile_s": c}
    return out


def bench_wm_scale(cfg, *, widths=(192, 512, 1024), B: int = 256, iters: int = 5, attention=("einsum",),
                   on_result=None) -> dict:
    """MFU of the same train step at wider predictors (depth 12 above the default width, heads of 64): how far the
    default model's low MFU is its size rather than the implementation. Random weights, the default token layout.
    One arm per attention kernel in ``attention`` (nn.ATTENTION_IMPLS; "einsum", the default, keeps the old names)."""
    out = {}
    opt = cfg.wm_train.optim()
    for w in widths:
        wide = cfg.wm if w == cfg.wm.width else dataclasses.replace(cfg.wm, width=w, depth=12, heads=w // 64)
        for impl in attention:
            wcfg = dataclasses.replace(wide, attention_impl=impl)
            name = f"width{w}_depth{wcfg.depth}_B{B}" + ("" if impl == "einsum" else f"_{impl}")
            try:
                out[name] = _bench_train_step(wcfg, opt, cfg.window, B, iters)
            except Exception as e:  # noqa: BLE001 - one arm's failure is its result, the others still run
                # out of device memory at the largest width, a kernel this backend lacks (cudnn on CPU), or a JAX
                # batching rule that rejects it (cudnn under vmap, jax 0.11.2: a TypeError)
                out[name] = {"error": str(e).splitlines()[0][:300]}
            out[name]["attention_impl"] = impl
            print(f"[jvf] bench: wm {name}: {out[name]}", flush=True)
            if on_result is not None:
                on_result(out)
    return out


def bench_prior(cfg, params, *, iters=10) -> dict:
    out = {}
    z = jnp.zeros((cfg.flow.z_tokens, cfg.flow.z_dim), jnp.float32)
    s = jnp.zeros((7,), jnp.float32)
    for n in (1, 2, 5, 10, 20):
        f = jax.jit(lambda key, p, n=n: jax.vmap(lambda k: flow_mod.sample(p, cfg.flow, k, z, s, n))(
            jax.random.split(key, 64)))
        dt, c = _time(f, jax.random.key(0), params, iters=iters)
        out[f"sample_K64_H{cfg.flow.H}_steps{n}"] = {"ms": 1e3 * dt, "compile_s": c}
    return out


def bench_plan(cfg, models_params, *, Ks=(16, 64, 256), iters=5, on_result=None) -> dict:
    """Per-step planning latency of each planner and K; a setting that fails (out of memory) is recorded as an
    error and the rest still run. on_result(partial) is called after each setting, so a killed run keeps them."""
    from jvf import mpc

    out = {}
    ep = models_params["encoder"]
    models = planners.from_jvf(models_params["world_model"], cfg.wm, models_params["value"], cfg.value,
                               models_params["prior"], cfg.flow)
    frozen = enc.frozen(ep, cfg.encoder)
    c = jnp.asarray(np.random.default_rng(0).standard_normal(384), jnp.float32)
    c = c / jnp.linalg.norm(c)
    frame = jnp.zeros((cfg.encoder.image_size, cfg.encoder.image_size, 3), jnp.uint8)
    s = jnp.zeros((7,), jnp.float32)
    # guided above K=64 runs in groups of 64 candidates (GuidedConfig.candidate_batch): one vmap of K=256 at the
    # default config asks for 63 GiB on an H100
    settings = [(p, K, {"candidate_batch": 64} if (p == "guided" and K > 64) else {})
                for p in ("select", "guided", "cem") for K in Ks]
    settings.append(("cem", 800, {"iterations": 10}))  # V-JEPA 2-AC's CEM: 800 samples x 10 iterations
    for planner, K, kw in settings:
        pcfg = mpc.planner_config(planner, cfg.flow.H, K=K, **kw)
        plan_fn = planners.make_planner(pcfg)
        pstate = planners.init_state(pcfg)

        @jax.jit
        def step(models, frozen, frame, s, c, key, pstate=pstate, plan_fn=plan_fn):
            z = frozen.encode(frame)  # encode + propose + rollout + score, the whole per-step planning work
            chunk, _, info = plan_fn(models, pstate, {"z": z, "s": s}, c, key)
            return chunk, info["chosen_score"]

        name = f"{planner}_K{K}" + ("_it10" if planner == "cem" else "") + (
            f"_batch{kw['candidate_batch']}" if "candidate_batch" in kw else "")
        try:
            dt, comp = _time(step, models, frozen, frame, s, c, jax.random.key(0), iters=iters)
        except jax.errors.JaxRuntimeError as e:  # e.g. guided K=256 at the default config: out of device memory
            out[name] = {"error": str(e).splitlines()[0][:300], "H": cfg.flow.H}
            print(f"[jvf] bench: {name} failed: {out[name]['error']}", flush=True)
        else:
            out[name] = {"ms_per_step": 1e3 * dt, "compile_s": comp, "H": cfg.flow.H}
        if on_result is not None:
            on_result(out)
    return out


def bench_value_grid(cfg, *, B: int = 64, J: int = 16, iters: int = 10) -> dict:
    """The value's loss over B states x J instructions (success BCE on every pair plus the listwise loss), its
    gradient timed and its FLOPs counted: ``separate`` is the BCE on B * J repeated (state, text) pairs plus a
    listwise pass (how the losses were first written), ``bce_repeated`` that BCE alone, ``shared`` both losses from
    ``value.instruction_grid_losses`` (one pass of logits). Fresh-init value of ``cfg.value`` (timing does not depend
    on the weights); the batch is an argument of the jitted gradient, not a constant of it."""
    vcfg = cfg.value
    params = value_mod.init(jax.random.key(0), vcfg)
    rng = np.random.default_rng(0)
    batch = {"z": jnp.asarray(rng.standard_normal((B, vcfg.num_tokens, vcfg.token_dim)), jnp.float32),  # [B, N, D]
             "c": jnp.asarray(rng.standard_normal((B, J, vcfg.text_dim)), jnp.float32),  # [B, J, text_dim]
             "y": jnp.asarray(rng.integers(0, 2, (B, J)), jnp.float32)}  # [B, J]

    def bce_repeated(p, b):
        flat = {"z": jnp.repeat(b["z"], J, 0), "c": b["c"].reshape(B * J, -1), "y": b["y"].reshape(-1)}
        return value_mod.bce_loss(p, vcfg, flat)

    def separate(p, b):
        return bce_repeated(p, b) + value_mod.v_listwise_loss(p, vcfg, b)

    def shared(p, b):
        bce, lw = value_mod.instruction_grid_losses(p, vcfg, b)
        return bce + lw

    out = {"states": B, "instructions": J, "value_width": vcfg.width, "tokens": [vcfg.num_tokens, vcfg.token_dim]}
    for name, f in (("separate", separate), ("bce_repeated", bce_repeated), ("shared", shared)):
        g = jax.jit(jax.value_and_grad(f))
        dt, comp = _time(g, params, batch, iters=iters)
        out[name] = {"ms": 1e3 * dt, "compile_s": comp, "flops": _flops(g, params, batch),
                     "loss": float(g(params, batch)[0])}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.bench_models", description=__doc__.split("\n")[0])
    ap.add_argument("--what", default="wm,prior,plan", help="any of wm, wm_scale, prior, plan, value_grid")
    ap.add_argument("--config", default="default")
    ap.add_argument("--ckpt", default=None, help="trained models to time (value_grid ignores it: fresh init)")
    ap.add_argument("--Ks", default="16,64,256")
    ap.add_argument("--iters", type=int, default=10)
    ap.add_argument("--scale-widths", default="192,512,1024", help="wm_scale: predictor widths to time")
    ap.add_argument("--scale-batch", type=int, default=256, help="wm_scale: windows per train step")
    ap.add_argument("--scale-attention", default="einsum",
                    help="wm_scale: comma list of attention kernels to time, of " + ", ".join(nn.ATTENTION_IMPLS))
    ap.add_argument("--out", default=None, help="default: experiments/results/bench_models_<backend>.json")
    args = ap.parse_args(argv)
    what = args.what.split(",")
    bad = sorted(set(args.scale_attention.split(",")) - set(nn.ATTENTION_IMPLS))
    if bad:
        ap.error(f"unknown --scale-attention {', '.join(bad)}; choose from {', '.join(nn.ATTENTION_IMPLS)}")
    unknown = sorted(set(what) - {"wm", "wm_scale", "prior", "plan", "value_grid"})
    if unknown:
        ap.error(f"unknown --what {', '.join(unknown)}; choose from wm, wm_scale, prior, plan, value_grid")
    cfg = pipeline.get_config(args.config)
    params = None if what == ["value_grid"] else _models(cfg, args.ckpt)
    res: dict = {"provenance": provenance(), "config": args.config, "ckpt": args.ckpt}
    out = args.out or f"experiments/results/bench_models_{jax.default_backend()}.json"
    if "wm" in what:
        print("[jvf] bench: world model (training step, rollout)", flush=True)
        res["world_model"] = bench_wm(cfg, params["world_model"], iters=args.iters)
        write_json(out, res)  # after every section: a run killed by its time limit keeps what it measured
    if "wm_scale" in what:
        print("[jvf] bench: world-model train step at wider predictors (MFU against size)", flush=True)
        res["world_model_scale"] = bench_wm_scale(cfg, widths=tuple(int(w) for w in args.scale_widths.split(",")),
                                                  B=args.scale_batch, iters=args.iters,
                                                  attention=tuple(args.scale_attention.split(",")),
                                                  on_result=lambda r: write_json(out, {**res, "world_model_scale": r}))
        write_json(out, res)
    if "prior" in what:
        print("[jvf] bench: flow prior sampling", flush=True)
        res["prior"] = bench_prior(cfg, params["prior"], iters=args.iters)
        write_json(out, res)
    if "value_grid" in what:
        print("[jvf] bench: value loss over states x instructions (separate vs shared logits)", flush=True)
        res["value_grid"] = bench_value_grid(cfg, iters=args.iters)
        write_json(out, res)
    if "plan" in what:
        print("[jvf] bench: planners (per-step latency)", flush=True)
        res["plan"] = bench_plan(cfg, params, Ks=tuple(int(k) for k in args.Ks.split(",")),
                                 iters=max(3, args.iters // 2), on_result=lambda r: write_json(out, {**res, "plan": r}))
    write_json(out, res)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
