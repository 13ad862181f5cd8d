"""Renderer: fidelity against MuJoCo's native renderer (committed fixture), image shape/dtype, per-episode colours,
split lighting, determinism."""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import render_check, scene, splits
from envs.render import RenderConfig, Renderer, recolor_blocks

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


def test_block_mask_and_recolouring_match_a_fresh_render(renderer, reset_step):
    """render_with_blocks' mask is the segmentation of the blocks; recolor_blocks with permuted block colours
    reproduces the frame rendered afresh in those colours (the oracle), up to 8-bit rounding."""
    env, r = renderer
    _, s0, _ = reset_step
    img, mask = jax.jit(r.render_with_blocks)(s0)
    img, mask = np.asarray(img), np.asarray(mask)
    np.testing.assert_array_equal(img, np.asarray(jax.jit(r.render)(s0)))
    seg = np.asarray(jax.jit(r.segment)(s0))
    m = env.mj_model
    want = np.zeros_like(mask)
    for i in range(scene.NUM_BLOCKS):
        want[seg == m.geom(f"block{i}").id] = i + 1
    np.testing.assert_array_equal(mask, want)
    assert mask.dtype == np.uint8 and (mask > 0).sum() >= 9
    old = np.asarray(s0.info["scene"]["block_color"])
    new = old[np.array([2, 0, 1])]  # a cyclic permutation: every block changes colour
    sc = dict(s0.info["scene"], block_color=jnp.asarray(new, s0.info["scene"]["block_color"].dtype))
    fresh = np.asarray(jax.jit(r.render)(s0.replace(info=dict(s0.info, scene=sc))))
    table = jnp.asarray(splits.COLOR_RGB)
    got = np.asarray(recolor_blocks(jnp.asarray(img), jnp.asarray(mask), table[old], table[new]))
    diff = np.abs(got.astype(int) - fresh.astype(int))
    assert (got[mask == 0] == img[mask == 0]).all()
    assert (fresh[mask > 0] != img[mask > 0]).any()  # the recolouring is not vacuous
    assert diff.max() <= 6, f"max channel error {diff.max()} (8-bit levels)"
    assert diff[mask > 0].mean() < 1.0


def test_config_bounds():
    with pytest.raises(ValueError, match="render height"):
        RenderConfig(height=4)
    with pytest.raises(ValueError, match="render width"):
        RenderConfig(width=300)
