"""Tests for the replay CLI (jvf.replay): summary, --frame, --video, --resim with a fake env, broken files."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pytest

from jvf import replay
from jvf.logs import EpisodeLogWriter, read_log

REPO = Path(__file__).resolve().parents[1]
T = 20
KEY = [3, 1234567]
PALETTE = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 255, 255], [0, 0, 0], [200, 120, 30]], np.uint8)


def _frames():
    rng = np.random.default_rng(0)
    idx = rng.integers(0, len(PALETTE), size=(T, 4, 4))  # 4x4 blocks of 4x4 pixels: few colours, exact in GIF
    return PALETTE[np.kron(idx, np.ones((1, 4, 4), int))]  # [T, 16, 16, 3]


class FakeState(NamedTuple):
    obs: object  # [7]
    t: object  # []


class FakeEnv:
    """The envs API on a linear toy system: s_{t+1} = s_t + 0.1 * a_t; s_0 from the reset key."""

    def __init__(self, name, split):
        self.name, self.split = name, split

    def reset(self, key):
        import jax
        import jax.numpy as jnp

        obs = jax.random.uniform(jax.random.wrap_key_data(key), (7,), minval=-1.0, maxval=1.0)
        return FakeState(obs=obs, t=jnp.zeros((), jnp.int32))

    def step(self, state, action):
        return FakeState(obs=state.obs + 0.1 * action, t=state.t + 1)


def _fake_trajectory():
    import jax
    import jax.numpy as jnp

    env = FakeEnv("drawer", "test")
    actions = np.random.default_rng(1).uniform(-1, 1, size=(T, 7)).astype(np.float32)
    s = env.reset(jnp.asarray(KEY, jnp.uint32))
    states = [np.asarray(s.obs)]
    step = jax.jit(env.step)
    for t in range(T - 1):
        s = step(s, jnp.asarray(actions[t]))
        states.append(np.asarray(s.obs))
    return np.stack(states), actions  # [T, 7], [T, 7]


def _write(path, *, rewards=True, tamper=None):
    states, actions = _fake_trajectory()
    if tamper is not None:
        t, dim, delta = tamper
        states = states.copy()
        states[t, dim] += delta
    frames = _frames()
    info = {"env": "drawer", "split": "test", "reset_key": KEY, "image_size": [16, 16], "source": "plan"}
    with EpisodeLogWriter(path, info=info) as w:
        w.write_instruction({"task": "open_drawer"}, "open the drawer")
        for t in range(T):
            w.write_step(t, state=states[t], action=actions[t], image=frames[t],
                         reward=0.5 * t if rewards else None,
                         plan={"planner": "guided", "candidate_values": [0.1, 0.9], "chosen": 1,
                               "predicted_values": [0.9, 0.95], "latency_ms": 4.0},
                         success=True if t == T - 1 else None)
    return states, actions, frames


@pytest.fixture()
def episode(tmp_path):
    path = tmp_path / "ep.mcap"
    states, actions, frames = _write(path)
    return path, states, actions, frames


def test_summary(episode, capsys):
    path, *_ = episode
    assert replay.main([str(path)]) == 0
    out = capsys.readouterr().out
    assert "env:          drawer   split: test   source: plan" in out
    assert "instruction:  'open the drawer'" in out
    assert f"steps:        {T} ({T} camera frames, 2.00 s simulated)" in out
    assert "success:      True" in out
    assert f"return:       {0.5 * sum(range(T)):.6g}" in out  # 95
    assert "planner:      guided (mean latency 4.0 ms)" in out
    for line in ("/camera/image      20  foxglove.CompressedImage", "/tf                20  foxglove.FrameTransform",
                 "/episode            1  jvf.EpisodeInfo", "/success            1  jvf.Success"):
        assert line in out
    assert "status:       complete" in out


def test_summary_without_rewards_says_na(tmp_path, capsys):
    path = tmp_path / "ep.mcap"
    _write(path, rewards=False)
    assert replay.main([str(path)]) == 0
    assert "return:       n/a" in capsys.readouterr().out
    assert replay.summary(read_log(path))["return"] is None


def test_frame(episode, tmp_path, capsys):
    from PIL import Image

    path, _, _, frames = episode
    out = tmp_path / "f7.png"
    assert replay.main([str(path), "--frame", "7", "--frame-out", str(out)]) == 0
    np.testing.assert_array_equal(np.asarray(Image.open(out).convert("RGB")), frames[7])

    bad = tmp_path / "f20.png"
    assert replay.main([str(path), "--frame", str(T), "--frame-out", str(bad)]) == 1
    err = capsys.readouterr().err
    assert f"frame {T} is out of range" in err and "valid: 0..19" in err
    assert not bad.exists()


def test_goal_image_missing_is_a_clear_error(episode, tmp_path, capsys):
    path = episode[0]
    out = tmp_path / "goal.png"
    assert replay.main([str(path), "--goal-image", str(out)]) == 1
    assert "has no goal image on /goal/image" in capsys.readouterr().err and not out.exists()


def test_video_gif(episode, tmp_path):
    import imageio.v3 as iio

    path, _, _, frames = episode
    out = tmp_path / "ep.gif"
    assert replay.main([str(path), "--video", str(out)]) == 0
    back = iio.imread(out, index=None)
    assert back.shape[0] == T and back.shape[1:3] == (16, 16)
    np.testing.assert_array_equal(back[..., :3], frames)
    assert iio.immeta(out, index=0)["duration"] == 100  # dt = 0.1 s per frame


def test_video_mp4_without_imageio_ffmpeg(episode, tmp_path, monkeypatch, capsys):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "imageio_ffmpeg" else real(name, *a))
    out = tmp_path / "ep.mp4"
    assert replay.main([str(episode[0]), "--video", str(out)]) == 1
    err = capsys.readouterr().err
    assert "imageio-ffmpeg" in err and ".gif" in err and not out.exists()
    assert replay.main([str(episode[0]), "--video", str(tmp_path / "ep.avi")]) == 1
    assert ".gif or .mp4" in capsys.readouterr().err


def test_resim_with_a_fake_env(episode, tmp_path, capsys):
    path, states, _, _ = episode
    seen = []

    def make_env(name, split):
        seen.append((name, split))
        return FakeEnv(name, split)

    r = replay.resim(read_log(path), make_env=make_env)
    assert seen == [("drawer", "test")]
    assert r.steps_compared == T and r.max_deviation < 1e-6
    np.testing.assert_allclose(r.resim_states, states, atol=1e-6)

    tampered = tmp_path / "tampered.mcap"
    _write(tampered, tamper=(7, 2, 0.25))
    r = replay.resim(read_log(tampered), make_env=make_env)
    assert r.worst_step == 7 and r.max_deviation == pytest.approx(0.25, abs=1e-5)
    assert r.per_dim[2] == pytest.approx(0.25, abs=1e-5) and r.per_dim[0] < 1e-6

    wrapped = tmp_path / "wrapped.mcap"  # an euler angle off by 2 pi is the same orientation
    _write(wrapped, tamper=(4, 4, 2 * np.pi))
    assert replay.resim(read_log(wrapped), make_env=make_env).max_deviation < 1e-5

    assert replay.main([str(path), "--resim"], make_env=make_env) == 0
    assert ": OK" in capsys.readouterr().out
    assert replay.main([str(tampered), "--resim", "--tol", "0.01"], make_env=make_env) == 3
    assert "MISMATCH" in capsys.readouterr().out


def test_broken_files_exit_2_without_traceback(episode, tmp_path, capsys):
    path, *_ = episode
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    # half the file: well inside the step messages (the schemas and the summary at the end take about a third)
    cut.write_bytes(data[: len(data) // 2])
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    p = subprocess.run([sys.executable, "-m", "jvf.replay", str(cut), "--frame", "0"], capture_output=True, text=True,
                       env=env, cwd=tmp_path, timeout=120)
    assert p.returncode == 2
    assert "Traceback" not in p.stdout + p.stderr
    assert "truncated or damaged" in p.stderr and "at byte" in p.stderr and "recovered" in p.stderr
    assert "status:       INCOMPLETE" in p.stdout and "env:          drawer" in p.stdout
    assert not (tmp_path / "cut_frame0.png").exists()  # exports need --allow-partial

    n = read_log(cut).num_steps
    assert 0 < n < T
    out = tmp_path / "partial.gif"
    assert replay.main([str(cut), "--video", str(out), "--allow-partial"]) == 0
    import imageio.v3 as iio

    assert iio.imread(out, index=None).shape[0] == len(read_log(cut).topic("/camera/image"))

    (tmp_path / "junk.mcap").write_bytes(b"definitely not mcap")
    for bad in (tmp_path / "missing.mcap", tmp_path / "junk.mcap"):
        capsys.readouterr()
        assert replay.main([str(bad)]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: cannot replay:") and ("no such episode log" in err or "not an MCAP" in err)
