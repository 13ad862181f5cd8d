"""Tasks, instruction specs and success predicates, all measured from simulator state.

An instruction spec is an int32 array [3] = (task_id, a, b):
  - drawer: (0, 0, 0)                       "open the drawer"   success: slide joint >= 0.12 m out
  - pick:   (1, block, 0)                   "pick up the {a} block"  success: block bottom >= 5 cm above the table,
                                            and the block is between the fingers
  - place:  (2, block, bowl)                "put the {a} block in the {b} bowl"  success: block rests inside the
                                            bowl's rim, released, nearly at rest
  - stack:  (3, block, other block)         "stack the {a} block on the {b} block"  success: on top (centred,
                                            touching), released, and both at rest
The drawer threshold follows CALVIN (+0.12 m; RLBench uses 0.15). Success is a pure function of an
``ObjectState`` summary and a spec, so it can be evaluated for ANY instruction of the scene (relabelling).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs.scene import BLOCK_HALF, BOWL_RADIUS, NUM_BLOCKS, NUM_BOWLS

TASK_IDS = {"drawer": 0, "pick": 1, "place": 2, "stack": 3}
TASK_NAMES = tuple(TASK_IDS)
DRAWER_SUCCESS = 0.12
PICK_HEIGHT = 0.05


def _all_specs() -> np.ndarray:
    rows = [(0, 0, 0)]
    rows += [(1, i, 0) for i in range(NUM_BLOCKS)]
    rows += [(2, i, j) for i in range(NUM_BLOCKS) for j in range(NUM_BOWLS)]
    rows += [(3, i, j) for i in range(NUM_BLOCKS) for j in range(NUM_BLOCKS) if i != j]
    return np.asarray(rows, np.int32)


ALL_SPECS = _all_specs()  # [16, 3]: every instruction of the scene
NUM_INSTRUCTIONS = len(ALL_SPECS)
TASK_SPEC_ROWS = {name: np.nonzero(ALL_SPECS[:, 0] == tid)[0] for name, tid in TASK_IDS.items()}


def spec_rows(specs) -> np.ndarray:
    """specs int [E, 3] -> int32 [E]: each spec's row in ALL_SPECS, -1 where it is not a scene instruction."""
    match = (np.asarray(specs).reshape(-1, 3)[:, None, :] == ALL_SPECS[None]).all(-1)  # [E, 16]
    return np.where(match.any(1), match.argmax(1), -1).astype(np.int32)


class ObjectState(NamedTuple):
    """What the predicates read. Shapes for one env."""
    block_pos: jax.Array  # [3, 3]
    block_vel: jax.Array  # [3, 3] linear velocity
    block_yaw: jax.Array  # [3] yaw of each block (rad)
    bowl_pos: jax.Array  # [2, 3]
    drawer: jax.Array  # [] slide joint, metres out
    grip: jax.Array  # [] gripper opening in [0, 1]
    pad_mid: jax.Array  # [3] midpoint between the finger pads


def held(obj: ObjectState, i) -> jax.Array:
    """Block i is between the fingers (close to the pad midpoint, gripper not wide open)."""
    return (jnp.linalg.norm(obj.block_pos[i] - obj.pad_mid) < 0.03) & (obj.grip < 0.75)


def success(obj: ObjectState, spec: jax.Array) -> jax.Array:
    """spec int32 [3] -> bool []. Pure; vmap over specs to relabel with every instruction."""
    task, a, b = spec[0], spec[1], spec[2]
    pa = obj.block_pos[a]
    still_a = jnp.linalg.norm(obj.block_vel[a]) < 0.05
    drawer_ok = obj.drawer >= DRAWER_SUCCESS
    pick_ok = (pa[2] - BLOCK_HALF >= PICK_HEIGHT) & held(obj, a)
    bowl = obj.bowl_pos[jnp.clip(b, 0, NUM_BOWLS - 1)]
    in_bowl = jnp.linalg.norm(pa[:2] - bowl[:2]) < BOWL_RADIUS - 0.012
    place_ok = in_bowl & (pa[2] < BLOCK_HALF + 0.015) & ~held(obj, a) & still_a
    pb = obj.block_pos[b]
    dz = pa[2] - pb[2]
    on_top = (jnp.linalg.norm(pa[:2] - pb[:2]) < 0.025) & (dz > 2 * BLOCK_HALF - 0.008) & (dz < 2 * BLOCK_HALF + 0.008)
    stack_ok = on_top & (pb[2] < BLOCK_HALF + 0.01) & ~held(obj, a) & still_a & (a != b)
    return jnp.select([task == 0, task == 1, task == 2, task == 3], [drawer_ok, pick_ok, place_ok, stack_ok], False)


def success_all(obj: ObjectState) -> jax.Array:
    """-> bool [16]: success of every scene instruction (ALL_SPECS order)."""
    return jax.vmap(lambda s: success(obj, s))(jnp.asarray(ALL_SPECS))
