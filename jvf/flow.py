"""Task-agnostic flow-matching prior over action chunks: p_theta(u | z_t, s_t).

Convention (the one jvf uses everywhere; keep to it):

    tau = 0 is NOISE, tau = 1 is DATA.
    u_tau = tau * u1 + (1 - tau) * u0,   u0 ~ N(0, I),  u1 = a (normalised) data chunk.
    target velocity  d u_tau / d tau = u1 - u0.
    Sampling integrates du/dtau = v_theta(u, tau | z, s) from tau = 0 (noise) to tau = 1 (data).

Units. The flow lives in NORMALISED action space: x = (u_raw - mean) / std, per action dimension, with the statistics
stored in the params pytree itself (``params["norm"]``) so they travel with the checkpoint. ``loss`` takes RAW chunks
and normalises them; ``sample`` / ``sample_guided`` return RAW chunks. The proprioceptive state s is normalised the
same way with ``params["norm"]["s_mean" / "s_std"]`` (identity until ``set_normalizer`` is given state statistics).
The statistics are never trained: ``loss`` reads them through ``stop_gradient`` (their gradient is exactly zero) and
``freeze_norm(tx)`` wraps an optax optimiser so that their update is exactly zero too (weight decay included).

The velocity field is a small transformer over the H action tokens (width W): each token is a linear embedding of
one action plus a learned position embedding plus a conditioning vector c = MLP([sin-emb(tau), Dense(s)]). Each layer
is  self-attention (adaLN: the pre-norm's shift/scale come from c) -> cross-attention to the patch tokens z [N, D]
(linearly projected to W, plus a learned token-position embedding) -> MLP (adaLN). The output head is a final adaLN
and a dense layer to m. There is deliberately NO instruction input: language only enters through the value function.

Guidance (Method B of the seed): u(tau + dtau) = u(tau) + v dtau + alpha(tau) g dtau, with g = grad_u Q(u) and Q the
scalar objective returned by ``guide_fn(u_raw [H, m], tau)`` (it sees RAW actions; larger is better). See
``sample_guided`` for how g is mapped into the normalised coordinates the sampler integrates in.

All functions are written for one example; vmap at the call site (``loss`` vmaps over its batch itself).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable

import jax
import jax.numpy as jnp

from jvf import nn

Array = jax.Array
Params = dict

_METHODS = ("euler", "midpoint")
_TIME_SAMPLING = ("uniform", "beta")
_GUIDE_SPACES = ("raw", "normalized")


# --------------------------------------------------------------------------------------------------------------------
# Config
# --------------------------------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class FlowConfig:
    """Static, hashable configuration of the flow prior (pass it as a static argument under jit)."""

    H: int = 10  # chunk length (action tokens)
    action_dim: int = 7  # m
    state_dim: int = 7  # proprioceptive state s_t
    z_tokens: int = 64  # N, patch tokens of the frozen encoder
    z_dim: int = 256  # D, width of the encoder's tokens
    width: int = 128  # W, transformer width
    depth: int = 4
    heads: int = 4
    mlp_ratio: float = 4.0
    # Training-time distribution of tau. "beta": openpi's Beta(1.5, 1), mapped to OUR time direction (see
    # ``sample_tau``) so that more samples land near NOISE (tau near 0). "uniform": tau ~ U(0, 1).
    time_sampling: str = "beta"

    def __post_init__(self):
        if self.time_sampling not in _TIME_SAMPLING:
            raise ValueError(f"time_sampling must be one of {_TIME_SAMPLING}, got {self.time_sampling!r}")
        if self.width % self.heads:
            raise ValueError(f"width {self.width} is not divisible by heads {self.heads}")
        if self.width % 2:
            raise ValueError("width must be even (sinusoidal time embedding)")


# --------------------------------------------------------------------------------------------------------------------
# Guidance-strength schedules
# --------------------------------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class AlphaSchedule:
    """alpha(tau) for guided sampling. Hashable, so it can be a static argument.

    kind "constant": alpha = scale.
    kind "linear":   alpha = scale * tau            (ramp from 0 at noise to scale at data), or scale * (1 - tau)
                     with ramp_up=False.
    kind "cosine":   alpha = scale * (1 - cos(pi * tau)) / 2   (smooth ramp up), or its mirror with ramp_up=False.
    """

    kind: str = "constant"
    scale: float = 1.0
    ramp_up: bool = True

    def __post_init__(self):
        if self.kind not in ("constant", "linear", "cosine"):
            raise ValueError(f"unknown alpha schedule kind {self.kind!r}")

    def __call__(self, tau: Array) -> Array:
        """tau [] -> alpha []."""
        tau = jnp.asarray(tau, jnp.float32)
        if self.kind == "constant":
            return jnp.full_like(tau, self.scale)
        r = tau if self.ramp_up else 1.0 - tau
        if self.kind == "linear":
            return self.scale * r
        return self.scale * 0.5 * (1.0 - jnp.cos(math.pi * r))


def _as_schedule(alpha_schedule: AlphaSchedule | Callable[[Array], Array] | float) -> Callable[[Array], Array]:
    if isinstance(alpha_schedule, (int, float)):
        return AlphaSchedule("constant", float(alpha_schedule))
    if not callable(alpha_schedule):
        raise TypeError("alpha_schedule must be an AlphaSchedule, a callable tau -> alpha, or a number")
    return alpha_schedule


# --------------------------------------------------------------------------------------------------------------------
# Normalisation statistics (live in params["norm"])
# --------------------------------------------------------------------------------------------------------------------
def fit_normalizer(u_dataset: Array, s_dataset: Array | None = None, *, min_std: float = 1e-3) -> dict:
    """Per-dimension mean/std over every axis but the last.

    u_dataset [..., m] (e.g. [num_chunks, H, m]); s_dataset [..., state_dim] optional.
    Returns {"mean": [m], "std": [m]} (+ {"s_mean": [state_dim], "s_std": [state_dim]} when s_dataset is given).
    std is floored at min_std so that constant dimensions do not blow up.
    """

    def stats(x):
        x = jnp.asarray(x, jnp.float32)
        x = x.reshape(-1, x.shape[-1])
        return x.mean(0), jnp.maximum(x.std(0), min_std)

    mean, std = stats(u_dataset)
    out = {"mean": mean, "std": std}
    if s_dataset is not None:
        out["s_mean"], out["s_std"] = stats(s_dataset)
    return out


def set_normalizer(params: Params, stats: dict) -> Params:
    """Return params with params["norm"] updated by ``stats`` (from ``fit_normalizer``). Shapes must match."""
    norm = dict(params["norm"])
    for k, v in stats.items():
        if k not in norm:
            raise KeyError(f"unknown normaliser entry {k!r}")
        v = jnp.asarray(v, jnp.float32)
        if v.shape != norm[k].shape:
            raise ValueError(f"norm[{k!r}] has shape {norm[k].shape}, got {v.shape}")
        norm[k] = v
    return {**params, "norm": norm}


def normalize(params: Params, u: Array) -> Array:
    """Raw actions u [..., m] -> normalised x [..., m]."""
    n = jax.lax.stop_gradient(params["norm"])
    return (u - n["mean"]) / n["std"]


def denormalize(params: Params, x: Array) -> Array:
    """Normalised x [..., m] -> raw actions u [..., m]."""
    n = jax.lax.stop_gradient(params["norm"])
    return x * n["std"] + n["mean"]


def param_labels(params: Params) -> dict:
    """optax labels: "frozen" for the params["norm"] subtree, "train" for everything else."""
    return {k: jax.tree.map(lambda _, k=k: "frozen" if k == "norm" else "train", v) for k, v in params.items()}


def freeze_norm(tx):
    """Wrap an optax GradientTransformation so the normalisation statistics get exactly zero updates."""
    import optax  # local import: the model itself needs only jax

    return optax.multi_transform({"train": tx, "frozen": optax.set_to_zero()}, param_labels)


# --------------------------------------------------------------------------------------------------------------------
# The velocity field
# --------------------------------------------------------------------------------------------------------------------
def _zeros_dense(d_in: int, d_out: int) -> Params:
    """A dense layer ({"w": [d_in, d_out], "b": [d_out]}, as nn.dense reads it) initialised to exactly zero."""
    return {"w": jnp.zeros((d_in, d_out), jnp.float32), "b": jnp.zeros((d_out,), jnp.float32)}


def _index_embedding(n: int, dim: int) -> Array:
    """Sin/cos features of the integer positions 0..n-1: [n, dim] (the initial value of a learned embedding)."""
    return nn.sinusoidal_embedding(jnp.arange(n, dtype=jnp.float32) / 1000.0, dim)  # nn scales t by 1000


def init(key: Array, cfg: FlowConfig) -> Params:
    """Random parameters; identity normaliser (mean 0, std 1) until ``set_normalizer``.

    Position embeddings start at sin/cos features of the index and adaLN modulations at zero (the network starts
    as a plain pre-norm transformer), so they need no random draws.
    """
    W, m = cfg.width, cfg.action_dim
    k_in, k_state, k_cond, k_zin, k_out, k_blocks = jax.random.split(key, 6)
    blocks = []
    for bk in jax.random.split(k_blocks, cfg.depth):
        k_self, k_cross, k_mlp = jax.random.split(bk, 3)
        blocks.append(
            {
                "mod": _zeros_dense(W, 4 * W),  # shift/scale of the self-attention and MLP pre-norms
                "self": nn.init_attention(k_self, W, cfg.heads),
                "ln_cross": nn.init_layer_norm(W),
                "cross": nn.init_attention(k_cross, W, cfg.heads, d_kv=W),
                "mlp": nn.init_mlp(k_mlp, [W, int(W * cfg.mlp_ratio), W], final_scale=0.5),
            }
        )
    return {
        "norm": {
            "mean": jnp.zeros((m,), jnp.float32),
            "std": jnp.ones((m,), jnp.float32),
            "s_mean": jnp.zeros((cfg.state_dim,), jnp.float32),
            "s_std": jnp.ones((cfg.state_dim,), jnp.float32),
        },
        "in": nn.init_dense(k_in, m, W),
        "pos": _index_embedding(cfg.H, W),  # [H, W], learned
        "state": nn.init_dense(k_state, cfg.state_dim, W),
        "cond": nn.init_mlp(k_cond, [2 * W, W, W]),
        "z_ln": nn.init_layer_norm(cfg.z_dim),
        "z_in": nn.init_dense(k_zin, cfg.z_dim, W),
        "z_pos": _index_embedding(cfg.z_tokens, W),  # [N, W], learned
        "blocks": blocks,
        "final_mod": _zeros_dense(W, 2 * W),
        "out": nn.init_dense(k_out, W, m, scale=0.1),
    }


def _modulate(x: Array, shift: Array, scale: Array) -> Array:
    """Affine-free LayerNorm of x [L, W], then x * (1 + scale[W]) + shift[W]."""
    return nn.layer_norm(None, x) * (1.0 + scale) + shift


def velocity(params: Params, cfg: FlowConfig, u_tau: Array, tau: Array, z: Array, s: Array) -> Array:
    """v_theta(u_tau, tau | z, s) for one example, in NORMALISED action units.

    u_tau [H, m] (normalised flow state), tau [] in [0, 1], z [N, D] encoder patch tokens, s [state_dim] RAW state
    (normalised here with params["norm"]). Returns [H, m].
    """
    H, m, W = cfg.H, cfg.action_dim, cfg.width
    if u_tau.shape != (H, m):
        raise ValueError(f"u_tau must be [{H}, {m}], got {u_tau.shape}")
    if z.shape != (cfg.z_tokens, cfg.z_dim):
        raise ValueError(f"z must be [{cfg.z_tokens}, {cfg.z_dim}], got {z.shape}")
    if s.shape != (cfg.state_dim,):
        raise ValueError(f"s must be [{cfg.state_dim}], got {s.shape}")
    norm = jax.lax.stop_gradient(params["norm"])
    s_n = (s - norm["s_mean"]) / norm["s_std"]  # [state_dim]

    t_emb = nn.sinusoidal_embedding(tau, W)  # [W]
    c = nn.mlp(params["cond"], jnp.concatenate([t_emb, nn.dense(params["state"], s_n)]))  # [W]
    c_act = jax.nn.silu(c)  # [W]

    ctx = nn.dense(params["z_in"], nn.layer_norm(params["z_ln"], z)) + params["z_pos"]  # [N, W]
    x = nn.dense(params["in"], u_tau) + params["pos"] + c[None]  # [H, W]
    for bp in params["blocks"]:
        sh1, sc1, sh2, sc2 = jnp.split(nn.dense(bp["mod"], c_act), 4)  # 4 x [W]
        x = x + nn.attention(bp["self"], _modulate(x, sh1, sc1), num_heads=cfg.heads)
        x = x + nn.attention(bp["cross"], nn.layer_norm(bp["ln_cross"], x), num_heads=cfg.heads, context=ctx)
        x = x + nn.mlp(bp["mlp"], _modulate(x, sh2, sc2))
    shf, scf = jnp.split(nn.dense(params["final_mod"], c_act), 2)  # 2 x [W]
    return nn.dense(params["out"], _modulate(x, shf, scf))  # [H, m]


# --------------------------------------------------------------------------------------------------------------------
# Training loss
# --------------------------------------------------------------------------------------------------------------------
def sample_tau(key: Array, cfg: FlowConfig, shape: tuple[int, ...] = ()) -> Array:
    """Training times tau [*shape] in OUR convention (tau=0 noise, tau=1 data).

    openpi (pi0) draws t ~ Beta(1.5, 1) * 0.999 + 0.001 with x_t = t * noise + (1 - t) * actions, i.e. ITS t=1 is
    noise, and Beta(1.5, 1) (density ~ t^0.5) puts more mass near ITS noise end. Our time runs the other way, so we
    use tau = 1 - t: tau = 0.999 * (1 - b), b ~ Beta(1.5, 1), i.e. tau ~ 0.999 * Beta(1, 1.5), density ~ (1-tau)^0.5,
    weighted toward NOISE (tau near 0), with tau in [0, 0.999] (the data end is never hit exactly, as in openpi).
    """
    if cfg.time_sampling == "uniform":
        return jax.random.uniform(key, shape, jnp.float32)
    # Beta(1.5, 1) has CDF t^1.5, so b = U^(2/3) is an exact inverse-CDF draw (cheaper to compile than
    # jax.random.beta's rejection sampler).
    b = jnp.power(jax.random.uniform(key, shape, jnp.float32), 2.0 / 3.0)
    return 0.999 * (1.0 - b)


def example_loss(
    params: Params, cfg: FlowConfig, u: Array, z: Array, s: Array, noise: Array, tau: Array
) -> Array:
    """Flow-matching loss of one example: mean over [H, m] of (v_theta(u_tau, tau) - (u1 - u0))^2.

    u [H, m] RAW chunk (normalised here: u1 = (u - mean) / std), z [N, D], s [state_dim] RAW, noise [H, m] (= u0),
    tau [] in [0, 1]. Returns [].
    """
    u1 = normalize(params, u)  # [H, m]
    u_tau = tau * u1 + (1.0 - tau) * noise  # [H, m]
    target = u1 - noise  # [H, m]
    v = velocity(params, cfg, u_tau, tau, z, s)  # [H, m]
    return jnp.mean(jnp.square(v - target))


def loss(params: Params, cfg: FlowConfig, batch: dict, key: Array) -> tuple[Array, dict]:
    """Mean flow-matching loss over a batch (vmapped inside).

    batch: {"u": [B, H, m] RAW chunks (normalised inside with params["norm"]; pass already-normalised chunks only
    with an identity normaliser), "z": [B, N, D], "s": [B, state_dim]}; optional "noise" [B, H, m] and "tau" [B]
    override the random draws (tests, reproducibility). key: one PRNG key (split into noise and tau keys).
    Returns (loss [], metrics {"loss", "tau_mean", "target_sq"}), the latter = mean((u1 - u0)^2), the loss of v == 0.
    """
    u = batch["u"]
    B = u.shape[0]
    noise_key, tau_key = jax.random.split(key)
    noise = batch.get("noise")
    if noise is None:
        noise = jax.random.normal(noise_key, (B, cfg.H, cfg.action_dim), jnp.float32)  # [B, H, m]
    tau = batch.get("tau")
    if tau is None:
        tau = sample_tau(tau_key, cfg, (B,))  # [B]
    per_example = jax.vmap(lambda ui, zi, si, ni, ti: example_loss(params, cfg, ui, zi, si, ni, ti))(
        u, batch["z"], batch["s"], noise, tau
    )  # [B]
    value = per_example.mean()
    target_sq = jnp.mean(jnp.square(normalize(params, u) - noise))
    return value, {"loss": value, "tau_mean": jnp.mean(tau), "target_sq": target_sq}


# --------------------------------------------------------------------------------------------------------------------
# ODE integration (tau: 0 -> 1 on the uniform grid tau_i = i / num_steps)
# --------------------------------------------------------------------------------------------------------------------
def _integrate(drift: Callable[[Array, Array], tuple[Array, Any]], x0: Array, num_steps: int, method: str):
    """Integrate dx/dtau = drift(x, tau)[0] from tau=0 to 1 in lax.scan.

    Returns (x1, aux) where aux is a tuple with one entry per drift evaluation of a step (1 for euler, 2 for
    midpoint), each stacked over steps [num_steps, ...].
    """
    if method not in _METHODS:
        raise ValueError(f"method must be one of {_METHODS}, got {method!r}")
    if not isinstance(num_steps, int) or num_steps < 1:
        raise ValueError(f"num_steps must be a positive Python int (static), got {num_steps!r}")
    dt = 1.0 / num_steps
    taus = jnp.arange(num_steps, dtype=jnp.float32) / num_steps  # [S]

    def step(x, tau):
        d1, aux1 = drift(x, tau)
        if method == "euler":
            return x + dt * d1, (aux1,)
        d2, aux2 = drift(x + 0.5 * dt * d1, tau + 0.5 * dt)
        return x + dt * d2, (aux1, aux2)

    return jax.lax.scan(step, x0, taus)


def integrate(
    velocity_fn: Callable[[Array, Array], Array], x0: Array, num_steps: int, method: str = "euler"
) -> Array:
    """Integrate dx/dtau = velocity_fn(x, tau) from tau=0 (x0) to tau=1. x0 [...] -> x1 [...]. num_steps static."""
    x1, _ = _integrate(lambda x, t: (velocity_fn(x, t), ()), x0, num_steps, method)
    return x1


def _initial_noise(cfg: FlowConfig, key: Array | None, noise: Array | None) -> Array:
    if noise is not None:
        if noise.shape != (cfg.H, cfg.action_dim):
            raise ValueError(f"noise must be [{cfg.H}, {cfg.action_dim}], got {noise.shape}")
        return noise.astype(jnp.float32)
    if key is None:
        raise ValueError("pass a key or noise")
    return jax.random.normal(key, (cfg.H, cfg.action_dim), jnp.float32)


def sample(
    params: Params,
    cfg: FlowConfig,
    key: Array | None,
    z: Array,
    s: Array,
    num_steps: int,
    *,
    noise: Array | None = None,
    method: str = "euler",
) -> Array:
    """Draw one chunk: u(0) = noise ~ N(0, I) (normalised units), integrate the learned field to tau = 1.

    key (ignored when noise [H, m] is given), z [N, D], s [state_dim] RAW; num_steps and method static.
    Returns u [H, m] in RAW action units. vmap over keys (or noise) for K candidates.
    """
    x0 = _initial_noise(cfg, key, noise)  # [H, m]
    x1 = integrate(lambda x, t: velocity(params, cfg, x, t, z, s), x0, num_steps, method)
    return denormalize(params, x1)


# --------------------------------------------------------------------------------------------------------------------
# Guided sampling (Method B)
# --------------------------------------------------------------------------------------------------------------------
def sample_guided(
    params: Params,
    cfg: FlowConfig,
    key: Array | None,
    z: Array,
    s: Array,
    num_steps: int,
    guide_fn: Callable[[Array, Array], Array],
    alpha_schedule: AlphaSchedule | Callable[[Array], Array] | float,
    *,
    noise: Array | None = None,
    at_clean_estimate: bool = False,
    method: str = "euler",
    space: str = "raw",
) -> tuple[Array, dict]:
    """Gradient-guided sampling: u(tau + dtau) = u(tau) + v dtau + alpha(tau) g dtau (euler; midpoint applies the same
    guided drift v + alpha g at both stages).

    guide_fn(u_raw [H, m], tau []) -> [] is the objective Q (higher is better); it always sees RAW actions. We take
    jax.grad of it w.r.t. the chunk only (never w.r.t. params, z or s).
      at_clean_estimate=False: Q is evaluated at the current point u_tau.
      at_clean_estimate=True:  Q is evaluated at the clean estimate u1_hat = u_tau + (1 - tau) v(u_tau, tau), and the
                               gradient w.r.t. u_tau flows through v (one extra backward pass through the network).
    Units: the sampler integrates x = (u_raw - mean) / std. g is the gradient of Q w.r.t. the RAW point
    u_raw_tau = mean + std * x (chain rule: g = dQ/dx / std).
      space="raw" (default): the guidance step is taken in raw units, i.e. u_raw += alpha g dtau exactly, which in
                             normalised coordinates is x += alpha (g / std) dtau. alpha therefore has raw units.
      space="normalized":    the step is the gradient in normalised coordinates, x += alpha (dQ/dx) dtau
                             = alpha (std * g) dtau (in raw units u_raw += alpha std^2 g dtau).
    A step whose gradient has any non-finite entry uses g = 0 for that step (the whole chunk's gradient), and is
    counted in info.

    key (ignored when noise [H, m] is given), z [N, D], s [state_dim] RAW; num_steps, method, at_clean_estimate, space,
    guide_fn and alpha_schedule static (hashable). Returns (u [H, m] RAW, info) with, per step i at tau_i = i / S
    (for midpoint: the first stage of the step):
      info["u_tau"]  [S, H, m]  raw point the step starts from,
      info["grad"]   [S, H, m]  g used (raw units, zeroed where non-finite),
      info["q"]      [S]        Q at the evaluation point,
      info["alpha"]  [S]        alpha(tau_i),
      info["nonfinite"] [S] bool (any stage of the step), info["num_nonfinite"] [] int32.
    """
    if space not in _GUIDE_SPACES:
        raise ValueError(f"space must be one of {_GUIDE_SPACES}, got {space!r}")
    alpha_fn = _as_schedule(alpha_schedule)
    norm = jax.lax.stop_gradient(params["norm"])
    std = norm["std"]

    def drift(x, tau):
        def objective(x_):
            v_ = velocity(params, cfg, x_, tau, z, s)  # [H, m]
            point = x_ + (1.0 - tau) * v_ if at_clean_estimate else x_
            return guide_fn(denormalize(params, point), tau), v_

        if at_clean_estimate:
            (q, v), g_x = jax.value_and_grad(objective, has_aux=True)(x)  # g_x = dQ/dx [H, m]
        else:
            v = velocity(params, cfg, x, tau, z, s)
            q, g_x = jax.value_and_grad(lambda x_: guide_fn(denormalize(params, x_), tau))(x)
        ok = jnp.all(jnp.isfinite(g_x))
        g_x = jnp.where(ok, g_x, 0.0)
        g_raw = g_x / std  # dQ/du_raw [H, m]
        alpha = alpha_fn(tau)
        step_dir = g_raw / std if space == "raw" else g_x  # guidance direction in normalised coordinates
        aux = {"u_tau": denormalize(params, x), "grad": g_raw, "q": q, "alpha": alpha, "nonfinite": ~ok}
        return v + alpha * step_dir, aux

    x0 = _initial_noise(cfg, key, noise)
    x1, stages = _integrate(drift, x0, num_steps, method)
    info = dict(stages[0])
    nonfinite = stages[0]["nonfinite"]
    for st in stages[1:]:
        nonfinite = nonfinite | st["nonfinite"]
    info["nonfinite"] = nonfinite
    info["num_nonfinite"] = jnp.sum(nonfinite.astype(jnp.int32))
    return denormalize(params, x1), info
