"""Pure-JAX neural-network primitives shared by every jvf model.

Models are init/apply pairs over dict pytrees (stax / optax / brax style): ``init_*(key, ...) -> params`` returns a
plain dict of arrays and ``*(params, x)`` applies it. No Flax, no Equinox. Every function is written for one example
(or arbitrary leading batch dims where noted) and is vmapped by its callers.
"""

from __future__ import annotations

import math
from typing import Callable

import jax
import jax.numpy as jnp

Array = jax.Array
Params = dict


# --------------------------------------------------------------------------------------------------------------------
# Dense / norm / MLP
# --------------------------------------------------------------------------------------------------------------------
def init_dense(key: Array, d_in: int, d_out: int, *, bias: bool = True, scale: float = 1.0) -> Params:
    """Truncated-normal fan-in init (std = scale / sqrt(d_in)). Returns {"w": [d_in, d_out], "b": [d_out]}."""
    std = scale / math.sqrt(d_in)
    w = std * jax.random.truncated_normal(key, -2.0, 2.0, (d_in, d_out), jnp.float32)
    p = {"w": w}
    if bias:
        p["b"] = jnp.zeros((d_out,), jnp.float32)
    return p


def dense(p: Params, x: Array) -> Array:
    """x [..., d_in] -> [..., d_out]. Computes in x's dtype (params are cast, so f32 params serve bf16 compute)."""
    y = x @ p["w"].astype(x.dtype)
    if "b" in p:
        y = y + p["b"].astype(x.dtype)
    return y


def init_layer_norm(d: int) -> Params:
    return {"scale": jnp.ones((d,), jnp.float32), "bias": jnp.zeros((d,), jnp.float32)}


def layer_norm(p: Params | None, x: Array, eps: float = 1e-6) -> Array:
    """LayerNorm over the last axis, in f32 for stability. ``p=None`` gives the affine-free norm (V-JEPA 2 output)."""
    xf = x.astype(jnp.float32)
    mu = xf.mean(-1, keepdims=True)
    var = jnp.square(xf - mu).mean(-1, keepdims=True)
    y = (xf - mu) * jax.lax.rsqrt(var + eps)
    if p is not None:
        y = y * p["scale"] + p["bias"]
    return y.astype(x.dtype)


def init_mlp(key: Array, sizes: list[int] | tuple[int, ...], *, final_scale: float = 1.0) -> Params:
    """MLP with len(sizes)-1 dense layers: {"layers": [dense params, ...]}."""
    keys = jax.random.split(key, len(sizes) - 1)
    layers = []
    for i, (k, a, b) in enumerate(zip(keys, sizes[:-1], sizes[1:])):
        layers.append(init_dense(k, a, b, scale=final_scale if i == len(sizes) - 2 else 1.0))
    return {"layers": layers}


def mlp(p: Params, x: Array, act: Callable[[Array], Array] = jax.nn.gelu) -> Array:
    """x [..., sizes[0]] -> [..., sizes[-1]]; activation between layers, none after the last."""
    n = len(p["layers"])
    for i, lp in enumerate(p["layers"]):
        x = dense(lp, x)
        if i < n - 1:
            x = act(x)
    return x


# --------------------------------------------------------------------------------------------------------------------
# Attention
# --------------------------------------------------------------------------------------------------------------------
def init_attention(key: Array, d: int, num_heads: int, *, d_kv: int | None = None) -> Params:
    """Multi-head attention. d_kv is the width of the key/value source (cross-attention); defaults to d."""
    if d % num_heads:
        raise ValueError(f"width {d} is not divisible by num_heads {num_heads}")
    d_kv = d if d_kv is None else d_kv
    kq, kk, kv, ko = jax.random.split(key, 4)
    return {
        "q": init_dense(kq, d, d),
        "k": init_dense(kk, d_kv, d),
        "v": init_dense(kv, d_kv, d),
        "o": init_dense(ko, d, d, scale=0.5),
    }


ATTENTION_IMPLS = ("einsum", "xla", "cudnn")


