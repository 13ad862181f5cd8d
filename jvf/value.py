"""Language-conditioned value heads V_psi(z, c), r_psi(z, c), Q_psi(z, s, u, c) and their losses (seed sections 2.3, 4).

Only this module reads language. Its inputs:

* ``z``  [N, D]  latent patch tokens: from the frozen encoder, or *predicted* by the world model. Nothing here assumes
  real latents; tokens pass through an affine-free layer norm first, so imagined latents with drifted scale are
  scored on the same footing.
* ``c``  [text_dim]  a MiniLM instruction embedding (unit norm, produced by ``jvf.language``).
* ``s``  [state_dim]  proprio state.
* ``u``  [H, action_dim]  an action chunk.

Architecture of one ensemble member::

    tokens  = LN(dense(LN0(z)) + pos)                                  # [N, W]
    # trunk "attention" (default):
    queries = learned [Q, W] + dense(LN(c)).reshape(Q, W)              # instruction-conditioned queries
    pooled  = queries + attention(LN(queries), context=tokens)         # jvf.nn.attention, cross-attention pooling
    pooled  = pooled + mlp(LN(pooled))                                 # [Q, W]
    feat    = LN(concat(pooled.flatten(), dense(LN(c))))               # [(Q + 1) W]   the shared trunk
    # trunk "film_max": every token modulated by the instruction, the same MLP on each, max- and mean-pooled
    h       = tokens * (1 + gamma(c)) + beta(c)                        # [N, W]   FiLM, (gamma, beta) = dense(LN(c))
    h       = h + mlp(LN(h))                                           # [N, W]
    feat    = LN(concat(max_n h, mean_n h, dense(LN(c))))              # [3 W]
    V = value_head(feat); r = reward_head(feat)                        # scalars
    Q = q_head(concat(feat, dense(s), dense(u_i) for i in 1..H))       # scalar

All three heads output raw real numbers ("logits"). V is trained as a success logit (BCE), r as a per-step event
logit (BCE, optional), Q as a regression / Bradley-Terry score.

Ensemble. ``init`` returns E members stacked along a leading axis of every leaf; ``value``/``reward``/``q_value``
evaluate all members with ``jax.vmap`` and return per-member outputs ``[E]``. ``ensemble_stats`` gives
(mean, std) across members; the std is the disagreement used as an uncertainty signal.

What planners maximise:

* ``score(params, cfg, z, c)`` = mean over members of the V logit, minus ``cfg.score_pessimism`` x their std
  (default 0). Higher is better. It is the terminal-success objective of seed 2.3 (J = -score). The logit, not the
  probability, is averaged: it is monotone in each member's success probability, does not saturate, and so keeps
  useful gradients for guided sampling.
* ``trajectory_score(params, cfg, z_hat, c)`` = sum_{i=1..T} gamma^{i-1} r(z_hat_i) + gamma^T V(z_hat_T), averaged
  over members (minus ``score_pessimism`` x std). With ``cfg.td_space == "prob"`` (default) r and V enter as
  probabilities (sigmoids of their logits), so the score is a bounded discounted count of predicted reward events
  plus the terminal success probability; with ``"logit"`` they enter raw. Higher is better (CEM's J = -score).
  The TD target of ``td_loss`` uses exactly this quantity, so Q and the trajectory score live in the same units.

Losses (each batch-level; all take batches with a leading B axis and average over members). Every loss accepts an
optional bootstrap mask ``batch["mask"]`` [E, B] of per-member example weights (e.g. Poisson/Bernoulli bootstrap):

* ``bce_loss``    {"z": [B,N,D], "c": [B,text_dim], "y": [B]}                     V success classification (4.1)
* ``reward_loss`` {"z": [B,N,D], "c": [B,text_dim], "y": [B]}                     r per-step event classification
* ``rank_loss``   {"z","s","c","u_pos","u_neg"} for Q, or {"z_pos","z_neg","c"} for V   preferences (4.2)
* ``v_listwise_loss`` {"z": [B,N,D], "c": [B,J,text_dim], "y": [B,J]}   a state's succeeding instructions beat
  the scene's others, listwise (4.2)
* ``td_loss``     {"z","s","u","c", "z_hat": [B,T',N,D] (T' >= td_horizon)} or a ``rollout_fn``   TD of Q (4.3)
* ``v_td_components`` {"z": [B,N,D], "c", "z_hat": [B,T',N,D]}   TD of V along imagined rollouts (4.3), see below
* ``loss``        the weighted sum of the above selected by the config's weights.

``v_rank_loss`` pairs may also carry their own instruction per side (``c_pos`` / ``c_neg`` instead of one ``c``):
(z+, c+) beats (z-, c-), e.g. the same state under its succeeding vs a failing instruction.

TD of V. ``td_components`` trains Q against Sigma gamma^{i-1} r + gamma^T V with V frozen in the target, so nothing
there trains V. ``v_td_components`` bootstraps V itself through world-model rollouts: V's sigmoid is read as the
(1 - gamma)-normalised discounted success occupancy under the data's actions,
    sigma(V(z_t)) ~= (1 - gamma) sum_{i=1..T} gamma^{i-1} sigma(r(z_hat_{t+i})) + gamma^T sigma(V(z_hat_{t+T})),
i.e. the probability that the state at a Geometric(1 - gamma) future time is a success. It lies in [0, 1], so V
stays a logit, and the target is taken in probability space whatever ``td_space`` says. With r a per-step success
classifier, its fixed point is 1 in absorbing success states, gamma^k-ish k steps before success and 0 under an
instruction that never succeeds. Targets are ensemble-pessimistic (mean - td_pessimism * std, clipped to [0, 1]),
gradient-stopped, and use the short ``td_horizon``; V is trained with the sigmoid cross-entropy against them at every
position of the rollout that has td_horizon imagined steps after it (position 0 is the real latent).
"""

