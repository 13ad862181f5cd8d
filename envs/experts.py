"""Scripted experts (one per task, built from waypoints, with noise knobs) and a task-agnostic "play" policy.

Both are pure functions of the env State and a small policy state, written for one env and vmappable; every
task runs through the same compiled program (the task is read from ``state.info["spec"]``).

Expert waypoints (ee target position, ee target Euler, gripper target; 1 = open):
  pick:   above block -> down to grasp height -> close -> lift
  place:  pick -> above bowl -> lower -> open -> retreat up
  stack:  pick -> above the other block -> lower onto it -> open -> retreat up
  drawer: turn the hand 90 deg (fingers across the handle) above the handle -> lower -> close on the handle ->
          pull toward the robot -> hold
A phase advances when the ee is within tolerance of its waypoint (and a minimum dwell has passed) or when the
phase times out. Noise knobs: ``waypoint_noise`` (a per-episode offset of the grasp/release points, metres) and
``action_noise`` (per-step Gaussian noise on the action, in units of the action bounds).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from envs import scene
from envs.core import ACTION_HIGH, ACTION_LOW, TabletopEnv

MAX_PHASES = 9
YAW_DRAWER = float(np.pi / 2)
CARRY_SPEED = 0.03  # m per control step while holding something


@dataclasses.dataclass(frozen=True)
class ExpertConfig:
    waypoint_noise: float = 0.002  # metres, per-episode offset of grasp and release points
    action_noise: float = 0.02  # fraction of the action bound, per step
    gain: float = 1.0  # proportional gain from waypoint error to action (before clipping)


NOMINAL = ExpertConfig()
NOISY = ExpertConfig(waypoint_noise=0.02, action_noise=0.3)


def _wp(pos, yaw, grip, tol, dwell, timeout):
    return (jnp.asarray(pos, jnp.float32), jnp.float32(yaw), jnp.float32(grip), jnp.float32(tol),
            jnp.int32(dwell), jnp.int32(timeout))


def _stack_waypoints(wps):
    """Pad a list of waypoints to MAX_PHASES (repeating the last) and stack to arrays."""
    wps = list(wps) + [wps[-1]] * (MAX_PHASES - len(wps))
    return tuple(jnp.stack(x) for x in zip(*wps))  # pos [P,3], yaw [P], grip [P], tol [P], dwell [P], timeout [P]


def _plans(env: TabletopEnv, state, offset):
    """Waypoint tables for every task given the current state; -> arrays with a leading task axis [4, P, ...]."""
    obj = env.object_state(state)
    spec = state.info["spec"]
    a, b = spec[1], spec[2]
    blk = obj.block_pos[a] + offset
    # Grasp across the block's faces: its yaw wrapped to [-pi/4, pi/4).
    byaw = (obj.block_yaw[a] + jnp.pi / 4) % (jnp.pi / 2) - jnp.pi / 4
    oyaw = (obj.block_yaw[jnp.clip(b, 0, scene.NUM_BLOCKS - 1)] + jnp.pi / 4) % (jnp.pi / 2) - jnp.pi / 4
    grasp_z = jnp.maximum(blk[2], scene.BLOCK_HALF) - 0.004
    bowl = obj.bowl_pos[jnp.clip(b, 0, scene.NUM_BOWLS - 1)] + offset
    other = obj.block_pos[jnp.clip(b, 0, scene.NUM_BLOCKS - 1)] + offset
    ee = state.obs[:3]
    hx = scene.HANDLE_X - obj.drawer + offset[0]
    hy = offset[1]
    hz = scene.HANDLE_Z + offset[2]
    up = 0.14

    def pick_prefix(lift_z):
        return [
            _wp([blk[0], blk[1], up], byaw, 1.0, 0.01, 0, 25),
            _wp([blk[0], blk[1], grasp_z], byaw, 1.0, 0.006, 0, 20),
            _wp([blk[0], blk[1], grasp_z], byaw, 0.0, 1.0, 4, 6),
            _wp([ee[0], ee[1], lift_z], byaw, 0.0, 0.01, 0, 20),  # straight up from where it grasped
        ]

    drawer = [
        _wp([hx, hy, 0.2], YAW_DRAWER, 1.0, 0.01, 0, 30),
        _wp([hx, hy, hz], YAW_DRAWER, 1.0, 0.006, 0, 20),
        _wp([hx, hy, hz], YAW_DRAWER, 0.0, 1.0, 4, 6),
        _wp([scene.HANDLE_X - 0.16, hy, hz], YAW_DRAWER, 0.0, 0.005, 0, 40),
    ]
    pick = pick_prefix(0.16) + [_wp([ee[0], ee[1], 0.16], byaw, 0.0, 1.0, 100, 100)]
    place = pick_prefix(up) + [
        _wp([bowl[0], bowl[1], up], byaw, 0.0, 0.01, 0, 30),
        _wp([bowl[0], bowl[1], 0.045], byaw, 0.0, 0.006, 0, 20),
        _wp([bowl[0], bowl[1], 0.045], byaw, 1.0, 1.0, 3, 5),
        _wp([bowl[0], bowl[1], up], byaw, 1.0, 0.01, 0, 20),
    ]
    stack = pick_prefix(up) + [
        _wp([other[0], other[1], up], oyaw, 0.0, 0.008, 0, 30),
        _wp([other[0], other[1], other[2] + 2 * scene.BLOCK_HALF + 0.004], oyaw, 0.0, 0.004, 0, 20),
        _wp([other[0], other[1], other[2] + 2 * scene.BLOCK_HALF + 0.004], oyaw, 1.0, 1.0, 3, 5),
        _wp([other[0], other[1], up], oyaw, 1.0, 0.01, 0, 20),
    ]
    tables = [_stack_waypoints(p) for p in (drawer, pick, place, stack)]
    return tuple(jnp.stack(x) for x in zip(*tables))


def expert_init(key, cfg: ExpertConfig = NOMINAL):
    """Policy state for one episode: phase counters and the per-episode waypoint offset."""
    off = cfg.waypoint_noise * jax.random.normal(key, (3,))
    return {"phase": jnp.int32(0), "t": jnp.int32(0), "offset": off.astype(jnp.float32)}


def expert_act(env: TabletopEnv, state, pstate, key, cfg: ExpertConfig = NOMINAL):
    """-> (action [7], new policy state). Pure; vmap over envs."""
    pos, yaw, grip, tol, dwell, timeout = _plans(env, state, pstate["offset"])
    task = state.info["spec"][0]
    ph = pstate["phase"]
    tgt_pos, tgt_yaw, tgt_grip = pos[task, ph], yaw[task, ph], grip[task, ph]
    s = state.obs
    err_pos = tgt_pos - s[:3]
    tgt_euler = jnp.stack([jnp.float32(0.0), jnp.float32(0.0), tgt_yaw])
    err_rot = tgt_euler - s[3:6]
    err_rot = (err_rot + jnp.pi) % (2 * jnp.pi) - jnp.pi
    dpos = cfg.gain * err_pos
    # Carry gently: while the gripper is closed, cap the translation speed so the block does not slip out.
    cap = jnp.where(tgt_grip < 0.5, CARRY_SPEED, ACTION_HIGH[0])
    dpos = dpos * jnp.minimum(1.0, cap / (jnp.linalg.norm(dpos) + 1e-9))
    a = jnp.concatenate([dpos, cfg.gain * err_rot, (tgt_grip - state.info["grip_target"])[None]])
    a = a + cfg.action_noise * jnp.asarray(ACTION_HIGH) * jax.random.normal(key, (7,))
    a = jnp.clip(a, ACTION_LOW, ACTION_HIGH)
    reached = (jnp.linalg.norm(err_pos) < tol[task, ph]) & (jnp.max(jnp.abs(err_rot)) < 0.08)
    t = pstate["t"] + 1
    advance = ((reached & (t >= dwell[task, ph])) | (t >= timeout[task, ph])) & (ph < MAX_PHASES - 1)
    new = dict(pstate, phase=jnp.where(advance, ph + 1, ph), t=jnp.where(advance, 0, t))
    return a.astype(jnp.float32), new


# --------------------------------------------------------------------------------------------------------------------
# Play policy: random reachable motions plus partial task attempts (broad coverage for the world model and prior).
# --------------------------------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class PlayConfig:
    attempt_prob: float = 0.6  # probability that an episode starts with a (partial) expert attempt
    max_attempt_steps: int = 40  # the attempt is cut after a uniform number of steps up to this
    action_noise: float = 0.1


def play_init(key, cfg: PlayConfig = PlayConfig()):
    k_att, k_len, k_exp, k_tgt = jax.random.split(key, 4)
    return {
        "attempt": jax.random.bernoulli(k_att, cfg.attempt_prob),
        "attempt_steps": jax.random.randint(k_len, (), 5, cfg.max_attempt_steps + 1),
        "expert": expert_init(k_exp, NOMINAL),
        "target": _random_target(k_tgt),
        "t": jnp.int32(0),
    }


def _random_target(key):
    k_p, k_y, k_g = jax.random.split(key, 3)
    p = jax.random.uniform(k_p, (3,), minval=jnp.array([0.28, -0.3, 0.02]), maxval=jnp.array([0.62, 0.3, 0.3]))
    yaw = jax.random.uniform(k_y, (), minval=-0.8, maxval=0.8)
    grip = jax.random.bernoulli(k_g, 0.5).astype(jnp.float32)
    return jnp.concatenate([p, yaw[None], grip[None]])


def play_act(env: TabletopEnv, state, pstate, key, cfg: PlayConfig = PlayConfig()):
    """-> (action [7], new play state). The expert attempt runs on the episode's own instruction."""
    k_exp, k_tgt, k_noise = jax.random.split(key, 3)
    a_exp, exp_state = expert_act(env, state, pstate["expert"], k_exp, NOMINAL)
    tgt = pstate["target"]
    s = state.obs
    err = jnp.concatenate([tgt[:3] - s[:3], -s[3:5], (tgt[3] - s[5])[None]])
    a_rand = jnp.concatenate([err, (tgt[4] - state.info["grip_target"])[None]])
    a_rand = a_rand + cfg.action_noise * jnp.asarray(ACTION_HIGH) * jax.random.normal(k_noise, (7,))
    use_expert = pstate["attempt"] & (pstate["t"] < pstate["attempt_steps"])
    reached = jnp.linalg.norm(tgt[:3] - s[:3]) < 0.02
    new_target = jnp.where(reached & ~use_expert, _random_target(k_tgt), tgt)
    a = jnp.clip(jnp.where(use_expert, a_exp, a_rand), ACTION_LOW, ACTION_HIGH)
    new = dict(pstate, expert=exp_state, target=new_target, t=pstate["t"] + 1)
    return a.astype(jnp.float32), new
