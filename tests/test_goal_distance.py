"""experiments.goal_distance: the L1 between frame latents and the goal latent, and its refusals (no logs, no goal
image, an episode without a matching goal)."""
from __future__ import annotations

import numpy as np

from experiments import goal_distance as gd
from jvf.logs import EpisodeLogWriter

HW = (8, 8)


def _log(path, key, *, goal=None, frames=2):
    rng = np.random.default_rng(key)
    info = {"env": "drawer", "split": "train", "reset_key": np.array([key, 1], np.uint32), "dt": 0.1,
            "image_size": list(HW), "source": "plan", "planner": "cem-image" if goal is not None else "select"}
    with EpisodeLogWriter(path, info=info) as w:
        w.write_instruction({"task": "drawer"}, "open the drawer")
        if goal is not None:
            w.write_goal_image(goal)
        for t in range(frames):
            w.write_step(t, state=np.zeros(7, np.float32), image=rng.integers(0, 256, (*HW, 3), dtype=np.uint8))


def test_distances_is_the_mean_abs_latent_difference():
    enc = lambda x: np.asarray(x, np.float64).reshape(len(x), 4, -1) / 255.0  # noqa: E731  a stand-in encoder
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (3, *HW, 3), dtype=np.uint8)
    goal = rng.integers(0, 256, (*HW, 3), dtype=np.uint8)
    d = gd.distances(enc, frames, goal)
    expected = [np.mean(np.abs(f.astype(np.float64) - goal.astype(np.float64))) / 255.0 for f in frames]
    np.testing.assert_allclose(d, expected, rtol=1e-12)
    assert gd.distances(enc, goal[None], goal)[0] == 0.0


def test_refusals(tmp_path, capsys):
    out = tmp_path / "out.json"
    assert gd.main(["--ckpt", "x", "--logs", str(tmp_path / "none"), "--out", str(out)]) == 2
    assert "no .mcap logs" in capsys.readouterr().err
    (tmp_path / "select").mkdir()
    _log(tmp_path / "select" / "e0.mcap", 3)
    assert gd.main(["--ckpt", "x", "--logs", str(tmp_path / "select"), "--out", str(out)]) == 2
    assert "none of the logs has a goal image" in capsys.readouterr().err
    (tmp_path / "b1").mkdir()
    _log(tmp_path / "b1" / "e0.mcap", 4, goal=np.zeros((*HW, 3), np.uint8))  # another episode's goal
    assert gd.main(["--ckpt", "x", "--logs", str(tmp_path / "b1"), str(tmp_path / "select"), "--out", str(out)]) == 2
    assert "no goal image for its reset key [3, 1]" in capsys.readouterr().err
    assert not out.exists()
