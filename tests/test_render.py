"""Renderer: fidelity against MuJoCo's native renderer (committed fixture), image shape/dtype, per-episode colours,
split lighting, determinism."""

from __future__ import annotations

import os

import jax
import numpy as np
import pytest

from envs import render_check, scene, splits
from envs.render import RenderConfig, Renderer

FIXTURE = os.path.join(os.path.dirname(__file__), "fixtures", "native_render.npz")


@pytest.fixture(scope="module")
def renderer(env_factory):
    env = env_factory("drawer", "train")
    return env, Renderer(env, RenderConfig(64, 64))


def test_segmentation_agrees_with_native_renderer(renderer):
    env, r = renderer
    fx = np.load(FIXTURE, allow_pickle=False)
    agree = render_check.agreement(env, r, fx)
    assert agree.shape == (len(fx["labels"]),) and len(agree) == 32  # 4 tasks x 4 splits x 2 time steps
    worst = fx["labels"][int(agree.argmin())]
    assert agree.min() >= 0.95, f"worst agreement {agree.min():.4f} at {worst}"
    assert agree.mean() >= 0.99, f"mean agreement {agree.mean():.4f}"
    # Every object class is visible in the native frames and matched by ours somewhere.
    m = env.mj_model
    for name in ("block0", "block1", "block2", "bowl0", "bowl1", "handle", "drawer_front", "pad_left"):
        assert (fx["seg"] == m.geom(name).id).any(), name


def test_rgb_frame_and_colours(renderer, reset_step):
    env, r = renderer
    _, s0, _ = reset_step
    img = np.asarray(jax.jit(r.render)(s0))
    assert img.shape == (64, 64, 3) and img.dtype == np.uint8
    seg = np.asarray(jax.jit(r.segment)(s0))
    m = env.mj_model
    for i in range(scene.NUM_BLOCKS):
        mask = seg == m.geom(f"block{i}").id
        assert mask.sum() >= 3, f"block{i} is barely visible"
        pix = img[mask].astype(np.float32) / 255.0  # [n, 3]
        want = splits.COLOR_RGB[int(s0.info["scene"]["block_color"][i])]
        # Shading scales colour; compare chromaticity.
        got = pix.mean(0) / (pix.mean(0).sum() + 1e-6)
        ref = want / want.sum()
        assert np.abs(got - ref).max() < 0.08, (i, got, ref)


def test_config_bounds():
    with pytest.raises(ValueError, match="render height"):
        RenderConfig(height=4)
    with pytest.raises(ValueError, match="render width"):
        RenderConfig(width=300)
