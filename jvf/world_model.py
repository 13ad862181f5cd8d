"""Action-conditioned latent predictor P_phi (the V-JEPA 2-AC world model) at small scale, in pure JAX.

Design (facts checked against facebookresearch/vjepa2 ``src/models/ac_predictor.py``, ``src/models/utils/modules.py``
and ``app/vjepa_droid/train.py``; the code here is written from scratch):

- Per time step t the token block is [a_t, s_t, z_t^1 .. z_t^N]: the action a_t (taken from t to t+1), the
  proprioceptive state s_t and the N patch tokens of frame t. Each kind has its own linear embedding into the
  predictor width. Blocks of steps 0..T-1 are concatenated into one sequence of T * (N + 2) tokens.
- Block-causal attention: every token of step t attends to every token of steps <= t (full attention inside a step).
- 3-D RoPE inside attention: the head dim is split into three equal even bands rotated by (t, row, col) of each patch
  token; the action and state tokens carry (t, 0, 0), i.e. temporal RoPE only (their h/w bands are not rotated),
  as in the reference's ACRoPEAttention. No additive position embeddings.
- Output: the predictor's hidden states at the patch positions of step t go through a layer norm and a linear
  projection back to the encoder dim D; that is the prediction of z_{t+1}. With ``normalize_output`` the prediction
  is passed through an affine-free layer norm, matching normalised targets (the reference's ``normalize_reps``).
  With ``residual`` (not in the reference; off by default) the projection is added to the step's own input latent,
  z_hat_{t+1} = LN(z_t + proj(LN(h_t))), and starts at zero: the untrained predictor is the copy-last baseline and
  training learns the change of the latent.
- Loss (both terms switchable for the RQ3 ablation): L1 teacher forcing over all T steps, plus an L1 rollout loss
  that starts from the true z_0 and feeds its own predictions back for k steps (conditioning on the data's states
  and actions, as the reference's training does). The reference's rollout term begins with the teacher-forced
  first step too, so step 1 is counted in both terms.
- State propagates analytically, s_{t+1} = s_t + a_t (the V-JEPA 2-AC planner adds the position deltas; it composes
  the Euler-angle deltas as rotations, which this additive rule does not). With ``state_head`` a zero-initialised
  linear head on the state token's output adds a learned correction, s_{t+1} = s_t + a_t + head(h_{s_t}),
  trained with an L1 state loss in teacher forcing.

Rollout uses a KV cache: a fixed-size cache of H * (N + 2) keys/values per block, filled one step per ``lax.scan``
iteration; each step's N + 2 new tokens attend to the cached keys of steps <= the current one (a validity mask hides
the unfilled slots). Because the attention is block-causal and RoPE positions are absolute step indices, this gives
the same numbers as calling ``predict`` on the growing history (tested), at 1/H of the attention cost.
"""

from __future__ import annotations

import dataclasses
import math
import typing

import jax
import jax.numpy as jnp

from jvf import nn

Array = jax.Array
COND_TOKENS = 2  # action, state


