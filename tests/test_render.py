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


def _project(m, d, cam: int, p, size: int):
    """Pixel (row, col) of world point p in camera ``cam`` of MuJoCo C data ``d`` (pinhole, MuJoCo's axes)."""
    R = d.cam_xmat[cam].reshape(3, 3)  # columns: camera x (right), y (up), z (backward) in world
    q = R.T @ (np.asarray(p) - d.cam_xpos[cam])
    t = np.tan(np.radians(m.cam_fovy[cam]) / 2)
    u, v = q[0] / -q[2] / t, q[1] / -q[2] / t  # in [-1, 1] inside the frame
    return int((1 - v) / 2 * size), int((u + 1) / 2 * size)


@pytest.mark.parametrize("camera", list(scene.CAMERAS))
def test_every_camera_sees_the_objects_where_mujoco_projects_them(env_factory, reset_step, camera):
    """Oracle: MuJoCo C's camera pose and field of view. The pixel onto which MuJoCo projects each block's centre
    shows that block in our render, and the camera frames every object the tasks need (blocks, bowls, handle)."""
    import mujoco

    env, s0, _ = reset_step
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(s0.pipeline_state.qpos)
    d.mocap_pos[:] = np.asarray(s0.pipeline_state.mocap_pos)
    mujoco.mj_forward(m, d)
    cam = m.camera(camera).id
    pos, tgt, fovy = scene.CAMERAS[camera]
    np.testing.assert_allclose(d.cam_xpos[cam], pos, atol=1e-6)
    look = d.cam_xmat[cam].reshape(3, 3)[:, 2] * -1.0
    np.testing.assert_allclose(look, (np.subtract(tgt, pos)) / np.linalg.norm(np.subtract(tgt, pos)), atol=1e-4)
    assert m.cam_fovy[cam] == pytest.approx(fovy)
    seg = np.asarray(jax.jit(Renderer(env, RenderConfig(64, 64, camera)).segment)(s0))
    for i in range(scene.NUM_BLOCKS):
        gid = m.geom(f"block{i}").id
        r, c = _project(m, d, cam, d.geom_xpos[gid], 64)
        assert seg[r, c] == gid, (camera, f"block{i}", (r, c), int(seg[r, c]))
    for name in ("block0", "block1", "block2", "bowl0", "bowl1", "handle"):
        assert (seg == m.geom(name).id).sum() >= 3, (camera, name)
