"""Behaviour cloning (baseline B3): one chunk from the language-conditioned flow policy, run as it is.

No candidates are ranked and nothing is imagined to choose: ``models.policy(params, key, z, s, c) -> u [H, 7]``
(``jvf.policy``) is sampled once per plan. For the logs only, the chosen chunk's future is imagined by the world
model and scored with the objective (the language value where the models have one), so that ``info`` has the same
keys as every planner's: "scores" [1], "chosen" 0, "chosen_score", "predicted_values" [H], "fallback" (a non-finite
chunk falls back to the hold chunk).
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
class BCConfig:
    H: int = 8
    K: int = 1  # one sample per plan; kept so that code reading cfg.K (compute budgets) needs no special case
    objective: str = "terminal"  # what the logged score of the chunk is ("image" when there is no value)

    def __post_init__(self):
        if self.H < 1:
            raise ValueError("H must be >= 1")
        if self.K != 1:
            raise ValueError(f"behaviour cloning draws one chunk per plan (K = 1), got K = {self.K}")
        if self.objective not in common.OBJECTIVES:
            raise ValueError(f"objective must be one of {common.OBJECTIVES}, got {self.objective!r}")


def init_state(cfg: BCConfig) -> dict:
    return {}


@functools.partial(jax.jit, static_argnums=0)
def plan(cfg: BCConfig, models: common.Models, planner_state: dict, obs: dict, goal, key: Array):
    """goal: the instruction embedding c [384]. -> (chunk [H, 7], planner_state, info)."""
    common.check_obs(obs)
    if models.policy is None:
        raise ValueError("bc needs models.policy (jvf.policy)")
    u = models.policy(models.params, key, obs["z"], obs["s"], goal)[None]  # [1, H, 7]
    common.check_H(u, cfg.H, "policy")
    ok = jnp.all(jnp.isfinite(u))
    f = common.score_fn(models, cfg.objective, goal)
    score = f(common.rollout_all(models, obs["z"], obs["s"], jnp.where(ok, u, 0.0))[0])  # []
    scores = jnp.where(ok, score, -jnp.inf)[None]  # [1]
    chunk, info = common.finalize(models, obs, goal, cfg.H, u, scores, jnp.int32(0), ~ok, cfg.objective)
    return chunk, planner_state, info


def make_planner(cfg: BCConfig):
    return functools.partial(plan, cfg)