from __future__ import annotations

import dataclasses
import math
import typing
from typing import Callable

import jax
import jax.numpy as jnp
import optax

from jvf import nn

Array = jax.Array
Params = dict

_TD_SPACES = ("prob", "logit")
_TRUNKS = ("attention", "film_max")


# --------------------------------------------------------------------------------------------------------------------
# Config
# --------------------------------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class ValueConfig:
    """Static, hashable configuration of the value ensemble and its objectives."""

    # Fields added after checkpoints existed, with the value a checkpoint without them implies (jvf.checkpoint).
    FIELDS_ADDED_LATER: typing.ClassVar[dict] = {"trunk": "attention"}

    # Inputs.
    num_tokens: int = 64  # N latent patch tokens
    token_dim: int = 256  # D latent width
    text_dim: int = 384  # MiniLM embedding width
    state_dim: int = 7  # proprio s
    action_dim: int = 7  # m
    horizon: int = 8  # H, chunk length seen by Q
    # Trunk / heads.
    trunk: str = "attention"  # "attention" (instruction-queried pooling) or "film_max" (per-token FiLM, max-pooled)
    width: int = 128  # W
    heads: int = 4  # attention heads in the pooling layer
    num_queries: int = 4  # Q learned query tokens
    head_hidden: int = 256  # hidden width of the V / r / Q MLP heads
    action_embed: int = 32  # per-step embedding width of u inside the Q head
    ensemble_size: int = 5  # E >= 3
    # Objective weights (a weight of 0 switches the objective off in ``loss``).
    bce_weight: float = 1.0
    reward_weight: float = 0.0
    q_rank_weight: float = 0.0
    v_rank_weight: float = 0.0
    td_weight: float = 0.0
    # TD through the world model.
    gamma: float = 0.95
    td_horizon: int = 4  # T <= H imagined steps used in the target (short horizons limit value hacking)
    td_space: str = "prob"  # "prob": r and V enter targets/scores as sigmoids; "logit": raw
    td_pessimism: float = 1.0  # lambda: bootstrap target = ensemble mean - lambda * ensemble std
    cql_weight: float = 1.0  # conservative penalty weight inside td_loss
    cql_num_samples: int = 8  # M random chunks per example
    cql_temperature: float = 1.0  # tau of the soft maximum over random chunks
    cql_action_bound: float = 1.0  # random chunks ~ Uniform[-bound, bound]^{H x m}
    # Planning.
    score_pessimism: float = 0.0  # score = mean - score_pessimism * std

    def __post_init__(self):
        if self.ensemble_size < 3:
            raise ValueError(f"ensemble_size must be >= 3, got {self.ensemble_size}")
        if self.width % self.heads:
            raise ValueError(f"width {self.width} is not divisible by heads {self.heads}")
        if not 1 <= self.td_horizon <= self.horizon:
            raise ValueError(f"td_horizon must be in [1, horizon={self.horizon}], got {self.td_horizon}")
        if self.trunk not in _TRUNKS:
            raise ValueError(f"trunk must be one of {_TRUNKS}, got {self.trunk!r}")
        if self.td_space not in _TD_SPACES:
            raise ValueError(f"td_space must be one of {_TD_SPACES}, got {self.td_space!r}")
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"gamma must be in (0, 1], got {self.gamma}")
        if self.cql_num_samples < 1 or self.cql_temperature <= 0.0:
            raise ValueError("cql_num_samples must be >= 1 and cql_temperature > 0")

    @property
    def feature_dim(self) -> int:
        """Width of the trunk feature vector: (num_queries + 1) * width, or 3 * width for the film_max trunk."""
        return 3 * self.width if self.trunk == "film_max" else (self.num_queries + 1) * self.width


