"""V-JEPA-style self-supervised pre-training of the encoder E on frames, after which E is frozen.

Per frame: sample block masks over the patch grid (``num_blocks`` rectangles of ``block_size`` patches at random
places; their union is the target set). The online (context) encoder sees only the visible patches; a small
predictor transformer gets the context tokens plus a learned mask token at every target position (2-D RoPE gives it
the positions) and predicts the target encoder's latents there. The target encoder is an EMA of the online encoder
and sees the whole frame; its output is layer-normed (no affine), and the loss is L1 in latent space averaged over
target tokens. The per-dimension std of the targets is reported as a collapse monitor (it falls towards 0 when the
representation collapses).

Under jit the token count must be static, so the context encoder runs on all N patch tokens with an attention key
mask that hides the targets; at the visible positions this equals encoding the visible tokens alone (the outputs
at hidden positions are discarded and replaced by the mask token before the predictor).
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from jvf import encoder as enc
from jvf import nn

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class JEPAConfig:
    encoder: enc.EncoderConfig = enc.EncoderConfig()
    pred_width: int = 96
    pred_depth: int = 2
    pred_heads: int = 4
    num_blocks: int = 2  # target rectangles per frame
    block_size: tuple[int, int] = (3, 3)  # rows, cols of one rectangle, in patches
    ema: float = 0.996  # target <- ema * target + (1 - ema) * online

    def __post_init__(self):
        gh, gw = self.encoder.grid
        bh, bw = self.block_size
        if bh > gh or bw > gw:
            raise ValueError(f"block_size {self.block_size} larger than the patch grid {self.encoder.grid}")
        if self.num_blocks * bh * bw >= gh * gw:
            raise ValueError("target blocks could cover the whole grid; use fewer or smaller blocks")


class JEPAState(NamedTuple):
    params: Any  # {"encoder": online encoder, "predictor": predictor}
    target: Any  # EMA target encoder params
    opt_state: Any
    step: Array  # [] int32
    key: Array  # base key; the step key is fold_in(key, step)


def init_predictor(key: Array, cfg: JEPAConfig) -> nn.Params:
    k_embed, k_mask, k_blocks, k_proj = jax.random.split(key, 4)
    d, w = cfg.encoder.width, cfg.pred_width
    return {
        "embed": nn.init_dense(k_embed, d, w),
        "mask_token": 0.02 * jax.random.normal(k_mask, (w,), jnp.float32),
        "blocks": [nn.init_block(k, w, cfg.pred_heads) for k in jax.random.split(k_blocks, cfg.pred_depth)],
        "norm": nn.init_layer_norm(w),
        "proj": nn.init_dense(k_proj, w, d),
    }


def init(key: Array, cfg: JEPAConfig) -> nn.Params:
    k_enc, k_pred = jax.random.split(key)
    return {"encoder": enc.init(k_enc, cfg.encoder), "predictor": init_predictor(k_pred, cfg)}


def init_state(key: Array, cfg: JEPAConfig, optimizer: optax.GradientTransformation) -> JEPAState:
    k_params, k_run = jax.random.split(key)
    params = init(k_params, cfg)
    target = jax.tree_util.tree_map(jnp.copy, params["encoder"])
    return JEPAState(params, target, optimizer.init(params), jnp.zeros((), jnp.int32), k_run)


def sample_block_mask(key: Array, cfg: JEPAConfig) -> Array:
    """Union of num_blocks random rectangles on the patch grid -> target mask [N] bool (row-major)."""
    gh, gw = cfg.encoder.grid
    bh, bw = cfg.block_size
    rows, cols = jnp.meshgrid(jnp.arange(gh), jnp.arange(gw), indexing="ij")
    k_rows, k_cols = jax.random.split(key)
    r0 = jax.random.randint(k_rows, (cfg.num_blocks,), 0, gh - bh + 1)
    c0 = jax.random.randint(k_cols, (cfg.num_blocks,), 0, gw - bw + 1)
    inside = ((rows[None] >= r0[:, None, None]) & (rows[None] < r0[:, None, None] + bh)
              & (cols[None] >= c0[:, None, None]) & (cols[None] < c0[:, None, None] + bw))  # [num_blocks, gh, gw]
    return inside.any(0).reshape(gh * gw)


def predict_targets(pp: nn.Params, cfg: JEPAConfig, ctx: Array, mask: Array) -> Array:
    """ctx [N, D] context-encoder outputs (valid where ~mask), mask [N] bool -> predicted latents [N, D]."""
    x = nn.dense(pp["embed"], ctx)
    x = jnp.where(mask[:, None], pp["mask_token"].astype(x.dtype), x)
    rope = nn.make_rope(enc.patch_positions(cfg.encoder), cfg.pred_width // cfg.pred_heads)
    for bp in pp["blocks"]:
        x = nn.block(bp, x, num_heads=cfg.pred_heads, rope=rope)
    return nn.dense(pp["proj"], nn.layer_norm(pp["norm"], x))


def example_loss(params, target_params, cfg: JEPAConfig, frame: Array, key: Array) -> tuple[Array, dict]:
    """One frame [H, W, 3] -> (L1 over target tokens, {"target": [N, D] targets, "mask": [N]})."""
    mask = sample_block_mask(key, cfg)  # [N], True = target (hidden from the context encoder)
    ecfg = cfg.encoder
    tokens = enc.embed_patches(params["encoder"], ecfg, frame, params["encoder"]["patch"]["w"].dtype)
    ctx = enc.encode_tokens(params["encoder"], ecfg, tokens, keep=~mask)  # [N, D]
    target = jax.lax.stop_gradient(enc.encode(target_params, ecfg, frame))  # [N, D]
    pred = predict_targets(params["predictor"], cfg, ctx, mask)  # [N, D]
    err = jnp.abs(pred.astype(jnp.float32) - target.astype(jnp.float32)).mean(-1)  # [N]
    m = mask.astype(jnp.float32)
    return (err * m).sum() / jnp.maximum(m.sum(), 1.0), {"target": target, "mask": m}


def loss(params, target_params, cfg: JEPAConfig, frames: Array, key: Array) -> tuple[Array, dict]:
    """frames [B, H, W, 3] -> (scalar, metrics) with the collapse monitor target_std_{mean,min} (per-dim std)."""
    keys = jax.random.split(key, frames.shape[0])
    per, aux = jax.vmap(lambda f, k: example_loss(params, target_params, cfg, f, k))(frames, keys)
    t = aux["target"].astype(jnp.float32).reshape(-1, cfg.encoder.width)  # [B*N, D]
    std = t.std(axis=0)  # [D]
    value = per.mean()
    return value, {"loss": value, "target_std_mean": std.mean(), "target_std_min": std.min(),
                   "mask_frac": aux["mask"].mean()}


def ema_update(target, online, momentum: float):
    """target <- momentum * target + (1 - momentum) * online, leaf by leaf."""
    return jax.tree_util.tree_map(lambda t, o: momentum * t + (1.0 - momentum) * o, target, online)


def _global_norm(tree) -> Array:
    return jnp.sqrt(sum(jnp.sum(jnp.square(x.astype(jnp.float32))) for x in jax.tree_util.tree_leaves(tree)))


def make_train_step(cfg: JEPAConfig, optimizer: optax.GradientTransformation):
    """Jitted ``step(state, frames [B, H, W, 3]) -> (state, metrics)`` (state donated)."""

    def step(state: JEPAState, frames: Array):
        key = jax.random.fold_in(state.key, state.step)
        (value, metrics), grads = jax.value_and_grad(
            lambda p: loss(p, state.target, cfg, frames, key), has_aux=True)(state.params)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        target = ema_update(state.target, params["encoder"], cfg.ema)
        metrics = dict(metrics, grad_norm=_global_norm(grads))
        return JEPAState(params, target, opt_state, state.step + 1, state.key), metrics

    return jax.jit(step, donate_argnums=(0,))


def frozen_encoder(state: JEPAState, cfg: JEPAConfig) -> enc.FrozenEncoder:
    """The EMA target encoder, frozen, for the world model and the value function."""
    return enc.frozen(state.target, cfg.encoder)