def attention(
    p: Params,
    x: Array,
    *,
    num_heads: int,
    context: Array | None = None,
    mask: Array | None = None,
    rope: Callable[[Array, Array], tuple[Array, Array]] | None = None,
    impl: str = "einsum",
) -> Array:
    """Scaled dot-product attention for one sequence.

    x [L, d] queries; context [S, d_kv] keys/values (defaults to x: self-attention);
    mask [L, S] bool, True = may attend; rope(q, k) -> (q, k) with q [L, h, dh], k [S, h, dh] applies rotary
    position embeddings. Returns [L, d].

    impl (one of ATTENTION_IMPLS): "einsum" writes the softmax out (f32 logits [h, L, S]); "xla" and "cudnn" call
    ``jax.nn.dot_product_attention`` with that implementation ("cudnn" is the fused flash kernel: GPU only, bf16 or
    f16 inputs, head dim a multiple of 8). The same function up to rounding (tested for "xla").
    """
    if impl not in ATTENTION_IMPLS:
        raise ValueError(f"unknown attention impl {impl!r}; choose one of {', '.join(ATTENTION_IMPLS)}")
    ctx = x if context is None else context
    L, d = x.shape
    S = ctx.shape[0]
    dh = d // num_heads
    q = dense(p["q"], x).reshape(L, num_heads, dh)  # [L, h, dh]
    k = dense(p["k"], ctx).reshape(S, num_heads, dh)  # [S, h, dh]
    v = dense(p["v"], ctx).reshape(S, num_heads, dh)  # [S, h, dh]
    if rope is not None:
        q, k = rope(q, k)
    if impl != "einsum":
        # [1, L, h, dh] layout (batch of one; callers vmap); the mask becomes an additive bias [1, 1, L, S].
        bias = None if mask is None else jnp.where(mask, 0.0, -1e9).astype(q.dtype)[None, None]
        if bias is not None and impl == "cudnn":
            # jax 0.11.2's vmap rule for the cuDNN kernel reshapes a batched bias to [B, h, L, S], so a bias
            # broadcast over heads fails under vmap (recorded on an H100); give it every head. Not yet timed on a GPU.
            bias = jnp.broadcast_to(bias, (1, num_heads, L, S))
        out = jax.nn.dot_product_attention(q[None], k[None], v[None], bias=bias, implementation=impl)[0]
        return dense(p["o"], out.reshape(L, d))
    logits = jnp.einsum("lhd,shd->hls", q, k).astype(jnp.float32) / math.sqrt(dh)  # [h, L, S]
    if mask is not None:
        logits = jnp.where(mask[None], logits, jnp.finfo(jnp.float32).min)
    w = jax.nn.softmax(logits, axis=-1).astype(v.dtype)  # [h, L, S]
    out = jnp.einsum("hls,shd->lhd", w, v).reshape(L, d)
    return dense(p["o"], out)


def init_block(key: Array, d: int, num_heads: int, mlp_ratio: float = 4.0) -> Params:
    """Pre-norm transformer block: x + attn(ln(x)); x + mlp(ln(x))."""
    ka, km = jax.random.split(key)
    return {
        "ln1": init_layer_norm(d),
        "attn": init_attention(ka, d, num_heads),
        "ln2": init_layer_norm(d),
        "mlp": init_mlp(km, [d, int(d * mlp_ratio), d], final_scale=0.5),
    }


def block(p: Params, x: Array, *, num_heads: int, mask: Array | None = None, rope=None,
          attention_impl: str = "einsum") -> Array:
    """x [L, d] -> [L, d]. attention_impl: see ``attention``'s impl."""
    x = x + attention(p["attn"], layer_norm(p["ln1"], x), num_heads=num_heads, mask=mask, rope=rope,
                      impl=attention_impl)
    x = x + mlp(p["mlp"], layer_norm(p["ln2"], x))
    return x


# --------------------------------------------------------------------------------------------------------------------
# Embeddings
# --------------------------------------------------------------------------------------------------------------------
def sinusoidal_embedding(t: Array, dim: int, max_period: float = 10_000.0) -> Array:
    """t [...] (scalar times, e.g. flow time tau in [0, 1]) -> [..., dim] sin/cos features (dim even)."""
    half = dim // 2
    freqs = jnp.exp(-math.log(max_period) * jnp.arange(half, dtype=jnp.float32) / half)  # [half]
    args = jnp.asarray(t, jnp.float32)[..., None] * freqs * 1000.0
    return jnp.concatenate([jnp.sin(args), jnp.cos(args)], axis=-1)