# --------------------------------------------------------------------------------------------------------------------
# Init
# --------------------------------------------------------------------------------------------------------------------
def _weight_shapes(cfg: ValueConfig) -> dict[str, tuple[int, int]]:
    """Every dense weight of one member, by name: (d_in, d_out)."""
    W, F, hid = cfg.width, cfg.feature_dim, cfg.head_hidden
    q_in = F + W + cfg.horizon * cfg.action_embed
    if cfg.trunk == "film_max":
        text, pool = {"film": (cfg.text_dim, 2 * W)}, {}
    else:  # (this order fixes the attention trunk's init draw; keep it)
        text, pool = {"text_q": (cfg.text_dim, cfg.num_queries * W)}, {f"pool.{k}": (W, W) for k in "qkvo"}
    return {
        "tok": (cfg.token_dim, W),
        **text,
        "text_c": (cfg.text_dim, W),
        **pool,
        "pool_mlp.0": (W, 2 * W),
        "pool_mlp.1": (2 * W, W),
        "value.0": (F, hid),
        "value.1": (hid, 1),
        "reward.0": (F, hid),
        "reward.1": (hid, 1),
        "q_s": (cfg.state_dim, W),
        "q_u": (cfg.action_dim, cfg.action_embed),
        "q.0": (q_in, hid),
        "q.1": (hid, hid),
        "q.2": (hid, 1),
    }


# Output-layer scales (fan-in std is scale / sqrt(d_in), as in jvf.nn.init_dense); 1.0 for the rest.
_WEIGHT_SCALES = {"pool.o": 0.5, "pool_mlp.1": 0.5, "film": 0.5, "value.1": 0.1, "reward.1": 0.1, "q.2": 0.1}


def init_member(key: Array, cfg: ValueConfig) -> Params:
    """Parameters of one ensemble member (no leading axis), in the layout of jvf.nn's dense/attention/mlp.

    Weights are truncated-normal fan-in (as ``jvf.nn.init_dense``), but all of them are cut from ONE random draw:
    each ``jax.random`` call inlines a full threefry hash into the program, and two dozen of them made the init
    program take tens of seconds to compile on a small CPU.
    """
    W = cfg.width
    shapes = _weight_shapes(cfg)
    sizes = [a * b for a, b in shapes.values()]
    n_w = sum(sizes)
    n_pos = cfg.num_tokens * W
    n_q = 0 if cfg.trunk == "film_max" else cfg.num_queries * W
    flat = jax.random.truncated_normal(key, -2.0, 2.0, (n_w + n_pos + n_q,), jnp.float32)
    w, offset = {}, 0
    for (name, (d_in, d_out)), size in zip(shapes.items(), sizes):
        std = _WEIGHT_SCALES.get(name, 1.0) / math.sqrt(d_in)
        w[name] = {"w": std * flat[offset : offset + size].reshape(d_in, d_out), "b": jnp.zeros((d_out,), jnp.float32)}
        offset += size
    pos = 0.02 * flat[n_w : n_w + n_pos].reshape(cfg.num_tokens, W)

    def mlp_layers(prefix, n):
        return {"layers": [w[f"{prefix}.{i}"] for i in range(n)]}

    if cfg.trunk == "film_max":
        trunk = {"film": w["film"]}
    else:
        trunk = {"text_q": w["text_q"], "queries": 0.02 * flat[n_w + n_pos :].reshape(cfg.num_queries, W),
                 "ln_q": nn.init_layer_norm(W), "pool": {k: w[f"pool.{k}"] for k in "qkvo"}}
    return {
        "tok": w["tok"],
        "pos": pos,
        "ln_tok": nn.init_layer_norm(W),
        "ln_text": nn.init_layer_norm(cfg.text_dim),
        "text_c": w["text_c"],
        **trunk,
        "ln_mlp": nn.init_layer_norm(W),
        "pool_mlp": mlp_layers("pool_mlp", 2),
        "ln_feat": nn.init_layer_norm(cfg.feature_dim),
        "value": mlp_layers("value", 2),
        "reward": mlp_layers("reward", 2),
        "q_s": w["q_s"],
        "q_u": w["q_u"],
        "q": mlp_layers("q", 3),
    }


def init(key: Array, cfg: ValueConfig) -> Params:
    """Stacked ensemble: every leaf gets a leading axis of size cfg.ensemble_size (one independent init each)."""
    member_keys = jax.random.split(key, cfg.ensemble_size)  # [E, 2]
    return jax.vmap(lambda k: init_member(k, cfg))(member_keys)


