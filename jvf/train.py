"""Generic training helpers (optax AdamW, jitted train step, exact save/resume) and the world-model training loop.

- ``make_optimizer(cfg)``: global-norm clipping, then AdamW on a schedule of linear warmup -> constant -> cosine or
  linear decay (``optax.join_schedules``).
- ``TrainState``: a pytree (params, opt_state, step, key). ``key`` is the run's base key; the step's key is
  ``fold_in(key, step)``, so nothing is ever reused and a resumed run draws the same keys.
- ``make_train_step(loss_fn, optimizer, compute_dtype=...)``: one jitted step that donates the state. Params stay f32;
  inside the loss they (and floating batch leaves) are cast to the compute dtype -- bf16 on GPU, f32 on CPU by
  default -- so gradients and optimizer maths are f32.
- ``save_state`` / ``load_state``: the whole TrainState through ``jvf.checkpoint``; resuming continues bit-identically.
- ``train_world_model``: plain Python loop over an iterator of batches with tqdm, metrics JSON, loss plot PNG and
  periodic checkpoints.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
from typing import Any, Callable, Iterable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jvf import checkpoint
from jvf import world_model as wm

Array = jax.Array


# --------------------------------------------------------------------------------------------------------------------
# Optimiser
# --------------------------------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class OptimConfig:
    lr: float = 3e-4
    weight_decay: float = 0.04
    b1: float = 0.9
    b2: float = 0.999
    eps: float = 1e-8
    warmup_steps: int = 100
    constant_steps: int = 0
    decay_steps: int = 1000
    decay: str = "cosine"  # "cosine" | "linear"
    final_lr_scale: float = 0.1  # lr at the end of the decay, as a fraction of lr
    clip_norm: float = 1.0  # global-norm clip; <= 0 disables

    def __post_init__(self):
        if self.decay not in ("cosine", "linear"):
            raise ValueError(f"decay must be 'cosine' or 'linear', got {self.decay!r}")


def make_schedule(cfg: OptimConfig) -> optax.Schedule:
    """step -> lr: 0 -> lr over warmup_steps, lr for constant_steps, then decay to lr * final_lr_scale."""
    warm = optax.linear_schedule(0.0, cfg.lr, max(cfg.warmup_steps, 1))
    const = optax.constant_schedule(cfg.lr)
    end = cfg.lr * cfg.final_lr_scale
    if cfg.decay == "cosine":
        dec = optax.cosine_decay_schedule(cfg.lr, max(cfg.decay_steps, 1), alpha=cfg.final_lr_scale)
    else:
        dec = optax.linear_schedule(cfg.lr, end, max(cfg.decay_steps, 1))
    return optax.join_schedules([warm, const, dec], [cfg.warmup_steps, cfg.warmup_steps + cfg.constant_steps])


def make_optimizer(cfg: OptimConfig) -> optax.GradientTransformation:
    adamw = optax.adamw(make_schedule(cfg), b1=cfg.b1, b2=cfg.b2, eps=cfg.eps, weight_decay=cfg.weight_decay)
    if cfg.clip_norm > 0:
        return optax.chain(optax.clip_by_global_norm(cfg.clip_norm), adamw)
    return adamw


# --------------------------------------------------------------------------------------------------------------------
# Train state and step
# --------------------------------------------------------------------------------------------------------------------
class TrainState(NamedTuple):
    params: Any  # f32 param pytree
    opt_state: Any
    step: Array  # [] int32
    key: Array  # [] typed PRNG key: the run's base key; the step key is fold_in(key, step)


def init_train_state(key: Array, params, optimizer: optax.GradientTransformation) -> TrainState:
    return TrainState(params=params, opt_state=optimizer.init(params), step=jnp.zeros((), jnp.int32), key=key)


def default_compute_dtype():
    """bf16 on GPU, f32 elsewhere."""
    return jnp.bfloat16 if jax.default_backend() == "gpu" else jnp.float32


def cast_floating(tree, dtype):
    """Cast the floating-point leaves of a pytree to dtype (integer/bool/key leaves untouched)."""

    def cast(x):
        if hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jnp.floating):
            return x.astype(dtype)
        return x

    return jax.tree_util.tree_map(cast, tree)


def _global_norm(tree) -> Array:
    return jnp.sqrt(sum(jnp.sum(jnp.square(x.astype(jnp.float32))) for x in jax.tree_util.tree_leaves(tree)))


def make_train_step(loss_fn: Callable[[Any, Any, Array], tuple[Array, dict]], optimizer: optax.GradientTransformation,
                    *, compute_dtype=None, schedule: optax.Schedule | None = None):
    """Build ``step(state, batch) -> (state, metrics)``, jitted, donating ``state``.

    loss_fn(params, batch, key) -> (scalar, metrics dict of scalars); it receives params and floating batch leaves
    in the compute dtype and a fresh per-step key fold_in(state.key, state.step).
    """
    dtype = default_compute_dtype() if compute_dtype is None else compute_dtype

    def step(state: TrainState, batch):
        key = jax.random.fold_in(state.key, state.step)

        def objective(params):
            value, metrics = loss_fn(cast_floating(params, dtype), cast_floating(batch, dtype), key)
            return value.astype(jnp.float32), metrics

        (value, metrics), grads = jax.value_and_grad(objective, has_aux=True)(state.params)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        metrics = {k: jnp.asarray(v, jnp.float32) for k, v in metrics.items()}
        metrics["loss"] = value
        metrics["grad_norm"] = _global_norm(grads)
        if schedule is not None:
            metrics["lr"] = jnp.asarray(schedule(state.step), jnp.float32)
        return TrainState(params, opt_state, state.step + 1, state.key), metrics

    return jax.jit(step, donate_argnums=(0,))


# --------------------------------------------------------------------------------------------------------------------
# Save / resume the full state
# --------------------------------------------------------------------------------------------------------------------
def save_state(ckpt_dir: str, state: TrainState, cfg, *, metrics: dict | None = None, extra: dict | None = None) -> str:
    """Checkpoint params, optimizer state, step and key (as raw key data) under ckpt_dir/step_XXXXXX."""
    step = int(jax.device_get(state.step))
    key_info = {
        "rng_key_data": np.asarray(jax.device_get(jax.random.key_data(state.key))).tolist(),
        "rng_impl": str(jax.random.key_impl(state.key)),
    }
    return checkpoint.save(ckpt_dir, step, state.params, cfg, opt_state=state.opt_state,
                           extra={**(extra or {}), **key_info}, metrics=metrics)


def load_state(ckpt_dir: str, like: TrainState, *, cfg_cls, expected_cfg=None, step: int | None = None):
    """Load a TrainState shaped like ``like`` (e.g. a freshly initialised state) -> (state, cfg, meta)."""
    params, cfg, meta = checkpoint.load(ckpt_dir, cfg_cls=cfg_cls, expected_cfg=expected_cfg, step=step,
                                        like=like.params)
    opt_state = checkpoint.load_opt_state(ckpt_dir, like.opt_state, step=meta["step"])
    extra = meta["extra"]
    if "rng_key_data" not in extra:
        raise checkpoint.CheckpointError(f"{meta['_dir']}: field 'rng_key_data' missing from meta extra")
    key_data = np.asarray(extra["rng_key_data"], np.uint32)
    want = jax.random.key_data(like.key).shape
    if key_data.shape != want:
        raise checkpoint.CheckpointError(f"rng_key_data has shape {key_data.shape}, expected {want}")
    impl = extra.get("rng_impl")
    key = jax.random.wrap_key_data(jnp.asarray(key_data), impl=impl) if impl else jax.random.wrap_key_data(key_data)
    to_dev = functools.partial(jax.tree_util.tree_map, jnp.asarray)
    state = TrainState(params=to_dev(params), opt_state=to_dev(opt_state),
                       step=jnp.asarray(meta["step"], jnp.int32), key=key)
    return state, cfg, meta


# --------------------------------------------------------------------------------------------------------------------
# World-model training loop
# --------------------------------------------------------------------------------------------------------------------
@functools.lru_cache(maxsize=None)
def world_model_train_step(wm_cfg: wm.WorldModelConfig, opt_cfg: OptimConfig, compute_dtype_name: str = "float32"):
    """The jitted world-model step for these configs (cached, so repeated runs compile once per shape)."""

    def loss_fn(params, batch, key):
        del key  # the world-model loss is deterministic
        return wm.loss(params, wm_cfg, batch)

    return make_train_step(loss_fn, make_optimizer(opt_cfg), compute_dtype=jnp.dtype(compute_dtype_name),
                           schedule=make_schedule(opt_cfg))


def init_world_model_state(key: Array, wm_cfg: wm.WorldModelConfig, opt_cfg: OptimConfig) -> TrainState:
    k_params, k_run = jax.random.split(key)
    return init_train_state(k_run, wm.init(k_params, wm_cfg), make_optimizer(opt_cfg))


init_world_model_state_jit = jax.jit(init_world_model_state, static_argnums=(1, 2))  # one compile per config


NOT_LOSSES = ("step", "lr", "grad_norm", "seconds", "pos_rate", "tau_mean", "mask_frac", "target_sq", "valid_pairs",
              "v_target_mean", "cql_gap")


def save_loss_plot(history: list[dict], path: str, keys=None, title: str | None = None):
    """Write a PNG of the logged losses against step (matplotlib, Agg backend), atomically.

    keys: the metrics to plot (default: every logged metric except ``NOT_LOSSES`` and the target-std monitors).
    The y axis is logarithmic when every plotted value is positive."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if keys is None:
        keys = [k for k in (history[0] if history else {}) if k not in NOT_LOSSES and not k.startswith("target_std")]
    fig, ax = plt.subplots(figsize=(6, 4))
    steps = [h["step"] for h in history]
    values = []
    for k in keys:
        if history and k in history[0]:
            ys = [h[k] for h in history]
            values += ys
            ax.plot(steps, ys, label=k)
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    if values and min(values) > 0:
        ax.set_yscale("log")
    if title:
        ax.set_title(title)
    if values:
        ax.legend()
    fig.tight_layout()
    tmp = path + ".tmp.png"
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    os.replace(tmp, path)


