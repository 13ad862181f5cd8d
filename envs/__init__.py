"""jvf's MuJoCo MJX manipulation suite: a Franka Panda on a table with a drawer cabinet, three blocks and two
bowls; tasks drawer / pick / place / stack; instruction templates and paraphrases; scripted experts; a pure-JAX
renderer. This package imports nothing from ``jvf``.
"""

import contextlib as _contextlib
import io as _io
import os as _os

# Off: XLA's concurrency-optimised CPU scheduler, under which jaxlib 0.10.2's batched LAPACK kernels (MJX's Cholesky
# factorisations, vmapped over a batch) deadlock on a 2-core CPU. Set before any computation, since XLA reads
# XLA_FLAGS once; a value the user gave is kept. jvf/__init__.py explains it and sets the same (no jvf import here).
_SCHEDULER_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler"
if _SCHEDULER_FLAG not in _os.environ.get("XLA_FLAGS", ""):
    _os.environ["XLA_FLAGS"] = f"{_os.environ.get('XLA_FLAGS', '')} {_SCHEDULER_FLAG}=false".strip()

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