# --------------------------------------------------------------------------------------------------------------------
# One member
# --------------------------------------------------------------------------------------------------------------------
def features(p: Params, cfg: ValueConfig, z: Array, c: Array) -> Array:
    """One member's trunk: z [N, D], c [text_dim] -> feat [(Q + 1) * W]."""
    W = cfg.width
    tokens = nn.dense(p["tok"], nn.layer_norm(None, z)) + p["pos"]  # [N, W]
    tokens = nn.layer_norm(p["ln_tok"], tokens)
    c_n = nn.layer_norm(p["ln_text"], c)  # [text_dim], unit-norm c -> unit-variance entries
    if cfg.trunk == "film_max":
        # Every token is modulated by the instruction and transformed by the same MLP, then max-pooled: the
        # evidence for "this instruction is fulfilled" must be found in some token (a local patch), with weights
        # shared across positions, instead of in a pooled summary of the whole scene.
        gb = nn.dense(p["film"], c_n)  # [2W]
        h = tokens * (1.0 + gb[:W]) + gb[W:]  # [N, W]
        h = h + nn.mlp(p["pool_mlp"], nn.layer_norm(p["ln_mlp"], h))  # [N, W]
        feat = jnp.concatenate([h.max(axis=0), h.mean(axis=0), nn.dense(p["text_c"], c_n)])  # [3W]
        return nn.layer_norm(p["ln_feat"], feat)
    q = p["queries"] + nn.dense(p["text_q"], c_n).reshape(cfg.num_queries, W)  # [Q, W]
    q = q + nn.attention(p["pool"], nn.layer_norm(p["ln_q"], q), num_heads=cfg.heads, context=tokens)
    q = q + nn.mlp(p["pool_mlp"], nn.layer_norm(p["ln_mlp"], q))  # [Q, W]
    feat = jnp.concatenate([q.reshape(-1), nn.dense(p["text_c"], c_n)])  # [(Q + 1) W]
    return nn.layer_norm(p["ln_feat"], feat)


def _scalar_head(p: Params, feat: Array) -> Array:
    """MLP head [..., F] -> [...]."""
    return nn.mlp(p, feat)[..., 0]


def q_head(p: Params, cfg: ValueConfig, feat: Array, s: Array, u: Array) -> Array:
    """One member's Q head on precomputed trunk features: feat [F], s [state_dim], u [H, m] -> scalar."""
    u_emb = nn.dense(p["q_u"], u).reshape(-1)  # [H * action_embed]
    x = jnp.concatenate([feat, nn.dense(p["q_s"], s), u_emb])
    return _scalar_head(p["q"], x)


def member_value(p: Params, cfg: ValueConfig, z: Array, c: Array) -> Array:
    """One member: z [N, D], c [text_dim] -> V logit []."""
    return _scalar_head(p["value"], features(p, cfg, z, c))


def member_reward(p: Params, cfg: ValueConfig, z: Array, c: Array) -> Array:
    """One member: z [N, D], c [text_dim] -> r logit []."""
    return _scalar_head(p["reward"], features(p, cfg, z, c))


def member_q_value(p: Params, cfg: ValueConfig, z: Array, s: Array, u: Array, c: Array) -> Array:
    """One member: z [N, D], s [state_dim], u [H, m], c [text_dim] -> Q []."""
    return q_head(p, cfg, features(p, cfg, z, c), s, u)


def _to_space(cfg: ValueConfig, x: Array) -> Array:
    return jax.nn.sigmoid(x) if cfg.td_space == "prob" else x


def _discounts(cfg: ValueConfig, T: int) -> Array:
    return cfg.gamma ** jnp.arange(T, dtype=jnp.float32)  # [T]: gamma^{i-1}, i = 1..T


def member_trajectory_return(p: Params, cfg: ValueConfig, z_hat: Array, c: Array) -> Array:
    """One member: z_hat [T, N, D] imagined latents z_hat_{t+1..t+T}, c -> sum gamma^{i-1} r_i + gamma^T V_T []."""
    T = z_hat.shape[0]
    feat = jax.vmap(lambda zi: features(p, cfg, zi, c))(z_hat)  # [T, F]
    r = _to_space(cfg, _scalar_head(p["reward"], feat))  # [T]
    v_T = _to_space(cfg, _scalar_head(p["value"], feat[-1]))  # []
    return jnp.sum(_discounts(cfg, T) * r) + cfg.gamma**T * v_T


# --------------------------------------------------------------------------------------------------------------------
# Ensemble API (one example; vmap at call sites for batches or K candidates)
# --------------------------------------------------------------------------------------------------------------------
def value(params: Params, cfg: ValueConfig, z: Array, c: Array) -> Array:
    """z [N, D], c [text_dim] -> per-member V logits [E]."""
    return jax.vmap(lambda p: member_value(p, cfg, z, c))(params)


def reward(params: Params, cfg: ValueConfig, z: Array, c: Array) -> Array:
    """z [N, D], c [text_dim] -> per-member r logits [E]."""
    return jax.vmap(lambda p: member_reward(p, cfg, z, c))(params)


def q_value(params: Params, cfg: ValueConfig, z: Array, s: Array, u: Array, c: Array) -> Array:
    """z [N, D], s [state_dim], u [H, m], c [text_dim] -> per-member Q [E]."""
    return jax.vmap(lambda p: member_q_value(p, cfg, z, s, u, c))(params)


