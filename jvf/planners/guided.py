"""Guided sampling (Ours-B): K samples from ``models.guided_propose`` steered by
guide_fn(u, tau) = objective(rollout(z, s, u)) (gradient through world model and value; the proposer replaces
non-finite gradients by zero, as jvf.flow.sample_guided does), then NaN-safe selection among the K exactly as in
``select``. The guidance objective is the selection score itself: with disagreement_penalty > 0 it is
objective - penalty * ensemble disagreement at the imagined end state, so guidance cannot buy score by moving into
states where the value members disagree. guide_dims limits the gradient to some action dimensions ("xyz": the
translation deltas; "xyz_gripper": those and the gripper command); the others follow the prior's flow unchanged.
guide_score "log_prob" guides with log sigmoid(score), the log-probability of success, in place of the logit: the
write-up's posterior p(u | O=1) ~ p_theta(u) sigmoid(V)^beta, whose pull fades on candidates already predicted to
succeed (selection still ranks by the score itself). trust_radius r keeps each guided sample within r * ACTION_HIGH
(elementwise) of the unguided prior sample ``models.propose`` draws with the same key, i.e. from the same noise (the
pair is exact when the proposer's flow steps equal num_steps); r = 0 gives select's candidates exactly.
planner_state passes through. info adds "guide_grad" [S, H, 7] (the chosen sample's gradients before any trust-region
clip, if the proposer reports "grad"), "guide_u_tau" [S, H, 7] (the points they were taken at) and "num_nonfinite"
(summed over K, if reported).
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp

from jvf.planners import common
from jvf.planners.select import score_candidates

Array = jax.Array


# Action dimensions the guidance gradient may move (the action is [dx, dy, dz, droll, dpitch, dyaw, gripper]).
GUIDE_DIMS = {"all": tuple(range(common.ACTION_DIM)), "xyz": (0, 1, 2), "xyz_gripper": (0, 1, 2, 6)}
GUIDE_SCORES = ("logit", "log_prob")


@dataclasses.dataclass(frozen=True)
class GuidedConfig:
    K: int = 16
    H: int = 8
    num_steps: int = 10
    alpha_schedule: Any = 1.0  # jvf.flow.AlphaSchedule, a float, or a hashable callable tau -> alpha
    at_clean_estimate: bool = False
    temperature: float | None = None
    disagreement_penalty: float = 0.0
    objective: str = "terminal"  # used both for guidance and for the final selection ("image" works too)
    guide_dims: str = "all"  # "all" | "xyz" | "xyz_gripper": the action dimensions the guidance gradient moves
    # Candidates guided at once (None: all K in one vmap). Each candidate's guidance backpropagates through the
    # world model at every flow step, so memory grows with K; at the default config guided K=256 in one vmap asks
    # for 63 GiB. A batch runs the K as lax.map over K/candidate_batch groups: same samples, bounded memory.
    candidate_batch: int | None = None
    guide_score: str = "logit"  # "logit": guide with the score; "log_prob": with log sigmoid(score) (terminal only)
    trust_radius: float | None = None  # None, or r >= 0: |u - u_prior| <= r * ACTION_HIGH per element

    def __post_init__(self):
        if self.K < 1 or self.H < 1 or self.num_steps < 1:
            raise ValueError("K, H and num_steps must be >= 1")
        if self.candidate_batch is not None and not (1 <= self.candidate_batch <= self.K
                                                      and self.K % self.candidate_batch == 0):
            raise ValueError(f"candidate_batch must divide K={self.K}, got {self.candidate_batch}")
        if self.temperature is not None and not self.temperature > 0:
            raise ValueError(f"temperature must be None or > 0, got {self.temperature}")
        if self.objective not in common.OBJECTIVES:
            raise ValueError(f"objective must be one of {common.OBJECTIVES}, got {self.objective!r}")
        if self.guide_dims not in GUIDE_DIMS:
            raise ValueError(f"guide_dims must be one of {tuple(GUIDE_DIMS)}, got {self.guide_dims!r}")
        if self.disagreement_penalty < 0:
            raise ValueError("disagreement_penalty must be >= 0")
        if self.guide_score not in GUIDE_SCORES:
            raise ValueError(f"guide_score must be one of {GUIDE_SCORES}, got {self.guide_score!r}")
        if self.guide_score == "log_prob" and self.objective != "terminal":
            raise ValueError(f"guide_score 'log_prob' needs objective 'terminal' (a success logit), got "
                             f"{self.objective!r}")
        if self.trust_radius is not None and not self.trust_radius >= 0:
            raise ValueError(f"trust_radius must be None or >= 0, got {self.trust_radius}")
        hash(self.alpha_schedule)  # must be static


def init_state(cfg: GuidedConfig) -> dict:
    return {}


def make_guide_fn(models: common.Models, objective: str, obs: dict, goal, *, disagreement_penalty: float = 0.0,
                  guide_dims: str = "all", guide_score: str = "logit"):
    """-> guide_fn(u [H, 7], tau []) -> [] = objective(rollout(z, s, u)) - disagreement_penalty * disagreement(z_hat_H)
    (tau unused), with log sigmoid(objective) for the objective when guide_score is "log_prob". Dimensions outside
    guide_dims enter through stop_gradient: same value, zero gradient."""
    if guide_score not in GUIDE_SCORES:
        raise ValueError(f"guide_score must be one of {GUIDE_SCORES}, got {guide_score!r}")
    f = common.score_fn(models, objective, goal, disagreement_penalty, log_prob=guide_score == "log_prob")
    dims = GUIDE_DIMS[guide_dims]
    mask = jnp.zeros((common.ACTION_DIM,), jnp.float32).at[jnp.asarray(dims)].set(1.0)  # [7]

    def guide_fn(u, tau):
        if len(dims) < common.ACTION_DIM:
            u = mask * u + (1.0 - mask) * jax.lax.stop_gradient(u)  # [H, 7]
        return f(models.rollout(models.params, obs["z"], obs["s"], u))  # z_hat [H, N, D] -> []

    return guide_fn


@functools.partial(jax.jit, static_argnums=0)
def plan(cfg: GuidedConfig, models: common.Models, planner_state: dict, obs: dict, goal, key: Array):
    common.check_obs(obs)
    if models.guided_propose is None:
        raise ValueError("guided needs models.guided_propose")
    guide_fn = make_guide_fn(models, cfg.objective, obs, goal, disagreement_penalty=cfg.disagreement_penalty,
                             guide_dims=cfg.guide_dims, guide_score=cfg.guide_score)
    if cfg.trust_radius is not None and models.propose is None:
        raise ValueError("trust_radius needs models.propose (the unguided prior sample)")
    radius = None if cfg.trust_radius is None else cfg.trust_radius * jnp.asarray(common.ACTION_HIGH)  # [7]
    k_prop, k_sel = jax.random.split(key)
    keys = jax.random.split(k_prop, cfg.K)
    def propose(k):  # one candidate: [H, 7] and its guidance info
        u, ginfo = models.guided_propose(models.params, k, obs["z"], obs["s"], guide_fn, cfg.num_steps,
                                         cfg.alpha_schedule, cfg.at_clean_estimate)
        if radius is not None:
            u0 = models.propose(models.params, k, obs["z"], obs["s"])  # [H, 7] the unguided sample, same noise
            u = jnp.clip(u, u0 - radius, u0 + radius)
        return u, ginfo

    if cfg.candidate_batch is None or cfg.candidate_batch == cfg.K:
        u, ginfo = jax.vmap(propose)(keys)  # [K, H, 7]
    else:
        u, ginfo = jax.lax.map(propose, keys, batch_size=cfg.candidate_batch)  # [K, H, 7], K/batch vmaps in turn
    common.check_H(u, cfg.H, "guided_propose")
    scores, _ = score_candidates(models, cfg.objective, cfg.disagreement_penalty, obs, goal, u)
    idx, fallback = common.choose(scores, k_sel, cfg.temperature)
    extra = {}
    if isinstance(ginfo, dict) and "grad" in ginfo:
        extra["guide_grad"] = ginfo["grad"][idx]
    if isinstance(ginfo, dict) and "u_tau" in ginfo:
        extra["guide_u_tau"] = ginfo["u_tau"][idx]
    if isinstance(ginfo, dict) and "num_nonfinite" in ginfo:
        extra["num_nonfinite"] = jnp.sum(ginfo["num_nonfinite"])
    chunk, info = common.finalize(models, obs, goal, cfg.H, u, scores, idx, fallback, cfg.objective, extra)
    return chunk, planner_state, info


def make_planner(cfg: GuidedConfig):
    return functools.partial(plan, cfg)
