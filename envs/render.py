"""A pure-JAX ray-caster over the scene's primitive geoms: RGB camera images, batched with vmap, on any device.

Why not MuJoCo's renderer: it needs GL (OSMesa/EGL) and does not batch; MJX's batch renderer needs warp on CUDA.
Why not ``mjx.ray``: it has no cylinders (our bowls) and is slow over meshes. Here every pixel ray is intersected
analytically with every geom of group ``scene.RENDER_GROUP`` (planes, spheres, capsules, cylinders, boxes), the
nearest hit is shaded with one directional key light plus ambient (no shadows), and per-episode colours, light and
floor texture come from ``state.info["scene"]``. The camera model is MuJoCo's: it looks along its -z axis, x right,
y up, with vertical field of view ``cam_fovy``; pixel (i, j) is sampled at its centre.

The fidelity check (``tests/test_render.py``) compares the geom segmentation with MuJoCo's native renderer on the
same states and the same geom group.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs import scene, splits

INF = 1e6
AMBIENT = 0.38
MAX_SIZE = 224


@dataclasses.dataclass(frozen=True)
class RenderConfig:
    height: int = 64
    width: int = 64
    camera: str = "front"

    def __post_init__(self):
        for name in ("height", "width"):
            v = getattr(self, name)
            if not (isinstance(v, int) and 8 <= v <= MAX_SIZE):
                raise ValueError(f"render {name} must be an int in [8, {MAX_SIZE}], got {v!r}")


def _pixel_dirs(cfg: RenderConfig, fovy_deg: float) -> np.ndarray:
    """Camera-frame ray directions [H*W, 3] (unnormalised; -z forward)."""
    t = math.tan(math.radians(fovy_deg) / 2)
    aspect = cfg.width / cfg.height
    xs = ((np.arange(cfg.width) + 0.5) / cfg.width * 2 - 1) * t * aspect
    ys = (1 - (np.arange(cfg.height) + 0.5) / cfg.height * 2) * t
    X, Y = np.meshgrid(xs, ys)  # [H, W]
    d = np.stack([X, Y, -np.ones_like(X)], -1).reshape(-1, 3)
    return (d / np.linalg.norm(d, axis=-1, keepdims=True)).astype(np.float32)


def _hit_plane(o, d, size):
    t = jnp.where(d[2] < -1e-9, -o[2] / jnp.where(d[2] < -1e-9, d[2], -1.0), INF)
    t = jnp.where(t > 1e-6, t, INF)
    return t, jnp.array([0.0, 0.0, 1.0])


def _hit_sphere(o, d, size):
    r = size[0]
    b = jnp.dot(o, d)
    c = jnp.dot(o, o) - r * r
    disc = b * b - c
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    t0, t1 = -b - sq, -b + sq
    t = jnp.where(t0 > 1e-6, t0, jnp.where(t1 > 1e-6, t1, INF))
    t = jnp.where(disc >= 0, t, INF)
    n = o + t * d
    return t, n / (jnp.linalg.norm(n) + 1e-9)


def _hit_tube(o, d, r, hl):
    """Infinite cylinder x^2+y^2=r^2 restricted to |z| <= hl. -> (t, normal)."""
    a = d[0] ** 2 + d[1] ** 2
    b = o[0] * d[0] + o[1] * d[1]
    c = o[0] ** 2 + o[1] ** 2 - r * r
    disc = b * b - a * c
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    a_safe = jnp.where(a > 1e-12, a, 1.0)
    t0, t1 = (-b - sq) / a_safe, (-b + sq) / a_safe
    z0, z1 = o[2] + t0 * d[2], o[2] + t1 * d[2]
    ok0 = (t0 > 1e-6) & (jnp.abs(z0) <= hl)
    ok1 = (t1 > 1e-6) & (jnp.abs(z1) <= hl)
    t = jnp.where(ok0, t0, jnp.where(ok1, t1, INF))
    t = jnp.where((disc >= 0) & (a > 1e-12), t, INF)
    p = o + t * d
    n = jnp.array([p[0], p[1], 0.0])
    return t, n / (jnp.linalg.norm(n) + 1e-9)


def _hit_capsule(o, d, size):
    r, hl = size[0], size[1]
    t_tube, n_tube = _hit_tube(o, d, r, hl)
    best_t, best_n = t_tube, n_tube
    for zc in (hl, -hl):
        c = jnp.array([0.0, 0.0, 1.0]) * zc
        t_s, n_s = _hit_sphere(o - c, d, size)
        better = t_s < best_t
        best_t = jnp.where(better, t_s, best_t)
        best_n = jnp.where(better, n_s, best_n)
    return best_t, best_n


def _hit_cylinder(o, d, size):
    r, hh = size[0], size[1]
    best_t, best_n = _hit_tube(o, d, r, hh)
    for zc, nz in ((hh, 1.0), (-hh, -1.0)):
        dz = jnp.where(jnp.abs(d[2]) > 1e-9, d[2], 1e-9)
        t = (zc - o[2]) / dz
        p = o + t * d
        ok = (t > 1e-6) & (p[0] ** 2 + p[1] ** 2 <= r * r)
        t = jnp.where(ok, t, INF)
        better = t < best_t
        best_t = jnp.where(better, t, best_t)
        best_n = jnp.where(better, jnp.array([0.0, 0.0, nz]), best_n)
    return best_t, best_n


def _hit_box(o, d, size):
    inv = 1.0 / jnp.where(jnp.abs(d) > 1e-9, d, 1e-9)
    t1 = (-size - o) * inv
    t2 = (size - o) * inv
    tmin = jnp.minimum(t1, t2)
    tmax = jnp.maximum(t1, t2)
    t_near = jnp.max(tmin)
    t_far = jnp.min(tmax)
    axis = jnp.argmax(tmin)
    hit = (t_near <= t_far) & (t_far > 1e-6)
    t = jnp.where(hit, jnp.where(t_near > 1e-6, t_near, t_far), INF)
    n = -jnp.sign(d) * (jnp.arange(3) == axis)
    return t, n


_TYPES = {
    int(mujoco.mjtGeom.mjGEOM_PLANE): 0, int(mujoco.mjtGeom.mjGEOM_SPHERE): 1,
    int(mujoco.mjtGeom.mjGEOM_CAPSULE): 2, int(mujoco.mjtGeom.mjGEOM_CYLINDER): 3,
    int(mujoco.mjtGeom.mjGEOM_BOX): 4,
}
_HIT_FNS = (_hit_plane, _hit_sphere, _hit_capsule, _hit_cylinder, _hit_box)


class Renderer:
    """``render(state) -> uint8 [H, W, 3]`` and ``segment(state) -> int32 [H, W]`` (geom id, -1 = none) for ONE
    env state of a ``envs.core.TabletopEnv``; vmap for batches. Pure functions of the state."""

    def __init__(self, env, cfg: RenderConfig = RenderConfig()):
        m = env.mj_model
        self.cfg = cfg
        geoms = [g for g in range(m.ngeom) if m.geom_group[g] == scene.RENDER_GROUP]
        bad = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in geoms if int(m.geom_type[g]) not in _TYPES]
        if bad:
            raise ValueError(f"render group holds geoms of unsupported types: {bad}")
        self.geom_ids = np.asarray(geoms, np.int32)  # [G]
        self.types = np.asarray([_TYPES[int(m.geom_type[g])] for g in geoms], np.int32)
        self.sizes = m.geom_size[geoms].astype(np.float32)  # [G, 3]
        self.base_rgb = m.geom_rgba[geoms, :3].astype(np.float32)
        cam = m.camera(cfg.camera).id
        self.cam_id = int(cam)
        self.dirs = _pixel_dirs(cfg, float(m.cam_fovy[cam]))  # [P, 3]
        gid = {int(g): i for i, g in enumerate(geoms)}
        self.block_slots = np.asarray([gid[m.geom(f"block{i}").id] for i in range(scene.NUM_BLOCKS)])
        self.bowl_slots = np.asarray([gid[m.geom(f"bowl{i}").id] for i in range(scene.NUM_BOWLS)])
        self.floor_slot = gid[m.geom("floor").id]

    def _trace(self, d):
        """-> (t [P], slot [P], normal_world [P, 3], hit point [P, 3])."""
        o = d.cam_xpos[self.cam_id]  # [3]
        R = d.cam_xmat[self.cam_id]  # [3, 3]
        dirs = self.dirs @ R.T  # [P, 3] world
        gpos = d.geom_xpos[self.geom_ids]  # [G, 3]
        gmat = d.geom_xmat[self.geom_ids]  # [G, 3, 3]
        types = jnp.asarray(self.types)
        sizes = jnp.asarray(self.sizes)

        def per_geom(p, Rg, typ, size, dw):
            ol = Rg.T @ (o - p)
            dl = Rg.T @ dw
            t, n = jax.lax.switch(typ, _HIT_FNS, ol, dl, size)
            return t, Rg @ n

        def per_ray(dw):
            t, n = jax.vmap(per_geom, in_axes=(0, 0, 0, 0, None))(gpos, gmat, types, sizes, dw)  # [G], [G, 3]
            k = jnp.argmin(t)
            return t[k], k, n[k]

        t, slot, n = jax.vmap(per_ray)(dirs)
        return t, slot, n, o + t[:, None] * dirs

    def _colors(self, info):
        sc = info["scene"]
        rgb = jnp.asarray(self.base_rgb)
        table = jnp.asarray(splits.COLOR_RGB)
        rgb = rgb.at[self.block_slots].set(table[sc["block_color"]])
        rgb = rgb.at[self.bowl_slots].set(table[sc["bowl_color"]])
        return rgb.at[self.floor_slot].set(sc["floor_rgb"])

    def _image(self, state):
        """-> (uint8 [H, W, 3] image, slot [P] of the geom each pixel ray hits, hit [P] bool)."""
        d = state.pipeline_state
        sc = state.info["scene"]
        t, slot, n, p = self._trace(d)
        rgb = self._colors(state.info)[slot]  # [P, 3]
        checker = ((jnp.floor(p[:, 0] / 0.08) + jnp.floor(p[:, 1] / 0.08)) % 2).astype(jnp.float32)
        is_floor = slot == self.floor_slot
        rgb = rgb * jnp.where(is_floor, 1.0 - sc["floor_checker"] * checker, 1.0)[:, None]
        lam = jnp.maximum(0.0, -(n @ sc["light_dir"]))
        shade = AMBIENT + sc["light_intensity"] * lam
        img = jnp.clip(rgb * shade[:, None], 0.0, 1.0)
        img = jnp.where((t < INF)[:, None], img, jnp.array([0.55, 0.65, 0.8]))
        img = (img * 255 + 0.5).astype(jnp.uint8).reshape(self.cfg.height, self.cfg.width, 3)
        return img, slot, t < INF

    def render(self, state) -> jax.Array:
        """-> uint8 [H, W, 3]."""
        return self._image(state)[0]

    def render_with_blocks(self, state) -> tuple[jax.Array, jax.Array]:
        """-> (uint8 [H, W, 3] image, uint8 [H, W] block mask: k + 1 where pixel shows block k, 0 elsewhere), from
        one trace. The mask lets ``recolor_blocks`` repaint the blocks afterwards (colour augmentation)."""
        img, slot, hit = self._image(state)
        match = (slot[:, None] == jnp.asarray(self.block_slots)[None]) & hit[:, None]  # [P, NUM_BLOCKS]
        mask = jnp.where(match.any(1), jnp.argmax(match, axis=1) + 1, 0).astype(jnp.uint8)
        return img, mask.reshape(self.cfg.height, self.cfg.width)

    def segment(self, state) -> jax.Array:
        """-> int32 [H, W]: MuJoCo geom id hit by each pixel ray, -1 where none."""
        t, slot, _, _ = self._trace(state.pipeline_state)
        ids = jnp.where(t < INF, jnp.asarray(self.geom_ids)[slot], -1)
        return ids.reshape(self.cfg.height, self.cfg.width)


def recolor_blocks(image: jax.Array, block_mask: jax.Array, old_rgb: jax.Array, new_rgb: jax.Array) -> jax.Array:
    """Repaint the blocks of a rendered frame: image uint8 [H, W, 3], block_mask uint8 [H, W] (``render_with_blocks``),
    old_rgb / new_rgb f32 [NUM_BLOCKS, 3] (block k's albedo in the frame / wanted) -> uint8 [H, W, 3].

    The renderer shades a block pixel as clip(albedo * shade) with one scalar shade per pixel. The shade is recovered
    by least squares over the unsaturated channels (all channels if every one is saturated), then the new albedo is
    shaded the same way. Pixels off the blocks, and those of a block whose colour stays, are returned unchanged.
    Exact up to 8-bit rounding where a channel is unsaturated; ``tests/test_render.py`` compares with a fresh render
    in the new colours.
    """
    px = image.astype(jnp.float32) / 255.0  # [H, W, 3]
    k = jnp.clip(block_mask.astype(jnp.int32) - 1, 0, old_rgb.shape[0] - 1)  # [H, W]
    a_old, a_new = old_rgb[k], new_rgb[k]  # [H, W, 3]
    w = (image < 255).astype(jnp.float32)
    w = jnp.where(w.sum(-1, keepdims=True) > 0, w, 1.0)
    shade = (w * px * a_old).sum(-1) / jnp.maximum((w * a_old * a_old).sum(-1), 1e-6)  # [H, W]
    out = (jnp.clip(a_new * shade[..., None], 0.0, 1.0) * 255 + 0.5).astype(jnp.uint8)
    repaint = (block_mask > 0) & (a_new != a_old).any(-1)  # a block keeping its colour keeps its pixels exactly
    return jnp.where(repaint[..., None], out, image)