def trajectory_returns(params: Params, cfg: ValueConfig, z_hat: Array, c: Array) -> Array:
    """z_hat [T, N, D], c [text_dim] -> per-member sum_{i=1..T} gamma^{i-1} r_i + gamma^T V_T, shape [E]."""
    return jax.vmap(lambda p: member_trajectory_return(p, cfg, z_hat, c))(params)


def ensemble_stats(x: Array) -> tuple[Array, Array]:
    """x [E, ...] -> (mean [...], std [...]) across members (population std: the ensemble disagreement)."""
    return jnp.mean(x, axis=0), jnp.std(x, axis=0)


def _pessimistic(x: Array, lam: float) -> Array:
    mean, std = ensemble_stats(x)
    return mean - lam * std if lam else mean


def score(params: Params, cfg: ValueConfig, z: Array, c: Array) -> Array:
    """z [N, D], c [text_dim] -> scalar to MAXIMISE: mean V logit over members - score_pessimism * std."""
    return _pessimistic(value(params, cfg, z, c), cfg.score_pessimism)


def trajectory_score(params: Params, cfg: ValueConfig, z_hat: Array, c: Array) -> Array:
    """z_hat [T, N, D], c [text_dim] -> scalar to MAXIMISE: mean over members of sum gamma^{i-1} r + gamma^T V,
    minus score_pessimism * std. (CEM minimises J = -trajectory_score.)"""
    return _pessimistic(trajectory_returns(params, cfg, z_hat, c), cfg.score_pessimism)


# --------------------------------------------------------------------------------------------------------------------
# Losses
# --------------------------------------------------------------------------------------------------------------------
def _member_mean(per_example: Array, mask: Array | None) -> Array:
    """per_example [E, B] -> scalar: per-member (masked) mean over the batch, then the mean over members."""
    if mask is None:
        return jnp.mean(per_example)
    mask = jnp.asarray(mask, per_example.dtype)
    per_member = jnp.sum(mask * per_example, axis=1) / jnp.maximum(jnp.sum(mask, axis=1), 1e-6)  # [E]
    return jnp.mean(per_member)


def _batched(fn: Callable, *in_axes) -> Callable:
    """vmap an ensemble function (returning [E]) over a batch and put members first: -> [E, B]."""
    vfn = jax.vmap(fn, in_axes=in_axes)
    return lambda *args: jnp.moveaxis(vfn(*args), 0, 1)


def bce_loss(params: Params, cfg: ValueConfig, batch: dict) -> Array:
    """Success BCE on V logits (seed 4.1).

    batch: z [B, N, D], c [B, text_dim], y [B] in {0, 1} (soft labels in [0, 1] also work), optional mask [E, B].
    Returns the scalar mean over members of each member's (masked) batch-mean BCE.
    """
    logits = _batched(lambda z, c: value(params, cfg, z, c), 0, 0)(batch["z"], batch["c"])  # [E, B]
    y = jnp.broadcast_to(jnp.asarray(batch["y"], logits.dtype), logits.shape)
    return _member_mean(optax.sigmoid_binary_cross_entropy(logits, y), batch.get("mask"))


def reward_loss(params: Params, cfg: ValueConfig, batch: dict) -> Array:
    """Per-step event BCE on r logits. batch as in ``bce_loss`` with y [B] the per-step reward label in [0, 1]."""
    logits = _batched(lambda z, c: reward(params, cfg, z, c), 0, 0)(batch["z"], batch["c"])  # [E, B]
    y = jnp.broadcast_to(jnp.asarray(batch["y"], logits.dtype), logits.shape)
    return _member_mean(optax.sigmoid_binary_cross_entropy(logits, y), batch.get("mask"))


def q_rank_loss(params: Params, cfg: ValueConfig, batch: dict) -> Array:
    """Chunk preference loss -log sigmoid(Q(u+) - Q(u-)) (seed 4.2).

    batch: z [B, N, D], s [B, state_dim], c [B, text_dim], u_pos [B, H, m], u_neg [B, H, m], optional mask [E, B].
    """

    def one(z, s, c, u_pos, u_neg):  # -> [E]
        def member(p):
            feat = features(p, cfg, z, c)  # trunk once, two heads
            return q_head(p, cfg, feat, s, u_pos) - q_head(p, cfg, feat, s, u_neg)

        return jax.vmap(member)(params)

    diff = _batched(one, 0, 0, 0, 0, 0)(batch["z"], batch["s"], batch["c"], batch["u_pos"], batch["u_neg"])
    return _member_mean(-jax.nn.log_sigmoid(diff), batch.get("mask"))


