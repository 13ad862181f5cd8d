"""Success predicates on constructed states: positive and negative cases per task, including the wrong colour."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from envs import scene, tasks

H = scene.BLOCK_HALF


def obj(block_pos, *, grip=1.0, pad_mid=(0.45, 0.0, 0.3), drawer=0.0, vel=None, bowls=((0.33, 0.11, 0), (0.43, 0.21, 0))):
    bp = jnp.asarray(block_pos, jnp.float32)
    return tasks.ObjectState(
        block_pos=bp, block_vel=jnp.zeros_like(bp) if vel is None else jnp.asarray(vel, jnp.float32),
        block_yaw=jnp.zeros(3), bowl_pos=jnp.asarray(bowls, jnp.float32), drawer=jnp.float32(drawer),
        grip=jnp.float32(grip), pad_mid=jnp.asarray(pad_mid, jnp.float32))


TABLE = [(0.33, -0.2, H), (0.41, -0.14, H), (0.33, -0.06, H)]


def ok(o, spec):
    return bool(tasks.success(o, jnp.asarray(spec, jnp.int32)))


def test_all_specs_table():
    assert tasks.ALL_SPECS.shape == (16, 3)
    assert len({tuple(r) for r in tasks.ALL_SPECS}) == 16
    assert all(r[1] != r[2] for r in tasks.ALL_SPECS if r[0] == 3)


def test_drawer():
    assert ok(obj(TABLE, drawer=0.13), (0, 0, 0))
    assert ok(obj(TABLE, drawer=0.12), (0, 0, 0))
    assert not ok(obj(TABLE, drawer=0.11), (0, 0, 0))


def test_pick_positive_and_wrong_block():
    lifted = [TABLE[0], (0.41, -0.14, H + 0.08), TABLE[2]]
    o = obj(lifted, grip=0.48, pad_mid=(0.41, -0.14, H + 0.08))
    assert ok(o, (1, 1, 0))
    assert not ok(o, (1, 0, 0)) and not ok(o, (1, 2, 0))  # other colours are not lifted
    # Lifted but not between the fingers (e.g. balanced on something): not a pick.
    assert not ok(obj(lifted, grip=0.48, pad_mid=(0.3, 0.2, 0.3)), (1, 1, 0))
    # Between the fingers but not high enough.
    low = [TABLE[0], (0.41, -0.14, H + 0.03), TABLE[2]]
    assert not ok(obj(low, grip=0.48, pad_mid=(0.41, -0.14, H + 0.03)), (1, 1, 0))


def test_place_positive_wrong_bowl_and_held():
    in_bowl1 = [TABLE[0], TABLE[1], (0.43, 0.21, H)]
    o = obj(in_bowl1)
    assert ok(o, (2, 2, 1))
    assert not ok(o, (2, 2, 0))  # wrong bowl colour
    assert not ok(o, (2, 0, 1))  # wrong block colour
    # Still held by the gripper: not released.
    assert not ok(obj(in_bowl1, grip=0.48, pad_mid=(0.43, 0.21, H)), (2, 2, 1))
    # Moving fast: not at rest.
    assert not ok(obj(in_bowl1, vel=[(0, 0, 0), (0, 0, 0), (0.3, 0, 0)]), (2, 2, 1))
    # Outside the rim.
    assert not ok(obj([TABLE[0], TABLE[1], (0.43, 0.21 + 0.06, H)]), (2, 2, 1))


def test_stack_positive_wrong_order_and_held():
    stacked = [TABLE[0], (0.33, -0.2, 3 * H), TABLE[2]]
    o = obj(stacked)
    assert ok(o, (3, 1, 0))
    assert not ok(o, (3, 0, 1))  # reversed
    assert not ok(o, (3, 1, 2))  # on the wrong block
    assert not ok(obj(stacked, grip=0.48, pad_mid=(0.33, -0.2, 3 * H)), (3, 1, 0))
    offset = [TABLE[0], (0.33 + 0.03, -0.2, 3 * H), TABLE[2]]
    assert not ok(obj(offset), (3, 1, 0))


def test_success_all_relabels_every_instruction():
    stacked = [TABLE[0], (0.33, -0.2, 3 * H), TABLE[2]]
    labels = np.asarray(tasks.success_all(obj(stacked, drawer=0.15)))
    assert labels.shape == (16,)
    expected = {(0, 0, 0), (3, 1, 0)}
    got = {tuple(int(v) for v in tasks.ALL_SPECS[i]) for i in np.nonzero(labels)[0]}
    assert got == expected


def test_spec_rows_finds_each_instruction_and_marks_unknown_specs():
    from envs.tasks import ALL_SPECS, spec_rows

    assert spec_rows(ALL_SPECS).tolist() == list(range(len(ALL_SPECS)))
    assert spec_rows([[1, 0, 2], [0, 0, 0]]).tolist() == [-1, 0]  # pick's b is always 0: [1, 0, 2] is no instruction
