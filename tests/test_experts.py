"""Scripted expert and play policy: bounded actions, waypoint progress, noise knobs (run eagerly: cheap on CPU).

The >= 95% expert success figure over 256 vmapped episodes per task comes from
``python -m experiments.expert_eval --episodes 256`` on one GPU (experiments/results/expert_success_gpu.json)."""

from __future__ import annotations

import jax
import numpy as np

import envs
from envs import experts


def test_expert_actions_bounded_and_progress(reset_step, env_factory):
    env = env_factory("drawer", "train")
    s = env.reset(jax.random.PRNGKey(2))
    ps = experts.expert_init(jax.random.PRNGKey(3))
    phases = []
    for t in range(16):
        a, ps = experts.expert_act(env, s, ps, jax.random.PRNGKey(100 + t))
        a = np.asarray(a)
        assert a.shape == (7,) and np.all(a <= envs.ACTION_HIGH + 1e-6) and np.all(a >= envs.ACTION_LOW - 1e-6)
        s = env.step(s, a)
        phases.append(int(ps["phase"]))
    # The drawer expert first turns the hand (yaw -> pi/2) above the handle, then descends (phase 1).
    assert phases[-1] >= 1 and phases == sorted(phases)
    assert abs(float(s.obs[5]) - np.pi / 2) < 0.15


def test_noise_knobs_change_the_episode():
    k = jax.random.PRNGKey(0)
    nominal = experts.expert_init(k, experts.NOMINAL)["offset"]
    noisy = experts.expert_init(k, experts.NOISY)["offset"]
    assert float(np.abs(noisy).max()) > float(np.abs(nominal).max())


def test_play_policy_bounded(reset_step, env_factory):
    env = env_factory("pick", "train")
    s = env.reset(jax.random.PRNGKey(4))
    ps = experts.play_init(jax.random.PRNGKey(5))
    for t in range(3):
        a, ps = experts.play_act(env, s, ps, jax.random.PRNGKey(200 + t))
        a = np.asarray(a)
        assert np.all(np.isfinite(a)) and np.all(np.abs(a) <= envs.ACTION_HIGH + 1e-6)
        s = env.step(s, a)
    assert int(ps["t"]) == 3
