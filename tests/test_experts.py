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


def test_grasp_trace_summary_finds_the_step_the_block_leaves_the_hand():
    """experiments.grasp_trace.summarise on hand-built traces [E=2, T=6]: one grasp held to the end, one lost."""
    import numpy as np

    from experiments.grasp_trace import summarise

    T = 6
    pos = np.zeros((2, T, 3)); pos[:, :, 2] = 0.02
    pos[0, 3:, 2] = [0.05, 0.08, 0.10]  # lifted in the hand
    pos[1, 3, :] = [0.0, 0.1, 0.09]; pos[1, 4:, :] = [0.0, 0.3, 0.02]  # shot out at step 3, lands 0.3 m away
    held = np.array([[0, 1, 1, 1, 1, 1], [0, 1, 1, 0, 0, 0]], bool)
    tr = {"phase": np.array([[1, 2, 2, 3, 3, 4], [1, 2, 2, 2, 3, 3]]), "block_pos": pos,
          "block_speed": np.array([[0, 0, 0.1, 0.1, 0.1, 0], [0, 0, 0.2, 1.5, 0.9, 0]]),
          "grip": np.full((2, T), 0.4), "pad_dist": np.zeros((2, T)), "held": held,
          "success": np.array([[0, 0, 0, 0, 1, 1], [0] * T], bool)}
    a, b = summarise(tr, 0), summarise(tr, 1)
    assert (a["first_held_step"], a["lost_step"], a["success"], a["block_z_max_step"]) == (1, None, True, 5)
    assert a["final_xy_from_grasp_m"] == 0.0
    assert (b["first_held_step"], b["lost_step"], b["phase_when_lost"], b["success"]) == (1, 3, 2, False)
    assert b["block_speed_max"] == 1.5 and abs(b["final_xy_from_grasp_m"] - 0.3) < 1e-9
    assert [r["step"] for r in b["around_loss"]] == [0, 1, 2, 3, 4, 5]
