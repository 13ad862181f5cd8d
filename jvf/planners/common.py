"""Shared pieces of the planners: the ``Models`` bundle, NaN-safe selection, the hold chunk, jvf builders.

``Models`` is a pytree whose only CHILD is ``params`` (traced under jit); the functions are static aux data (compared
by identity for jit's cache). Every function takes ``params`` first, so params are PASSED, not closed over: new weights
never recompile, but new function objects do (``from_jvf`` therefore caches its function set per config).

Function signatures (one example; planners vmap over K):
  rollout(params, z [N, D], s [7], u [H, 7]) -> z_hat [H, N, D]
  terminal(params, z [N, D], goal) -> []                       score to MAXIMISE
  trajectory(params, z_hat [H, N, D], goal) -> [] | None       score to MAXIMISE
  propose(params, key, z, s) -> u [H, 7] | None                 prior sample (flow)
  guided_propose(params, key, z, s, guide_fn, num_steps, alpha_schedule, at_clean_estimate) -> (u [H, 7], info) | None
      guide_fn(u [H, 7], tau []) -> [] ; info should hold "grad" [S, H, 7] (the gradients used)
  disagreement(params, z [N, D], goal) -> [] | None            ensemble std (penalised in select)
  policy(params, key, z, s, c [384]) -> u [H, 7] | None         language-conditioned policy sample (B3, planner bc)
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable

import jax
import jax.numpy as jnp

Array = jax.Array

# Same numbers as envs.core.ACTION_HIGH (planners do not import envs; tests check they agree).
ACTION_HIGH = (0.05, 0.05, 0.05, 0.2, 0.2, 0.2, 1.0)
ACTION_DIM = 7
OBJECTIVES = ("image", "terminal", "trajectory")


@jax.tree_util.register_pytree_node_class
@dataclasses.dataclass(frozen=True)
class Models:
    params: Any
    rollout: Callable
    terminal: Callable | None = None
    trajectory: Callable | None = None
    propose: Callable | None = None
    guided_propose: Callable | None = None
    disagreement: Callable | None = None
    policy: Callable | None = None

    def tree_flatten(self):
        return (self.params,), (self.rollout, self.terminal, self.trajectory, self.propose, self.guided_propose,
                                self.disagreement, self.policy)

    @classmethod
    def tree_unflatten(cls, aux, children):
        return cls(children[0], *aux)


def check_obs(obs: dict, H: int | None = None):
    if not isinstance(obs, dict) or "z" not in obs or "s" not in obs:
        raise ValueError("obs must be a dict with 'z' [N, D] and 's' [7]")
    if obs["z"].ndim != 2:
        raise ValueError(f"obs['z'] must be [N, D], got shape {obs['z'].shape}")
    if obs["s"].ndim != 1:
        raise ValueError(f"obs['s'] must be [S], got shape {obs['s'].shape}")


def hold_chunk(H: int) -> Array:
    """Safe chunk [H, 7]: zero xyz / rotation deltas and zero gripper delta."""
    return jnp.zeros((H, ACTION_DIM), jnp.float32)


def objective_fn(models: Models, objective: str, goal) -> Callable[[Array], Array]:
    """-> f(z_hat [H, N, D]) -> [] to MAXIMISE."""
    p = models.params
    if objective == "image":
        # B1 image-goal energy: -mean |z_hat_H - z_g| (L1, averaged over tokens so the scale is size-free)
        return lambda z_hat: -jnp.mean(jnp.abs(z_hat[-1].astype(jnp.float32) - jnp.asarray(goal, jnp.float32)))
    if objective == "terminal":
        if models.terminal is None:
            raise ValueError("objective 'terminal' needs models.terminal")
        return lambda z_hat: models.terminal(p, z_hat[-1], goal)
    if objective == "trajectory":
        if models.trajectory is None:
            raise ValueError("objective 'trajectory' needs models.trajectory")
        return lambda z_hat: models.trajectory(p, z_hat, goal)
    raise ValueError(f"objective must be one of {OBJECTIVES}, got {objective!r}")


def score_fn(models: Models, objective: str, goal, disagreement_penalty: float = 0.0, *,
             log_prob: bool = False) -> Callable[[Array], Array]:
    """-> f(z_hat [H, N, D]) -> [] float32 to MAXIMISE: objective(z_hat) - disagreement_penalty * disagreement at the
    imagined end state. The one score that select ranks by and guided both guides with and ranks by.
    log_prob=True (objective 'terminal' only, whose score is a success logit): log sigmoid(objective) in place of the
    objective, the log-probability of success; its gradient (1 - sigmoid) * d logit fades once success is predicted."""
    f = objective_fn(models, objective, goal)
    if log_prob:
        if objective != "terminal":
            raise ValueError(f"log_prob needs objective 'terminal' (a success logit), got {objective!r}")
        logit = f
        f = lambda z_hat: jax.nn.log_sigmoid(logit(z_hat).astype(jnp.float32))  # noqa: E731
    if disagreement_penalty <= 0:
        return lambda z_hat: f(z_hat).astype(jnp.float32)
    if models.disagreement is None:
        raise ValueError("disagreement_penalty > 0 needs models.disagreement")
    return lambda z_hat: (f(z_hat).astype(jnp.float32) - disagreement_penalty
                          * models.disagreement(models.params, z_hat[-1], goal).astype(jnp.float32))


def rollout_all(models: Models, z: Array, s: Array, u: Array) -> Array:
    """u [K, H, 7] -> z_hat [K, H, N, D] with ONE vmap of the single-candidate rollout."""
    return jax.vmap(lambda u_: models.rollout(models.params, z, s, u_))(u)


def masked(scores: Array) -> Array:
    """[K] -> [K] float32 with non-finite scores replaced by -inf."""
    scores = scores.astype(jnp.float32)
    return jnp.where(jnp.isfinite(scores), scores, -jnp.inf)


def choose(scores: Array, key: Array, temperature: float | None) -> tuple[Array, Array]:
    """NaN-safe choice. scores [K] -> (index [] int32, fallback [] bool). Non-finite candidates are never chosen;
    temperature None: argmax; else sample from softmax(scores / temperature) over the finite ones."""
    m = masked(scores)
    any_ok = jnp.any(jnp.isfinite(m))
    if temperature is None:
        idx = jnp.argmax(m)
    else:
        logits = jnp.where(jnp.isfinite(m), m / temperature, -jnp.inf)
        logits = jnp.where(any_ok, logits, 0.0)
        idx = jax.random.categorical(key, logits)
    return idx.astype(jnp.int32), ~any_ok


def predicted_values(models: Models, z_hat: Array, goal, objective: str = "terminal") -> Array:
    """z_hat [H, N, D] -> [H]: terminal score at every imagined step (image energy when objective is 'image' or no
    terminal fn is given)."""
    if objective == "image" or models.terminal is None:
        return jax.vmap(lambda z: -jnp.mean(jnp.abs(z.astype(jnp.float32) - jnp.asarray(goal, jnp.float32))))(z_hat)
    return jax.vmap(lambda z: models.terminal(models.params, z, goal))(z_hat).astype(jnp.float32)


def finalize(models, obs, goal, H, u_all, scores, idx, fallback, objective, extra=None):
    """Build (chunk, info) from K candidates u_all [K, H, 7], scores [K], the chosen index and the fallback flag."""
    chunk = jnp.where(fallback, hold_chunk(H), u_all[idx].astype(jnp.float32))  # [H, 7]
    z_hat = models.rollout(models.params, obs["z"], obs["s"], chunk)  # [H, N, D]
    info = {
        "scores": scores.astype(jnp.float32),
        "chosen": jnp.where(fallback, -1, idx).astype(jnp.int32),
        "chosen_score": jnp.where(fallback, -jnp.inf, masked(scores)[idx]),
        "predicted_values": predicted_values(models, z_hat, goal, objective),
        "fallback": fallback,
    }
    if extra:
        info.update(extra)
    return chunk, info


def check_H(u: Array, H: int, what: str):
    if u.shape[-2:] != (H, ACTION_DIM):
        raise ValueError(f"{what} returned chunks of shape {u.shape[-2:]}, expected ({H}, {ACTION_DIM})")


# --------------------------------------------------------------------------------------------------------------------
# Builders from the real jvf modules
# --------------------------------------------------------------------------------------------------------------------
@functools.lru_cache(maxsize=None)
def _jvf_functions(wm_cfg, value_cfg, flow_cfg, flow_steps: int, disagreement_on: str):
    from jvf import flow as flow_mod
    from jvf import value as value_mod
    from jvf import world_model as wm_mod

    def rollout(p, z, s, u):
        return wm_mod.rollout(p["wm"], wm_cfg, z, s, u)

    def terminal(p, z, c):
        return value_mod.score(p["value"], value_cfg, z, c)

    def trajectory(p, z_hat, c):
        return value_mod.trajectory_score(p["value"], value_cfg, z_hat, c)

    def disagreement(p, z, c):
        return value_mod.ensemble_stats(value_mod.value(p["value"], value_cfg, z, c))[1]

    propose = guided_propose = None
    if flow_cfg is not None:
        def propose(p, key, z, s):
            return flow_mod.sample(p["flow"], flow_cfg, key, z, s, flow_steps)

        def guided_propose(p, key, z, s, guide_fn, num_steps, alpha_schedule, at_clean_estimate):
            return flow_mod.sample_guided(p["flow"], flow_cfg, key, z, s, num_steps, guide_fn, alpha_schedule,
                                          at_clean_estimate=at_clean_estimate)

    return rollout, terminal, trajectory, propose, guided_propose, disagreement


@functools.lru_cache(maxsize=None)
def _policy_function(policy_cfg, flow_steps: int):
    from jvf import policy as policy_mod

    def policy(p, key, z, s, c):
        return policy_mod.sample(p["policy"], policy_cfg, key, z, s, c, flow_steps)

    return policy


def from_jvf(wm_params, wm_cfg, value_params=None, value_cfg=None, flow_params=None, flow_cfg=None, *,
             flow_steps: int = 10, policy_params=None, policy_cfg=None) -> Models:
    """Models from jvf.world_model + jvf.value + jvf.flow (+ jvf.policy for B3). Params go into Models.params
    (passed, traced); configs are closed over (static). The function set is cached per (configs, flow_steps), so
    rebuilding with new params reuses compiled planners. value/flow may be None (e.g. B1 CEM with the image objective
    needs only the world model)."""
    if ((value_params is None) != (value_cfg is None) or (flow_params is None) != (flow_cfg is None)
            or (policy_params is None) != (policy_cfg is None)):
        raise ValueError("pass params and config together (value_params/value_cfg, flow_params/flow_cfg, "
                         "policy_params/policy_cfg)")
    rollout, terminal, trajectory, propose, guided_propose, disagreement = _jvf_functions(
        wm_cfg, value_cfg, flow_cfg, int(flow_steps), "v")
    if value_cfg is None:
        terminal = trajectory = disagreement = None
    params = {"wm": wm_params, "value": value_params, "flow": flow_params}
    policy = None
    if policy_cfg is not None:
        params["policy"] = policy_params
        policy = _policy_function(policy_cfg, int(flow_steps))
    return Models(params, rollout, terminal, trajectory, propose, guided_propose, disagreement, policy)
