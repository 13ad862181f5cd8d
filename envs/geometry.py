"""Rotation helpers in pure JAX (jnp). Euler angles are EXTRINSIC x-y-z: R = Rz(yaw) @ Ry(pitch) @ Rx(roll)."""

from __future__ import annotations

import jax.numpy as jnp


def euler_to_mat(e):
    """e [3] (roll, pitch, yaw), extrinsic xyz -> R [3, 3]."""
    r, p, y = e[0], e[1], e[2]
    cr, sr, cp, sp, cy, sy = jnp.cos(r), jnp.sin(r), jnp.cos(p), jnp.sin(p), jnp.cos(y), jnp.sin(y)
    return jnp.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def mat_to_euler(R):
    """R [3, 3] -> extrinsic xyz euler [3] (roll, pitch, yaw); pitch in [-pi/2, pi/2]."""
    pitch = jnp.arcsin(jnp.clip(-R[2, 0], -1.0, 1.0))
    roll = jnp.arctan2(R[2, 1], R[2, 2])
    yaw = jnp.arctan2(R[1, 0], R[0, 0])
    return jnp.stack([roll, pitch, yaw])


def rotvec_from_mat(R):
    """R [3, 3] -> axis-angle vector [3] (angle in [0, pi)). Stable near identity (small-angle branch)."""
    cos = jnp.clip((jnp.trace(R) - 1.0) * 0.5, -1.0, 1.0)
    angle = jnp.arccos(cos)
    v = jnp.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])  # = 2 sin(angle) axis
    sin = jnp.sin(angle)
    small = sin < 1e-4
    scale = jnp.where(small, 0.5 + angle**2 / 12.0, angle / (2.0 * jnp.where(small, 1.0, sin)))
    return v * scale


def mat_to_quat(R):
    """R [3, 3] -> unit quaternion [4] (w, x, y, z), w >= 0 branch chosen by the largest diagonal term."""
    t = jnp.trace(R)
    cands = jnp.array([
        [1.0 + t, R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]],
        [R[2, 1] - R[1, 2], 1.0 + R[0, 0] - R[1, 1] - R[2, 2], R[0, 1] + R[1, 0], R[0, 2] + R[2, 0]],
        [R[0, 2] - R[2, 0], R[0, 1] + R[1, 0], 1.0 - R[0, 0] + R[1, 1] - R[2, 2], R[1, 2] + R[2, 1]],
        [R[1, 0] - R[0, 1], R[0, 2] + R[2, 0], R[1, 2] + R[2, 1], 1.0 - R[0, 0] - R[1, 1] + R[2, 2]],
    ])
    i = jnp.argmax(jnp.array([t, R[0, 0], R[1, 1], R[2, 2]]))
    q = cands[i]
    q = q / jnp.linalg.norm(q)
    return q * jnp.where(q[0] < 0, -1.0, 1.0)
