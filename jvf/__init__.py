"""jvf: JEPA, Value, Flow.

A frozen visual encoder and an action-conditioned latent predictor (V-JEPA 2-AC style) say which futures are
possible; a language-conditioned value function says which are desirable; a task-agnostic flow-matching prior
proposes action chunks; model-predictive control executes the best chunk and re-plans.
"""

__version__ = "0.1.0"

import os as _os

# jaxlib 0.10.2 (the registry's newest on Python 3.11) deadlocks on a 2-core CPU when two batched LAPACK calls (MJX's
# Cholesky factorisations, vmapped over episodes) run at once: each blocks an intra-op pool thread until its batch's
# tasks finish, and when every pool thread blocks that way nothing is left to run the tasks. XLA's
# concurrency-optimised HLO scheduler is what puts independent factorisations side by side; with it off, the same
# programs finish (README, "A CPU hang in batched LAPACK"). It is a CPU-only option, known to jaxlib 0.10.2 and 0.11.2;
# XLA reads XLA_FLAGS once, when the first backend starts, so this runs at import, before any computation. A value the
# user already gave for it is kept. envs/__init__.py sets the same flag (envs imports nothing from jvf).
CPU_SCHEDULER_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler"
if CPU_SCHEDULER_FLAG not in _os.environ.get("XLA_FLAGS", ""):
    _os.environ["XLA_FLAGS"] = f"{_os.environ.get('XLA_FLAGS', '')} {CPU_SCHEDULER_FLAG}=false".strip()


def enable_compilation_cache(path: str | None = None) -> str:
    """Turn on JAX's persistent compilation cache for a CLI run -> the cache directory.

    Compiling the MJX and model programs takes minutes on a CPU; the cache makes every later run with the same shapes
    start in seconds. The directory is ``path``, else ``$JAX_COMPILATION_CACHE_DIR``, else ``~/.cache/jvf/jax``.
    """
    import os

    import jax

    path = path or os.environ.get("JAX_COMPILATION_CACHE_DIR") or os.path.expanduser("~/.cache/jvf/jax")
    jax.config.update("jax_compilation_cache_dir", path)
    if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    return path


# A wait during which the process gains under STALL_CPU_FRACTION of a core's CPU time for STALL_S seconds is declared
# hung: the safety net for the batched-LAPACK deadlock above, should it appear with the scheduler flag overridden or
# in a schedule the flag does not cover (seen under gdb: both pool threads in jax::ParallelBatchMap ->
# BlockingCounter::Wait, in lapack_spotrf_ffi). A batch of one runs inline and does not hang.
STALL_S = 180.0
STALL_CPU_FRACTION = 0.02


class StalledError(RuntimeError):
    """A computation stopped making progress (no CPU used while its results were awaited)."""


POLL_FRACTION = 0.02  # await_ready sleeps this share of the time waited so far between polls (at most poll_s)


def await_ready(tree, what: str, *, hint: str = "", stall_s: float = STALL_S, poll_s: float = 0.5, cpu_time=None):
    """Block until every array of ``tree`` is computed, like ``jax.block_until_ready``, but raise StalledError
    (naming ``what`` and ``hint``) instead of waiting forever when the process has used (almost) no CPU for
    ``stall_s`` seconds while it waits. -> tree.

    The polls start 0.2 ms apart and spread out with the wait (``POLL_FRACTION`` of the time waited, at most
    ``poll_s``), so a result is seen at most about 2% + 0.2 ms after it is ready: a fixed 0.5 s poll rounded every
    MPC iteration up to the next half second."""
    import time

    import jax

    cpu_time = cpu_time or time.process_time
    leaves = [x for x in jax.tree_util.tree_leaves(tree) if hasattr(x, "is_ready")]
    t0 = t_wall = time.monotonic()
    t_cpu = cpu_time()
    while not all(x.is_ready() for x in leaves):
        time.sleep(min(poll_s, 2e-4 + POLL_FRACTION * (time.monotonic() - t0)))
        now = time.monotonic()
        if now - t_wall < stall_s:
            continue
        if cpu_time() - t_cpu < STALL_CPU_FRACTION * (now - t_wall):
            raise StalledError(
                f"{what} made no progress for {now - t_wall:.0f} s (the process used {cpu_time() - t_cpu:.1f} s of "
                "CPU): on a CPU this is the batched-LAPACK thread-pool deadlock of jaxlib 0.10.2 (README, 'A CPU "
                f"hang in batched LAPACK'), which jvf avoids with {CPU_SCHEDULER_FLAG}=false (XLA_FLAGS now: "
                f"{_os.environ.get('XLA_FLAGS', '')!r}). " + hint)
        t_wall, t_cpu = now, cpu_time()  # it progressed: watch the next window
    return tree