def v_rank_loss(params: Params, cfg: ValueConfig, batch: dict) -> Array:
    """State preference loss -log sigmoid(V(z+, c+) - V(z-, c-)) ("later step of a success beats an earlier one",
    "success beats failure", "in a success state its instruction beats a failing one").

    batch: z_pos [B, N, D], z_neg [B, N, D], and either c [B, text_dim] (both sides) or c_pos, c_neg [B, text_dim];
    optional mask [E, B] (per-member pair weights; a pair of weight 0 is ignored).
    """
    v = _batched(lambda z, c: value(params, cfg, z, c), 0, 0)
    c_pos = batch["c_pos"] if "c_pos" in batch else batch["c"]
    c_neg = batch["c_neg"] if "c_neg" in batch else batch["c"]
    diff = v(batch["z_pos"], c_pos) - v(batch["z_neg"], c_neg)  # [E, B]
    return _member_mean(-jax.nn.log_sigmoid(diff), batch.get("mask"))


def instruction_logits(params: Params, cfg: ValueConfig, z: Array, cs: Array) -> Array:
    """V logits of each state under each of its J instructions: z [B, N, D], cs [B, J, text_dim] -> [E, B, J].

    The state's tokens enter once per state (their projection is shared by its J instructions), so this is cheaper
    than scoring B * J repeated (z, c) pairs."""
    return _batched(lambda z, cs: jax.vmap(lambda c: value(params, cfg, z, c), out_axes=1)(cs), 0, 0)(z, cs)


def _listwise_from_logits(logits: Array, y: Array, mask: Array | None) -> Array:
    """logits [E, B, J], y [B, J] -> the listwise loss of ``v_listwise_loss`` (rows without a success skipped)."""
    pos = jnp.asarray(y) > 0.5  # [B, J]
    per = jax.nn.logsumexp(logits, -1) - jax.nn.logsumexp(jnp.where(pos[None], logits, -jnp.inf), -1)  # [E, B]
    has = jnp.broadcast_to(pos.any(-1)[None], per.shape)
    mask = has if mask is None else jnp.asarray(mask) * has
    return _member_mean(jnp.where(has, per, 0.0), mask)


def v_listwise_loss(params: Params, cfg: ValueConfig, batch: dict) -> Array:
    """Listwise instruction preference in a state: the instructions that succeed there beat all the scene's others
    at once, -log sum_{j: y_j} softmax_j V(z, c_j), the softmax taken over the J instructions (with one success per
    state it is the J-way form of "its instruction beats a failing one", every wrong-colour distractor included).

    batch: z [B, N, D], c [B, J, text_dim], y [B, J] in {0, 1} (rows without a success are skipped), optional
    mask [E, B]. Returns the scalar mean over members of each member's (masked) batch mean.
    """
    logits = instruction_logits(params, cfg, batch["z"], batch["c"])  # [E, B, J]
    return _listwise_from_logits(logits, batch["y"], batch.get("mask"))


def instruction_grid_losses(params: Params, cfg: ValueConfig, batch: dict) -> tuple[Array, Array]:
    """Success BCE on every (state, instruction) pair and the listwise loss, from ONE pass of the logits.

    batch: z [B, N, D], c [B, J, text_dim], y [B, J] in {0, 1}, optional mask [E, B] (per-member state weights, as
    in ``v_listwise_loss``; every instruction of a state takes its state's weight). Returns (bce, listwise), equal to
    ``bce_loss`` on the B * J flattened pairs (state-major) and ``v_listwise_loss`` on the batch (up to float
    summation order).
    """
    logits = instruction_logits(params, cfg, batch["z"], batch["c"])  # [E, B, J]
    E, B, J = logits.shape
    y = jnp.broadcast_to(jnp.asarray(batch["y"], logits.dtype)[None], logits.shape)
    mask = batch.get("mask")
    flat_mask = None if mask is None else jnp.repeat(jnp.asarray(mask), J, axis=1)  # [E, B * J]
    bce = _member_mean(optax.sigmoid_binary_cross_entropy(logits, y).reshape(E, B * J), flat_mask)
    return bce, _listwise_from_logits(logits, batch["y"], mask)


def rank_loss(params: Params, cfg: ValueConfig, batch: dict) -> Array:
    """Preference loss; dispatches on the batch keys: {"u_pos", "u_neg", ...} -> Q ranking, {"z_pos", "z_neg", "c"}
    -> V ranking. See ``q_rank_loss`` / ``v_rank_loss``."""
    if "u_pos" in batch:
        return q_rank_loss(params, cfg, batch)
    if "z_pos" in batch:
        return v_rank_loss(params, cfg, batch)
    raise KeyError("rank_loss needs either u_pos/u_neg (Q ranking) or z_pos/z_neg (V ranking) in the batch")


def td_target(params: Params, cfg: ValueConfig, z_hat: Array, c: Array) -> Array:
    """Pessimistic bootstrap target for one example: z_hat [T, N, D], c -> scalar
    mean_e(G_e) - td_pessimism * std_e(G_e), G_e = sum_{i=1..T} gamma^{i-1} r_e(z_hat_i) + gamma^T V_e(z_hat_T).
    Gradients are stopped."""
    return jax.lax.stop_gradient(_pessimistic(trajectory_returns(params, cfg, z_hat, c), cfg.td_pessimism))


