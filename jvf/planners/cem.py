"""CEM over action chunks (V-JEPA 2-AC style; B1 with the image objective).

A diagonal Gaussian over [H, 7] chunks. Each iteration (``lax.scan``): sample K chunks, clip per dimension to
+-bounds (xyz to +-xyz_clip, rotation to +-ACTION_HIGH[3:6], gripper to +-1; rotation set to 0 if fix_rotation),
evaluate all K with ONE vmapped rollout, take the top ``elites`` (non-finite scores are masked to -inf and never
count as elites), refit mean/std to the elites, blend with momentum (new = m * old + (1 - m) * fit), floor std at
min_std. The returned chunk is the final mean (clipped).

The defaults are V-JEPA 2-AC's scheme (facebookresearch/vjepa2, notebooks/utils/mpc_utils.py, ``cem``): the std
starts at maxnorm = 0.05 in xyz and at 1 on the gripper (whose action, there as here, is a delta of an opening or
closedness in [0, 1]); the momenta are 0.25 (mean) and 0.95 (std) in xyz, 0.15 and 0.15 on the gripper.
``init_std``, ``momentum_mean``, ``momentum_std`` and ``action_high`` take one number for every dimension or a
7-tuple. ``data_scaled`` gives the variant at the training data's action scale (init_std = its per-dimension std,
bounds |mean| + 3 std; ``--cem-scale data`` in ``experiments.closed_loop``). Remaining differences from it: gripper
clipped to +-action_high[6] (theirs +-0.75), a min_std floor, no rounding of small
gripper means, ``elites`` is set by the caller (theirs 10 of 100 samples; ``jvf.mpc.planner_config`` uses K / 8).
Until session 40 the defaults were one std of 0.05 for all dimensions and momenta of 0, which left the gripper
command nearly fixed at its initial mean; results of that time record it in their ``planner_config``.

info: "scores" [K] of the LAST iteration; "chosen" = K (the final mean, appended as candidate K) or -1 on fallback;
"chosen_score" = objective at the final mean; "final_std" [H, 7]; "iteration_best" [iterations]. Fallback (hold
chunk) when the final mean's score is non-finite (e.g. every candidate scored NaN).

Warm start: planner_state = {"mean": [H, 7]} holds the previous final mean SHIFTED by one step (row i <- row i+1, the
last row zero), used as the next call's initial mean; std always restarts at init_std. ``init_state(cfg)`` = zeros.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import numbers

import jax
import jax.numpy as jnp

from jvf.planners import common

Array = jax.Array

# V-JEPA 2-AC's CEM schedule per action dimension (xyz, rotation, gripper); see the module docstring
VJEPA2_INIT_STD = (0.05,) * 6 + (1.0,)
VJEPA2_MOMENTUM_MEAN = (0.25,) * 6 + (0.15,)
VJEPA2_MOMENTUM_STD = (0.95,) * 6 + (0.15,)


def per_dim(x, name: str) -> tuple:
    """A number or a 7-sequence -> a 7-tuple of floats (hashable, so configs stay static jit arguments)."""
    if isinstance(x, numbers.Real):
        return (float(x),) * common.ACTION_DIM
    v = tuple(float(e) for e in x)
    if len(v) != common.ACTION_DIM:
        raise ValueError(f"{name} must be a number or {common.ACTION_DIM} numbers, got {len(v)}")
    return v


@dataclasses.dataclass(frozen=True)
class CEMConfig:
    K: int = 256
    iterations: int = 10
    elites: int = 32
    momentum_mean: float | tuple = VJEPA2_MOMENTUM_MEAN  # one number, or 7 (per action dimension)
    momentum_std: float | tuple = VJEPA2_MOMENTUM_STD
    init_std: float | tuple = VJEPA2_INIT_STD
    min_std: float = 1e-4
    xyz_clip: float | None = common.ACTION_HIGH[0]  # None: the first three of action_high
    fix_rotation: bool = True
    objective: str = "image"
    H: int = 8
    action_high: tuple = common.ACTION_HIGH  # per-dim bounds; xyz_clip overrides the first three
    # An exploitation guard: every sample's score minus this times the value ensemble's disagreement at its imagined
    # end state (common.score_fn, as select ranks). 0: V-JEPA 2-AC's CEM. Not with the image objective (no value).
    disagreement_penalty: float = 0.0

    def __post_init__(self):
        if self.objective not in common.OBJECTIVES:
            raise ValueError(f"objective must be one of {common.OBJECTIVES}, got {self.objective!r}")
        if not self.disagreement_penalty >= 0:
            raise ValueError(f"disagreement_penalty must be >= 0, got {self.disagreement_penalty}")
        if self.disagreement_penalty > 0 and self.objective == "image":
            raise ValueError("disagreement_penalty needs a value objective ('terminal' or 'trajectory'); the image "
                             "objective has no value ensemble")
        if not 1 <= self.elites <= self.K:
            raise ValueError(f"need 1 <= elites <= K, got elites={self.elites}, K={self.K}")
        if self.iterations < 1 or self.H < 1:
            raise ValueError("iterations and H must be >= 1")
        for name in ("momentum_mean", "momentum_std", "init_std"):
            object.__setattr__(self, name, per_dim(getattr(self, name), name))
        if not all(0.0 <= m < 1.0 for m in self.momentum_mean + self.momentum_std):
            raise ValueError("momenta must be in [0, 1)")
        if min(self.init_std) <= 0 or self.min_std < 0 or (self.xyz_clip is not None and self.xyz_clip <= 0):
            raise ValueError("init_std and xyz_clip must be > 0, min_std >= 0")
        object.__setattr__(self, "action_high", per_dim(self.action_high, "action_high"))
        if min(self.action_high) <= 0:
            raise ValueError(f"action_high must be > 0 in every dimension, got {self.action_high}")


def data_scaled(cfg: CEMConfig, mean, std, n_std: float = 3.0) -> CEMConfig:
    """CEM at the data's action scale: ``cfg`` with init_std = the dataset's per-dimension action std and the bounds
    cut to |mean| + n_std * std (never beyond cfg.action_high); xyz_clip is then taken from those bounds.

    mean, std [7]: per-dimension statistics of the training actions, e.g. the flow prior's normaliser
    (``params["norm"]``), which ``jvf.flow.fit_normalizer`` fits to the dataset's chunks. V-JEPA 2-AC's maxnorm of 0.05
    is a bound on its own data's actions; this variant puts CEM's search where the world model and the value were
    trained, as the flow prior's samples are.
    """
    mean, std = per_dim(mean, "mean"), per_dim(std, "std")
    if not n_std > 0 or min(std) <= 0 or not all(map(math.isfinite, mean + std)):
        raise ValueError(f"need finite statistics, std > 0 and n_std > 0; got std={std}, n_std={n_std}")
    hi = tuple(min(h, abs(m) + n_std * s) for h, m, s in zip(cfg.action_high, mean, std))
    return dataclasses.replace(cfg, init_std=std, action_high=hi, xyz_clip=None)


def init_state(cfg: CEMConfig) -> dict:
    return {"mean": jnp.zeros((cfg.H, common.ACTION_DIM), jnp.float32)}


def _bounds(cfg: CEMConfig) -> Array:
    hi = jnp.asarray(cfg.action_high, jnp.float32)
    return hi if cfg.xyz_clip is None else hi.at[:3].set(cfg.xyz_clip)  # [7]


def _clip(cfg: CEMConfig, u: Array) -> Array:
    hi = _bounds(cfg)
    u = jnp.clip(u, -hi, hi)
    if cfg.fix_rotation:
        u = u.at[..., 3:6].set(0.0)
    return u


@functools.partial(jax.jit, static_argnums=0)
def plan(cfg: CEMConfig, models: common.Models, planner_state: dict, obs: dict, goal, key: Array):
    """-> (chunk [H, 7], planner_state {"mean": [H, 7]} shifted, info)."""
    common.check_obs(obs)
    if planner_state["mean"].shape != (cfg.H, common.ACTION_DIM):
        raise ValueError(f"planner_state['mean'] must be {(cfg.H, common.ACTION_DIM)}, "
                         f"got {planner_state['mean'].shape}")
    z, s = obs["z"], obs["s"]
    f = common.score_fn(models, cfg.objective, goal, cfg.disagreement_penalty)  # z_hat [H, N, D] -> []
    mean0 = _clip(cfg, planner_state["mean"].astype(jnp.float32))
    std0 = jnp.broadcast_to(jnp.asarray(cfg.init_std, jnp.float32), (cfg.H, common.ACTION_DIM))  # [H, 7]
    mm = jnp.asarray(cfg.momentum_mean, jnp.float32)  # [7]
    ms = jnp.asarray(cfg.momentum_std, jnp.float32)  # [7]

    def it(carry, k):
        mean, std = carry
        eps = jax.random.normal(k, (cfg.K, cfg.H, common.ACTION_DIM), jnp.float32)
        u = _clip(cfg, mean + std * eps)  # [K, H, 7]
        scores = jax.vmap(f)(common.rollout_all(models, z, s, u))  # [K]
        m = common.masked(scores)
        top, idx = jax.lax.top_k(m, cfg.elites)  # [E]
        w = jnp.isfinite(top).astype(jnp.float32)  # [E] only finite elites count
        nw = jnp.sum(w)
        el = u[idx]  # [E, H, 7]
        fit_mean = jnp.einsum("e,ehm->hm", w, el) / jnp.maximum(nw, 1.0)
        fit_std = jnp.sqrt(jnp.einsum("e,ehm->hm", w, (el - fit_mean) ** 2) / jnp.maximum(nw, 1.0))
        ok = nw > 0
        new_mean = jnp.where(ok, mm * mean + (1 - mm) * fit_mean, mean)  # [H, 7]
        new_std = jnp.where(ok, ms * std + (1 - ms) * fit_std, std)
        new_std = jnp.maximum(new_std, cfg.min_std)
        return (_clip(cfg, new_mean), new_std), (scores, u)

    keys = jax.random.split(key, cfg.iterations)
    (mean, std), (all_scores, all_u) = jax.lax.scan(it, (mean0, std0), keys)
    scores, u_last = all_scores[-1], all_u[-1]  # [K], [K, H, 7]
    mean_score = f(models.rollout(models.params, z, s, mean))
    fallback = ~jnp.isfinite(mean_score)
    # candidates reported = last iteration's K plus the final mean (index K); the mean is the chunk unless non-finite
    u_all = jnp.concatenate([u_last, mean[None]], 0)  # [K+1, H, 7]
    sc = jnp.concatenate([scores, mean_score[None]], 0)  # [K+1]
    chunk, info = common.finalize(models, obs, goal, cfg.H, u_all, sc, jnp.int32(cfg.K), fallback, cfg.objective,
                                  {"final_std": std, "iteration_best": jnp.max(common.masked(all_scores), axis=1)})
    info["scores"] = scores  # [K] of the last iteration
    shifted = jnp.concatenate([mean[1:], jnp.zeros((1, common.ACTION_DIM), jnp.float32)], 0)  # warm start
    return chunk, {"mean": shifted}, info


def make_planner(cfg: CEMConfig):
    """-> plan(models, planner_state, obs, goal, key) with the common signature."""
    return functools.partial(plan, cfg)
