"""jvf: JEPA, Value, Flow.

A frozen visual encoder and an action-conditioned latent predictor (V-JEPA 2-AC style) say which futures are
possible; a language-conditioned value function says which are desirable; a task-agnostic flow-matching prior
proposes action chunks; model-predictive control executes the best chunk and re-plans.
"""

__version__ = "0.1.0"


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