def td_components(
    params: Params,
    cfg: ValueConfig,
    batch: dict,
    key: Array,
    *,
    rollout_fn: Callable[[Array, Array, Array], Array] | None = None,
    target_params: Params | None = None,
) -> dict:
    """The TD terms (seed 4.3), returned separately:
    {"td": [], "cql": [], "target": [B], "q_data": [E, B], "q_ood": [E, B, M], "cql_gap": [E, B]}.

    batch: z [B, N, D], s [B, state_dim], u [B, H, m] (the data chunk), c [B, text_dim];
      z_hat [B, T', N, D] with T' >= td_horizon: the world model's rollout of (z, s, u) (precomputed; what training
      uses). If absent, ``rollout_fn(z [N, D], s [state_dim], u [H, m]) -> z_hat [H, N, D]`` is vmapped over B.
      Optional u_ood [B, M, H, m]: out-of-distribution chunks for the conservative penalty; without it, M =
      cql_num_samples chunks are drawn Uniform[-cql_action_bound, cql_action_bound] with ``key``.
      Optional mask [E, B].
    target_params: parameters for the bootstrap target (e.g. an EMA copy); defaults to ``params`` (stop-gradient).

    td  = mean_e mean_b (Q_e(z, s, u, c) - target_b)^2, target_b = ``td_target`` over the first td_horizon steps.
    cql = mean_e mean_b [tau * (logsumexp_j Q_e(u_ood_j) / tau - log M) - Q_e(u_data)]  (0 when Q ignores u).
    cql_gap is that bracket per member and example, for callers that bound the penalty: ``cql`` alone is unbounded
    below (it keeps pushing Q of random chunks down once they sit under the data chunk's), e.g.
    mean(relu(cql_gap + margin)) stops pushing once random chunks score ``margin`` below the data chunk.
    """
    z, s, u, c = batch["z"], batch["s"], batch["u"], batch["c"]
    B = z.shape[0]
    T = cfg.td_horizon
    if "z_hat" in batch:
        z_hat = batch["z_hat"]
    elif rollout_fn is not None:
        z_hat = jax.vmap(rollout_fn)(z, s, u)  # [B, H, N, D]
    else:
        raise KeyError("td_loss needs batch['z_hat'] or a rollout_fn")
    if z_hat.shape[1] < T:
        raise ValueError(f"z_hat has {z_hat.shape[1]} steps, fewer than td_horizon={T}")
    z_hat = jax.lax.stop_gradient(z_hat[:, :T])  # [B, T, N, D]
    tp = params if target_params is None else target_params
    target = jax.vmap(lambda zh, ci: td_target(tp, cfg, zh, ci))(z_hat, c)  # [B]

    if "u_ood" in batch:
        u_ood = batch["u_ood"]  # [B, M, H, m]
    else:
        b = cfg.cql_action_bound
        shape = (B, cfg.cql_num_samples, cfg.horizon, cfg.action_dim)
        u_ood = jax.random.uniform(key, shape, jnp.float32, -b, b)
    M = u_ood.shape[1]

    def one(z_i, s_i, u_i, c_i, u_ood_i):  # -> ([E], [E, M])
        def member(p):
            feat = features(p, cfg, z_i, c_i)
            q_data = q_head(p, cfg, feat, s_i, u_i)
            q_ood = jax.vmap(lambda uo: q_head(p, cfg, feat, s_i, uo))(u_ood_i)  # [M]
            return q_data, q_ood

        return jax.vmap(member)(params)

    q_data, q_ood = jax.vmap(one)(z, s, u, c, u_ood)  # [B, E], [B, E, M]
    q_data = q_data.T  # [E, B]
    q_ood = jnp.moveaxis(q_ood, 0, 1)  # [E, B, M]
    tau = cfg.cql_temperature
    soft_max_ood = tau * (jax.nn.logsumexp(q_ood / tau, axis=-1) - math.log(M))  # [E, B]
    mask = batch.get("mask")
    gap = soft_max_ood - q_data  # [E, B]
    return {
        "td": _member_mean(jnp.square(q_data - target[None]), mask),
        "cql": _member_mean(gap, mask),
        "cql_gap": gap,
        "target": target,
        "q_data": q_data,
        "q_ood": q_ood,
    }


def td_loss(
    params: Params,
    cfg: ValueConfig,
    batch: dict,
    key: Array,
    *,
    rollout_fn: Callable[[Array, Array, Array], Array] | None = None,
    target_params: Params | None = None,
) -> Array:
    """Scalar TD loss = td + cql_weight * cql. See ``td_components`` for the batch and the terms."""
    t = td_components(params, cfg, batch, key, rollout_fn=rollout_fn, target_params=target_params)
    return t["td"] + cfg.cql_weight * t["cql"]


