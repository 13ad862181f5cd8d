"""The environment for CLI subprocesses in tests: CPU, and the same persistent compilation cache as the test run."""
from __future__ import annotations

import os


def subprocess_env() -> dict[str, str]:
    env = dict(os.environ)
    env.setdefault("JAX_PLATFORMS", "cpu")
    # The in-run caching of compiled programs is what makes these subprocesses quick; the key is the program.
    env["JAX_COMPILATION_CACHE_DIR"] = os.environ.get("JAX_COMPILATION_CACHE_DIR",
                                                      os.path.expanduser("~/.cache/jvf/jax"))
    return env
