"""jvf's MuJoCo MJX manipulation suite: a Franka Panda on a table with a drawer cabinet, three blocks and two
bowls; tasks drawer / pick / place / stack; instruction templates and paraphrases; scripted experts; a pure-JAX
renderer. This package imports nothing from ``jvf``.
"""

import contextlib as _contextlib
import io as _io

# mujoco.mjx prints at import time that the optional warp backend is missing; jvf never uses warp.
with _contextlib.redirect_stdout(_io.StringIO()):
    from mujoco import mjx as _mjx  # noqa: F401

from envs.core import ACTION_DIM, ACTION_HIGH, ACTION_LOW, CONTROL_DT, STATE_DIM, EnvError, TabletopEnv  # noqa: E402
from envs.registry import ENV_NAMES, make, register_gymnasium  # noqa: E402
from envs.splits import COLOR_NAMES, SCENE_SPLITS  # noqa: E402
from envs.tasks import ALL_SPECS, NUM_INSTRUCTIONS, TASK_NAMES  # noqa: E402

__all__ = [
    "ACTION_DIM", "ACTION_HIGH", "ACTION_LOW", "CONTROL_DT", "STATE_DIM", "EnvError", "TabletopEnv", "ENV_NAMES",
    "make", "register_gymnasium", "COLOR_NAMES", "SCENE_SPLITS", "ALL_SPECS", "NUM_INSTRUCTIONS", "TASK_NAMES",
]