def v_td_components(params: Params, cfg: ValueConfig, batch: dict, *, target_params: Params | None = None) -> dict:
    """TD of V along world-model rollouts (seed 4.3; see the module docstring for the target) ->
    {"v_td": [], "target": [B, K], "v": [E, B, K]} with K = T' - td_horizon + 1 trained positions.

    batch: z [B, N, D] the real latent z_t; c [B, text_dim]; z_hat [B, T', N, D] = z_hat_{t+1..t+T'} imagined from
      (z_t, s_t) with the data's chunk (T' >= td_horizon); optional mask [E, B].
    Position k = 0..K-1 is the latent x_k (x_0 = z, x_k = z_hat[k-1]); its target is, per member e,
      G_e = (1 - gamma) sum_{i=1..T} gamma^{i-1} sigmoid(r_e(x_{k+i})) + gamma^T sigmoid(V_e(x_{k+T})),
      target = clip(mean_e G_e - td_pessimism * std_e G_e, 0, 1), gradient-stopped (from ``target_params`` if given).
    v_td = mean over members, (masked) examples and positions of sigmoid-BCE(V_e(x_k) logit, target).
    """
    T = cfg.td_horizon
    z_hat = batch["z_hat"]
    if z_hat.shape[1] < T:
        raise ValueError(f"z_hat has {z_hat.shape[1]} steps, fewer than td_horizon={T}")
    x = jnp.concatenate([batch["z"][:, None], jax.lax.stop_gradient(z_hat)], axis=1)  # [B, T'+1, N, D]
    K = z_hat.shape[1] - T + 1
    c = batch["c"]

    def heads(p_all):  # -> V logits, r logits, each [E, B, T'+1]; one trunk pass per latent
        def member(p):
            feat = jax.vmap(jax.vmap(lambda xi, ci: features(p, cfg, xi, ci), (0, None)), (0, 0))(x, c)  # [B, T'+1, F]
            return _scalar_head(p["value"], feat), _scalar_head(p["reward"], feat)

        return jax.vmap(member)(p_all)

    v_all, r_all = heads(params)
    if target_params is None:
        v_tgt, r_tgt = v_all, r_all
    else:
        v_tgt, r_tgt = heads(target_params)
    v_tgt, r_tgt = jax.lax.stop_gradient(v_tgt), jax.lax.stop_gradient(r_tgt)
    idx = jnp.arange(K)[:, None] + 1 + jnp.arange(T)[None]  # [K, T]: x_{k+1..k+T}
    r_win = jax.nn.sigmoid(r_tgt[:, :, idx])  # [E, B, K, T]
    g = (1.0 - cfg.gamma) * jnp.sum(_discounts(cfg, T) * r_win, axis=-1) \
        + cfg.gamma**T * jax.nn.sigmoid(v_tgt[:, :, T:T + K])  # [E, B, K]
    target = jnp.clip(_pessimistic(g, cfg.td_pessimism), 0.0, 1.0)  # [B, K]
    v = v_all[:, :, :K]  # [E, B, K]
    ce = optax.sigmoid_binary_cross_entropy(v, jnp.broadcast_to(target[None], v.shape)).mean(-1)  # [E, B]
    return {"v_td": _member_mean(ce, batch.get("mask")), "target": target, "v": v}


_OBJECTIVES = ("bce", "reward", "q_rank", "v_rank", "td")


def loss(
    params: Params,
    cfg: ValueConfig,
    batches: dict,
    key: Array,
    *,
    rollout_fn: Callable[[Array, Array, Array], Array] | None = None,
    target_params: Params | None = None,
) -> tuple[Array, dict]:
    """Weighted sum of the objectives whose config weight is non-zero -> (scalar, {name: scalar}).

    batches: {"bce": ..., "reward": ..., "q_rank": ..., "v_rank": ..., "td": ...}, each in the format of the
    matching loss; only the selected objectives' batches are needed. ``key`` feeds the CQL sampling of td.
    """
    weights = {n: getattr(cfg, f"{n}_weight") for n in _OBJECTIVES}
    selected = [n for n in _OBJECTIVES if weights[n]]
    if not selected:
        raise ValueError("every objective weight is zero")
    missing = [n for n in selected if n not in batches]
    if missing:
        raise KeyError(f"objectives {missing} are selected in the config but have no batch")
    fns = {
        "bce": lambda b: bce_loss(params, cfg, b),
        "reward": lambda b: reward_loss(params, cfg, b),
        "q_rank": lambda b: q_rank_loss(params, cfg, b),
        "v_rank": lambda b: v_rank_loss(params, cfg, b),
        "td": lambda b: td_loss(params, cfg, b, key, rollout_fn=rollout_fn, target_params=target_params),
    }
    terms = {n: fns[n](batches[n]) for n in selected}
    total = sum(weights[n] * terms[n] for n in selected)
    return total, terms