@dataclasses.dataclass(frozen=True)
class WorldModelConfig:
    # Fields added after checkpoints existed, with the value a checkpoint without them implies (jvf.checkpoint).
    FIELDS_ADDED_LATER: typing.ClassVar[dict] = {"residual": False, "attention_impl": "einsum"}

    grid: tuple[int, int] = (8, 8)  # patch grid of the encoder (rows, cols); N = rows * cols
    embed_dim: int = 128  # D, the encoder's token dim
    width: int = 192  # predictor width
    depth: int = 6
    heads: int = 6
    mlp_ratio: float = 4.0
    state_dim: int = 7
    action_dim: int = 7
    max_steps: int = 16  # longest history / horizon accepted
    teacher_forcing: bool = True  # L1 teacher-forcing term in the loss
    rollout_loss: bool = True  # L1 autoregressive rollout term in the loss
    rollout_steps: int = 2  # k; capped at the batch's T
    normalize_output: bool = True  # affine-free layer norm on predictions (targets are layer-normed)
    state_head: bool = False  # learned correction to s_{t+1} = s_t + a_t
    residual: bool = False  # predict z_{t+1} as z_t + a zero-initialised projection (copy-last at init)
    state_loss_weight: float = 1.0
    rope_base: float = 10_000.0
    # Teacher-forced attention kernel (nn.ATTENTION_IMPLS): "einsum" (reference; any backend) or "cudnn" (fused flash
    # attention, GPU with bf16 compute). The KV-cached rollout keeps its own einsum either way.
    attention_impl: str = "einsum"

    def __post_init__(self):
        if self.attention_impl not in nn.ATTENTION_IMPLS:
            raise ValueError(f"unknown attention_impl {self.attention_impl!r}; choose one of "
                             f"{', '.join(nn.ATTENTION_IMPLS)}")
        if self.width % self.heads:
            raise ValueError(f"width {self.width} is not divisible by heads {self.heads}")
        if nn.rope_band_dim(self.width // self.heads, 3) == 0:
            raise ValueError(f"head dim {self.width // self.heads} too small for 3-D RoPE (need >= 6)")
        if not (self.teacher_forcing or self.rollout_loss):
            raise ValueError("at least one of teacher_forcing / rollout_loss must be on")
        if self.rollout_steps < 1:
            raise ValueError("rollout_steps must be >= 1")

    @property
    def num_patches(self) -> int:
        return self.grid[0] * self.grid[1]

    @property
    def tokens_per_step(self) -> int:
        return COND_TOKENS + self.num_patches


# --------------------------------------------------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------------------------------------------------
def init(key: Array, cfg: WorldModelConfig) -> nn.Params:
    """Parameters: embeddings for z/s/a, `depth` pre-norm blocks, output norm + projection (+ optional state head)."""
    k_z, k_s, k_a, k_blocks, k_proj = jax.random.split(key, 5)
    block_keys = jax.random.split(k_blocks, cfg.depth)
    params = {
        "embed_z": nn.init_dense(k_z, cfg.embed_dim, cfg.width),
        "embed_s": nn.init_dense(k_s, cfg.state_dim, cfg.width),
        "embed_a": nn.init_dense(k_a, cfg.action_dim, cfg.width),
        "blocks": [nn.init_block(k, cfg.width, cfg.heads, cfg.mlp_ratio) for k in block_keys],
        "norm": nn.init_layer_norm(cfg.width),
        "proj": nn.init_dense(k_proj, cfg.width, cfg.embed_dim),
    }
    if cfg.residual:
        params["proj"] = jax.tree_util.tree_map(jnp.zeros_like, params["proj"])
    if cfg.state_head:
        params["state_head"] = {
            "w": jnp.zeros((cfg.width, cfg.state_dim), jnp.float32),
            "b": jnp.zeros((cfg.state_dim,), jnp.float32),
        }
    return params


# --------------------------------------------------------------------------------------------------------------------
# Pieces shared by predict and rollout
# --------------------------------------------------------------------------------------------------------------------
def _dtype(params) -> jnp.dtype:
    return params["embed_z"]["w"].dtype


def _embed_step(params, z: Array, s: Array, a: Array) -> Array:
    """z [N, D], s [S], a [A] -> tokens [N + 2, W] in the order [action, state, patches]."""
    dt = _dtype(params)
    ta = nn.dense(params["embed_a"], a.astype(dt))[None]  # [1, W]
    ts = nn.dense(params["embed_s"], s.astype(dt))[None]  # [1, W]
    tz = nn.dense(params["embed_z"], z.astype(dt))  # [N, W]
    return jnp.concatenate([ta, ts, tz], axis=0)


def step_positions(cfg: WorldModelConfig, t) -> Array:
    """RoPE positions (t, row, col) of one step's tokens: [N + 2, 3] float32; action/state tokens get (t, 0, 0)."""
    rows, cols = jnp.meshgrid(jnp.arange(cfg.grid[0]), jnp.arange(cfg.grid[1]), indexing="ij")
    hw = jnp.stack([rows.reshape(-1), cols.reshape(-1)], axis=-1).astype(jnp.float32)  # [N, 2]
    hw = jnp.concatenate([jnp.zeros((COND_TOKENS, 2), jnp.float32), hw], axis=0)  # [N + 2, 2]
    tt = jnp.full((cfg.tokens_per_step, 1), t, jnp.float32)
    return jnp.concatenate([tt, hw], axis=-1)


def block_causal_mask(cfg: WorldModelConfig, num_steps: int) -> Array:
    """[T*(N+2), T*(N+2)] bool, True = may attend: query step >= key step."""
    step = jnp.arange(num_steps * cfg.tokens_per_step) // cfg.tokens_per_step
    return step[:, None] >= step[None, :]


def _head_z(params, cfg: WorldModelConfig, h: Array, z_cur: Array) -> Array:
    """Hidden states at patch positions h [..., N, W] and the step's input latents z_cur [..., N, D] -> predicted
    next latents [..., N, D]."""
    out = nn.dense(params["proj"], nn.layer_norm(params["norm"], h))
    if cfg.residual:
        out = z_cur.astype(out.dtype) + out
    if cfg.normalize_output:
        out = nn.layer_norm(None, out)
    return out


def _next_state(params, cfg: WorldModelConfig, s: Array, a: Array, h_state: Array) -> Array:
    """s [S], a [A], hidden state token h_state [W] -> s_{t+1} [S] (analytic, plus the learned head if on)."""
    s_next = s.astype(jnp.float32) + a.astype(jnp.float32)
    if cfg.state_head:
        s_next = s_next + nn.dense(params["state_head"], nn.layer_norm(params["norm"], h_state)).astype(jnp.float32)
    return s_next


def _check_steps(cfg: WorldModelConfig, n: int, what: str):
    if n > cfg.max_steps:
        raise ValueError(f"{what} of {n} steps exceeds max_steps={cfg.max_steps}")


# --------------------------------------------------------------------------------------------------------------------
# Teacher-forced prediction
# --------------------------------------------------------------------------------------------------------------------
def predict_full(params, cfg: WorldModelConfig, z_hist: Array, s_hist: Array, a_hist: Array) -> tuple[Array, Array]:
    """z_hist [T, N, D], s_hist [T, S], a_hist [T, A] -> (z_next [T, N, D], s_next [T, S] f32).

    z_next[t] predicts z_{t+1} from steps <= t; s_next[t] is s_{t+1} = s_t + a_t (+ state head).
    """
    T = z_hist.shape[0]
    _check_steps(cfg, T, "history")
    L = cfg.tokens_per_step
    x = jax.vmap(lambda z, s, a: _embed_step(params, z, s, a))(z_hist, s_hist, a_hist)  # [T, L, W]
    x = x.reshape(T * L, cfg.width)
    positions = jax.vmap(lambda t: step_positions(cfg, t))(jnp.arange(T)).reshape(T * L, 3)
    rope = nn.make_rope(positions, cfg.width // cfg.heads, cfg.rope_base)
    mask = block_causal_mask(cfg, T)
    for bp in params["blocks"]:
        x = nn.block(bp, x, num_heads=cfg.heads, mask=mask, rope=rope, attention_impl=cfg.attention_impl)
    h = x.reshape(T, L, cfg.width)
    z_next = _head_z(params, cfg, h[:, COND_TOKENS:], z_hist)  # [T, N, D]
    s_next = jax.vmap(lambda s, a, hs: _next_state(params, cfg, s, a, hs))(s_hist, a_hist, h[:, 1])  # [T, S]
    return z_next, s_next


def predict(params, cfg: WorldModelConfig, z_hist: Array, s_hist: Array, a_hist: Array) -> Array:
    """z_hist [T, N, D], s_hist [T, S], a_hist [T, A] -> z_next [T, N, D] (prediction of z_{t+1} at every t)."""
    return predict_full(params, cfg, z_hist, s_hist, a_hist)[0]


# --------------------------------------------------------------------------------------------------------------------
# Autoregressive rollout with a KV cache
# --------------------------------------------------------------------------------------------------------------------
def _cached_block(p, cfg: WorldModelConfig, x: Array, k_cache: Array, v_cache: Array, offset, key_ok: Array,
                  cos: Array, sin: Array) -> tuple[Array, Array, Array]:
    """One pre-norm block for one step's tokens x [L, W] against the cache [S, h, dh]. Same maths as nn.block."""
    Lq, d = x.shape
    nh = cfg.heads
    dh = d // nh
    pa = p["attn"]
    xn = nn.layer_norm(p["ln1"], x)
    q = nn.dense(pa["q"], xn).reshape(Lq, nh, dh)
    k = nn.dense(pa["k"], xn).reshape(Lq, nh, dh)
    v = nn.dense(pa["v"], xn).reshape(Lq, nh, dh)
    q = nn.apply_rope(q, cos, sin)
    k = nn.apply_rope(k, cos, sin)
    k_cache = jax.lax.dynamic_update_slice(k_cache, k.astype(k_cache.dtype), (offset, 0, 0))
    v_cache = jax.lax.dynamic_update_slice(v_cache, v.astype(v_cache.dtype), (offset, 0, 0))
    logits = jnp.einsum("lhd,shd->hls", q, k_cache).astype(jnp.float32) / math.sqrt(dh)  # [h, L, S]
    logits = jnp.where(key_ok[None, None, :], logits, jnp.finfo(jnp.float32).min)
    w = jax.nn.softmax(logits, axis=-1).astype(v_cache.dtype)
    att = jnp.einsum("hls,shd->lhd", w, v_cache).reshape(Lq, d)
    x = x + nn.dense(pa["o"], att)
    x = x + nn.mlp(p["mlp"], nn.layer_norm(p["ln2"], x))
    return x, k_cache, v_cache


def rollout_with_states(params, cfg: WorldModelConfig, z_t: Array, s_t: Array, u: Array,
                        states: Array | None = None) -> tuple[Array, Array]:
    """Imagine H steps of one candidate chunk.

    z_t [N, D], s_t [S], u [H, A] -> (z_hat [H, N, D] = z_{t+1..t+H}, s_hat [H, S] = s_{t+1..t+H}).
    ``states`` [H, S] (optional) replaces the propagated state fed at each step by given states s_{t..t+H-1}
    (used by the rollout loss, which conditions on the data's states as the reference does).
    """
    H = u.shape[0]
    _check_steps(cfg, H, "rollout")
    L = cfg.tokens_per_step
    S = H * L
    dt = _dtype(params)
    dh = cfg.width // cfg.heads
    caches = [(jnp.zeros((S, cfg.heads, dh), dt), jnp.zeros((S, cfg.heads, dh), dt)) for _ in params["blocks"]]
    key_step = jnp.arange(S) // L  # [S]
    feed_states = states is not None
    xs = (jnp.arange(H), u, states if feed_states else jnp.zeros((H, cfg.state_dim), jnp.float32))

    def step(carry, inp):
        z_cur, s_cur, caches = carry
        i, a_i, s_given = inp
        s_in = s_given if feed_states else s_cur
        x = _embed_step(params, z_cur, s_in, a_i)  # [L, W]
        cos, sin = nn.rope_tables(step_positions(cfg, i), dh, cfg.rope_base)
        key_ok = key_step <= i
        new_caches = []
        for bp, (kc, vc) in zip(params["blocks"], caches):
            x, kc, vc = _cached_block(bp, cfg, x, kc, vc, i * L, key_ok, cos, sin)
            new_caches.append((kc, vc))
        z_next = _head_z(params, cfg, x[COND_TOKENS:], z_cur).astype(dt)  # [N, D]
        s_next = _next_state(params, cfg, s_in, a_i, x[1])  # [S]
        return (z_next, s_next, new_caches), (z_next, s_next)

    init_carry = (z_t.astype(dt), s_t.astype(jnp.float32), caches)
    _, (z_hat, s_hat) = jax.lax.scan(step, init_carry, xs)
    return z_hat, s_hat


def rollout(params, cfg: WorldModelConfig, z_t: Array, s_t: Array, u: Array) -> Array:
    """z_t [N, D], s_t [S], u [H, A] -> z_hat [H, N, D] (z_{t+1..t+H}); one candidate, vmap over K at call sites."""
    return rollout_with_states(params, cfg, z_t, s_t, u)[0]


# --------------------------------------------------------------------------------------------------------------------
# Loss
# --------------------------------------------------------------------------------------------------------------------
def _l1(a: Array, b: Array) -> Array:
    return jnp.mean(jnp.abs(a.astype(jnp.float32) - b.astype(jnp.float32)))


def example_loss(params, cfg: WorldModelConfig, z: Array, s: Array, a: Array) -> tuple[Array, dict]:
    """One sequence: z [T+1, N, D], s [T+1, S], a [T, A] -> (scalar, metrics)."""
    T = a.shape[0]
    k = min(cfg.rollout_steps, T)
    z_tf, s_tf = predict_full(params, cfg, z[:-1], s[:-1], a)  # [T, N, D], [T, S]
    tf_loss = _l1(z_tf, z[1:])
    z_ar, _ = rollout_with_states(params, cfg, z[0], s[0], a[:k], states=s[:k])  # [k, N, D]
    ar_err = jnp.mean(jnp.abs(z_ar.astype(jnp.float32) - z[1 : k + 1].astype(jnp.float32)), axis=(1, 2))  # [k]
    ar_loss = ar_err.mean()
    total = jnp.zeros((), jnp.float32)
    if cfg.teacher_forcing:
        total = total + tf_loss
    if cfg.rollout_loss:
        total = total + ar_loss
    metrics = {"tf_loss": tf_loss, "rollout_loss": ar_loss, "rollout_err_last": ar_err[-1]}
    if cfg.state_head:
        state_loss = _l1(s_tf, s[1:])
        total = total + cfg.state_loss_weight * state_loss
        metrics["state_loss"] = state_loss
    metrics["loss"] = total
    return total, metrics


def loss(params, cfg: WorldModelConfig, batch: dict) -> tuple[Array, dict]:
    """batch {"z": [B, T+1, N, D], "s": [B, T+1, S], "a": [B, T, A]} -> (scalar f32, metrics of scalars).

    Metrics always report both tf_loss and rollout_loss (whichever the config trains on), plus the per-dimension std
    of the targets (``target_std_mean``/``target_std_min``) to watch for collapsed latents.
    """
    total, metrics = jax.vmap(lambda z, s, a: example_loss(params, cfg, z, s, a))(batch["z"], batch["s"], batch["a"])
    metrics = {name: v.mean() for name, v in metrics.items()}
    zt = batch["z"][:, 1:].astype(jnp.float32).reshape(-1, batch["z"].shape[-1])
    std = zt.std(axis=0)  # [D]
    metrics["target_std_mean"] = std.mean()
    metrics["target_std_min"] = std.min()
    return total.mean(), metrics