def count_params(params) -> int:
    return int(sum(x.size for x in jax.tree_util.tree_leaves(params)))


# --------------------------------------------------------------------------------------------------------------------
# Rotary position embeddings (RoPE), one or more axes (V-JEPA 2 style: the head dim is split into equal bands, one
# band per axis, e.g. (t, h, w); band size 2 * ((head_dim // num_axes) // 2); leftover channels are not rotated).
# Channel pairs (2i, 2i+1) are rotated by pos * base^(-i / (band / 2)).
# --------------------------------------------------------------------------------------------------------------------
def rope_band_dim(head_dim: int, num_axes: int) -> int:
    """Channels per axis band: the largest even number <= head_dim // num_axes."""
    return 2 * ((head_dim // num_axes) // 2)


def rope_tables(positions: Array, head_dim: int, base: float = 10_000.0) -> tuple[Array, Array]:
    """cos/sin tables for axial RoPE: positions [L, A] -> (cos [L, head_dim], sin [L, head_dim]) float32.

    Band a covers channels [a*b, (a+1)*b), b = rope_band_dim(head_dim, A), and is rotated by positions[:, a]; within a
    band the pair (2i, 2i+1) turns by pos * base^(-i / (b/2)). Channels past A*b get cos 1, sin 0 (not rotated).
    """
    num_axes = positions.shape[-1]
    b = rope_band_dim(head_dim, num_axes)
    half = b // 2
    freqs = base ** (-jnp.arange(half, dtype=jnp.float32) / max(half, 1))  # [b/2]
    ang = jnp.asarray(positions, jnp.float32)[:, :, None] * freqs  # [L, A, b/2]
    ang = jnp.repeat(ang.reshape(ang.shape[0], num_axes * half), 2, axis=-1)  # [L, A*b], pairs share an angle
    rest = head_dim - num_axes * b
    cos = jnp.concatenate([jnp.cos(ang), jnp.ones((ang.shape[0], rest), jnp.float32)], axis=-1)
    sin = jnp.concatenate([jnp.sin(ang), jnp.zeros((ang.shape[0], rest), jnp.float32)], axis=-1)
    return cos, sin


def apply_rope(x: Array, cos: Array, sin: Array) -> Array:
    """x [L, h, dh] rotated pairwise by tables cos/sin [L, dh] (from ``rope_tables``). Returns x's dtype; f32 maths."""
    xf = x.astype(jnp.float32)
    pairs = xf.reshape(*x.shape[:-1], x.shape[-1] // 2, 2)
    rot = jnp.stack([-pairs[..., 1], pairs[..., 0]], axis=-1).reshape(x.shape)  # (x0, x1) -> (-x1, x0)
    return (xf * cos[:, None, :] + rot * sin[:, None, :]).astype(x.dtype)


def rope_nd(x: Array, positions: Array, base: float = 10_000.0) -> Array:
    """Axial RoPE. x [L, h, dh], positions [L, A] (one column per axis: e.g. (t, row, col)) -> [L, h, dh].

    A token whose position on an axis is 0 is not rotated in that band, so action tokens at (t, 0, 0) get
    temporal-only RoPE.
    """
    cos, sin = rope_tables(positions, x.shape[-1], base)
    return apply_rope(x, cos, sin)


def make_rope(positions: Array, head_dim: int, base: float = 10_000.0) -> Callable[[Array, Array], tuple[Array, Array]]:
    """Self-attention rope callback for ``attention``/``block``: positions [L, A] for queries and keys alike.

    The cos/sin tables are built once here, so every block reuses them.
    """
    cos, sin = rope_tables(positions, head_dim, base)

    def rope(q: Array, k: Array) -> tuple[Array, Array]:
        return apply_rope(q, cos, sin), apply_rope(k, cos, sin)

    return rope