def train_world_model(wm_cfg: wm.WorldModelConfig, opt_cfg: OptimConfig, batches: Iterable[dict], *, num_steps: int,
                      key: Array, out_dir: str, ckpt_every: int = 1000, log_every: int = 50, resume: bool = True,
                      compute_dtype=None, progress: bool = True) -> TrainState:
    """Train the world model for ``num_steps`` total steps on batches {"z": [B, T+1, N, D], "s", "a"}.

    Writes out_dir/metrics.json (a list of {"step", metrics...} every log_every steps), out_dir/loss.png and
    checkpoints out_dir/ckpt/step_XXXXXX every ckpt_every steps and at the end. With resume, continues from
    out_dir/ckpt's latest checkpoint (the caller's iterator supplies the remaining batches).
    """
    from tqdm.auto import tqdm

    dtype = default_compute_dtype() if compute_dtype is None else compute_dtype
    step_fn = world_model_train_step(wm_cfg, opt_cfg, jnp.dtype(dtype).name)
    ckpt_dir = os.path.join(out_dir, "ckpt")
    metrics_path = os.path.join(out_dir, "metrics.json")
    os.makedirs(out_dir, exist_ok=True)
    state = init_world_model_state_jit(key, wm_cfg, opt_cfg)
    history: list[dict] = []
    if resume and checkpoint.latest_step(ckpt_dir) is not None:
        state, _, _ = load_state(ckpt_dir, state, cfg_cls=wm.WorldModelConfig, expected_cfg=wm_cfg)
        if os.path.isfile(metrics_path):
            with open(metrics_path) as f:
                history = [h for h in json.load(f) if h["step"] <= int(state.step)]
    start = int(state.step)
    pending: list[tuple[int, dict]] = []
    metrics: dict = {}

    def flush():
        for s, m in jax.device_get(pending):
            history.append({"step": s, **{k: float(v) for k, v in m.items()}})
        pending.clear()
        checkpoint.atomic_write(metrics_path, json.dumps(history, indent=1).encode())
        save_loss_plot(history, os.path.join(out_dir, "loss.png"), keys=("loss", "tf_loss", "rollout_loss"))

    it = iter(batches)
    bar = tqdm(range(start, num_steps), initial=start, total=num_steps, disable=not progress, desc="world model")
    done = start
    for _ in bar:
        batch = next(it, None)
        if batch is None:  # the iterator ran dry: log and checkpoint what was done
            break
        state, metrics = step_fn(state, batch)
        done += 1
        logged = done % log_every == 0 or done == num_steps
        if logged:
            pending.append((done, metrics))
            flush()
            bar.set_postfix(loss=f"{history[-1]['loss']:.4f}")
        if done % ckpt_every == 0 or done == num_steps:
            save_state(ckpt_dir, state, wm_cfg, metrics=history[-1] if logged else None)
    bar.close()
    if done < num_steps and done > start:
        if not history or history[-1]["step"] != done:
            pending.append((done, metrics))
            flush()
        if checkpoint.latest_step(ckpt_dir) != done:
            save_state(ckpt_dir, state, wm_cfg, metrics=history[-1])
    return state
