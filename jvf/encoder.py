"""Frozen visual encoder E: a small ViT in pure JAX whose output is patch tokens z = E(x) [N, D].

Patch embedding (a dense layer on flattened p x p x 3 patches), pre-norm transformer blocks from ``jvf.nn`` with
2-D axial RoPE (row, column) inside attention (V-JEPA 2 uses RoPE instead of additive position embeddings), and a
final layer norm with no affine parameters, as V-JEPA 2's representations are normalised before the predictor sees
them. At 64x64 input with patch 8 the output is an 8x8 grid, N = 64 tokens in row-major order.

Any other frozen encoder can be dropped in through ``FrozenEncoder`` (cfg, params, encode_fn): planners and the
world model only need ``num_tokens``, ``dim`` and ``encode(frame) -> [N, D]``.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp

from jvf import nn

Array = jax.Array

# ImageNet statistics (0-1 pixel scale), the usual ViT input normalisation.
PIXEL_MEAN = (0.485, 0.456, 0.406)
PIXEL_STD = (0.229, 0.224, 0.225)


@dataclasses.dataclass(frozen=True)
class EncoderConfig:
    image_size: int = 64
    patch: int = 8
    width: int = 128  # = output dim D
    depth: int = 4
    heads: int = 4
    mlp_ratio: float = 4.0
    channels: int = 3

    def __post_init__(self):
        if self.image_size % self.patch:
            raise ValueError(f"image_size {self.image_size} is not a multiple of patch {self.patch}")
        if self.width % self.heads:
            raise ValueError(f"width {self.width} is not divisible by heads {self.heads}")
        if nn.rope_band_dim(self.width // self.heads, 2) == 0:
            raise ValueError("head dim too small for 2-D RoPE")

    @property
    def grid(self) -> tuple[int, int]:
        g = self.image_size // self.patch
        return (g, g)

    @property
    def num_tokens(self) -> int:
        return self.grid[0] * self.grid[1]

    @property
    def dim(self) -> int:
        return self.width


def init(key: Array, cfg: EncoderConfig) -> nn.Params:
    """Parameters of the ViT: {"patch": dense [p*p*C, D], "blocks": [block, ...]}."""
    k_patch, k_blocks = jax.random.split(key)
    block_keys = jax.random.split(k_blocks, cfg.depth)
    return {
        "patch": nn.init_dense(k_patch, cfg.patch * cfg.patch * cfg.channels, cfg.width),
        "blocks": [nn.init_block(k, cfg.width, cfg.heads, cfg.mlp_ratio) for k in block_keys],
    }


def patch_positions(cfg: EncoderConfig) -> Array:
    """Row and column of every patch token, row-major. Returns [N, 2] float32."""
    gh, gw = cfg.grid
    rows, cols = jnp.meshgrid(jnp.arange(gh), jnp.arange(gw), indexing="ij")
    return jnp.stack([rows.reshape(-1), cols.reshape(-1)], axis=-1).astype(jnp.float32)


def normalize_pixels(frame: Array) -> Array:
    """frame [H, W, 3] uint8 (0..255) or float (0..1) -> [H, W, 3] float32, ImageNet-normalised."""
    x = frame.astype(jnp.float32)
    if jnp.issubdtype(frame.dtype, jnp.integer):
        x = x / 255.0
    return (x - jnp.asarray(PIXEL_MEAN)) / jnp.asarray(PIXEL_STD)


def patchify(cfg: EncoderConfig, x: Array) -> Array:
    """x [H, W, C] -> [N, p*p*C] row-major patches."""
    gh, gw = cfg.grid
    p = cfg.patch
    x = x.reshape(gh, p, gw, p, cfg.channels).transpose(0, 2, 1, 3, 4)  # [gh, gw, p, p, C]
    return x.reshape(gh * gw, p * p * cfg.channels)


def embed_patches(params: nn.Params, cfg: EncoderConfig, frame: Array, dtype=jnp.float32) -> Array:
    """frame [H, W, 3] -> patch embeddings [N, D] in ``dtype``."""
    if frame.shape != (cfg.image_size, cfg.image_size, cfg.channels):
        raise ValueError(f"expected one frame of shape {(cfg.image_size, cfg.image_size, cfg.channels)}, "
                         f"got {frame.shape} (vmap over batches)")
    x = patchify(cfg, normalize_pixels(frame)).astype(dtype)
    return nn.dense(params["patch"], x)


def encode_tokens(params: nn.Params, cfg: EncoderConfig, tokens: Array, *, keep: Array | None = None) -> Array:
    """Run the transformer on embedded patch tokens [N, D] -> [N, D] (affine-free layer norm at the end).

    keep [N] bool (optional): only these tokens are used as keys, i.e. the result at kept tokens equals encoding
    the kept tokens alone (used by JEPA context encoding with a fixed-size token array under jit).
    """
    mask = None if keep is None else jnp.broadcast_to(keep[None, :], (tokens.shape[0], tokens.shape[0]))
    rope = nn.make_rope(patch_positions(cfg), cfg.width // cfg.heads)
    x = tokens
    for bp in params["blocks"]:
        x = nn.block(bp, x, num_heads=cfg.heads, mask=mask, rope=rope)
    return nn.layer_norm(None, x)


def encode(params: nn.Params, cfg: EncoderConfig, frame: Array) -> Array:
    """One frame [H, W, 3] (uint8 0..255 or float 0..1) -> patch tokens z [N, D] (f32 unless params are bf16)."""
    dtype = params["patch"]["w"].dtype
    return encode_tokens(params, cfg, embed_patches(params, cfg, frame, dtype))


# --------------------------------------------------------------------------------------------------------------------
# Drop-in interface for any frozen encoder
# --------------------------------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class FrozenEncoder:
    """A frozen encoder: encode_fn(params, cfg, frame [H, W, 3]) -> [num_tokens, dim].

    A pytree whose only leaves are ``params`` (cfg and encode_fn are static), so it can be passed through jit.
    Gradients are stopped at the output: the encoder never trains downstream.
    """

    cfg: Any
    params: Any
    encode_fn: Callable[[Any, Any, Array], Array]
    num_tokens: int
    dim: int

    def encode(self, frame: Array) -> Array:
        """frame [H, W, 3] -> z [num_tokens, dim]."""
        return jax.lax.stop_gradient(self.encode_fn(self.params, self.cfg, frame))

    def encode_batch(self, frames: Array) -> Array:
        """frames [..., H, W, 3] -> [..., num_tokens, dim] (vmapped over every leading axis)."""
        f = self.encode
        for _ in range(frames.ndim - 3):
            f = jax.vmap(f)
        return f(frames)


jax.tree_util.register_dataclass(
    FrozenEncoder, data_fields=["params"], meta_fields=["cfg", "encode_fn", "num_tokens", "dim"]
)


def frozen(params: nn.Params, cfg: EncoderConfig) -> FrozenEncoder:
    """Wrap this module's ViT as a FrozenEncoder."""
    return FrozenEncoder(cfg=cfg, params=params, encode_fn=encode, num_tokens=cfg.num_tokens, dim=cfg.dim)
