"""Rebuild render-ready MJX data from logged qpos/mocap and compare the ray-caster's segmentation with MuJoCo's
native renderer (the fidelity check). Used by tests/test_render.py and experiments/render_fidelity.py."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx


class _DataOnly:
    """The part of a State the segmentation reads."""

    def __init__(self, d):
        self.pipeline_state = d


def make_segmenter(env, renderer):
    """-> jitted f(qpos [nq], mocap [nmocap, 3]) -> int32 [H, W] geom ids."""

    @jax.jit
    def seg(qpos, mocap):
        d = mjx.make_data(env.mx).replace(qpos=qpos, mocap_pos=mocap)
        d = mjx.camlight(env.mx, mjx.kinematics(env.mx, d))
        return renderer.segment(_DataOnly(d))

    return seg


def agreement(env, renderer, fixture) -> np.ndarray:
    """Per-state fraction of pixels whose geom id matches the native segmentation -> [S]."""
    seg = make_segmenter(env, renderer)
    out = []
    for q, mc, native in zip(fixture["qpos"], fixture["mocap"], fixture["seg"]):
        mine = np.asarray(seg(jnp.asarray(q, jnp.float32), jnp.asarray(mc, jnp.float32)))
        out.append(float((mine == native).mean()))
    return np.asarray(out)
