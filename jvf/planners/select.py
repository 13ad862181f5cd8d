"""Sample-then-select (Ours-A): K prior proposals, one vmapped rollout, score, argmax or softmax sample.

score_k = objective(rollout(z, s, u_k)) - disagreement_penalty * disagreement(z_hat_H,k, goal). Non-finite scores
are never chosen; if all are non-finite the hold chunk is returned with info["fallback"] = True.
planner_state is passed through unchanged (``init_state`` returns {}).
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

from jvf.planners import common

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class SelectConfig:
    K: int = 64
    H: int = 8
    temperature: float | None = None  # None: argmax; else softmax(scores / temperature) sample
    disagreement_penalty: float = 0.0
    objective: str = "terminal"  # "terminal" | "trajectory" | "image"

    def __post_init__(self):
        if self.K < 1 or self.H < 1:
            raise ValueError("K and H must be >= 1")
        if self.temperature is not None and not self.temperature > 0:
            raise ValueError(f"temperature must be None or > 0, got {self.temperature}")
        if self.disagreement_penalty < 0:
            raise ValueError("disagreement_penalty must be >= 0")
        if self.objective not in common.OBJECTIVES:
            raise ValueError(f"objective must be one of {common.OBJECTIVES}, got {self.objective!r}")


def init_state(cfg: SelectConfig) -> dict:
    return {}


def score_candidates(models: common.Models, objective: str, penalty: float, obs: dict, goal, u: Array):
    """u [K, H, 7] -> (scores [K], z_hat [K, H, N, D]) with ONE vmapped rollout."""
    f = common.score_fn(models, objective, goal, penalty)
    z_hat = common.rollout_all(models, obs["z"], obs["s"], u)  # [K, H, N, D]
    scores = jax.vmap(f)(z_hat)  # [K]
    return scores, z_hat


@functools.partial(jax.jit, static_argnums=0)
def plan(cfg: SelectConfig, models: common.Models, planner_state: dict, obs: dict, goal, key: Array):
    """-> (chunk [H, 7], planner_state, info)."""
    common.check_obs(obs)
    if models.propose is None:
        raise ValueError("select needs models.propose")
    k_prop, k_sel = jax.random.split(key)
    keys = jax.random.split(k_prop, cfg.K)  # [K, 2]
    u = jax.vmap(lambda k: models.propose(models.params, k, obs["z"], obs["s"]))(keys)  # [K, H, 7]
    common.check_H(u, cfg.H, "propose")
    scores, _ = score_candidates(models, cfg.objective, cfg.disagreement_penalty, obs, goal, u)
    idx, fallback = common.choose(scores, k_sel, cfg.temperature)
    chunk, info = common.finalize(models, obs, goal, cfg.H, u, scores, idx, fallback, cfg.objective)
    return chunk, planner_state, info


def make_planner(cfg: SelectConfig):
    return functools.partial(plan, cfg)
