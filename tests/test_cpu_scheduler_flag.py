"""The XLA CPU scheduler flag that jvf and envs set at import, against jaxlib 0.10.2's batched-LAPACK deadlock.

Without the flag, the program below (two independent batched Cholesky factorisations per loop step, as MJX's solver
runs over a batch of episodes) hung on this project's 2-core CPU within its first two calls, every time it was tried
(session 21, jaxlib 0.10.2): both intra-op pool threads block in ParallelBatchMap and nothing runs their tasks.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler"

# Shapes: a, b (B=64, N=32, N) symmetric positive definite.
PROGRAM = textwrap.dedent("""
    import {module}
    import jax, jax.numpy as jnp
    N = 32

    def body(i, c):
        a, b = c
        la = jax.vmap(jnp.linalg.cholesky)(a)  # (64, N, N)
        lb = jax.vmap(jnp.linalg.cholesky)(b)
        xa = jax.vmap(lambda l: jax.scipy.linalg.cho_solve((l, True), jnp.ones(N)))(la)  # (64, N)
        xb = jax.vmap(lambda l: jax.scipy.linalg.cho_solve((l, True), jnp.ones(N)))(lb)
        return a + 1e-6 * xa.sum() * jnp.eye(N), b + 1e-6 * xb.sum() * jnp.eye(N)

    f = jax.jit(lambda a, b: jax.lax.fori_loop(0, 40, body, (a, b)))
    m = jax.random.normal(jax.random.PRNGKey(0), (64, N, N))
    a = m @ m.transpose(0, 2, 1) + N * jnp.eye(N)
    b = a + jnp.eye(N)
    for _ in range(10):
        a, b = f(a, b)
        jax.block_until_ready(a)
    assert bool(jnp.isfinite(a).all())
    print("finished")
""")


def _run(code: str, env_extra: dict[str, str], timeout: float) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"} | {"JAX_PLATFORMS": "cpu"} | env_extra
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=timeout)


def test_import_sets_the_flag_and_keeps_other_flags():
    for module in ("jvf", "envs"):
        code = f"import os, {module}; print(os.environ['XLA_FLAGS'])"
        out = _run(code, {"XLA_FLAGS": "--xla_dump_to=/nonexistent-unused"}, 300).stdout.strip().splitlines()[-1]
        assert out == f"--xla_dump_to=/nonexistent-unused {FLAG}=false", (module, out)


def test_a_user_value_of_the_flag_is_kept():
    code = "import os, jvf; print(os.environ['XLA_FLAGS'])"
    out = _run(code, {"XLA_FLAGS": f"{FLAG}=true"}, 300).stdout.strip().splitlines()[-1]
    assert out == f"{FLAG}=true"


def test_concurrent_batched_cholesky_finishes_after_importing_jvf():
    # A hang shows as the timeout (the child is killed); on this CPU the program takes a few seconds.
    try:
        res = _run(PROGRAM.format(module="jvf"), {}, 240)
    except subprocess.TimeoutExpired:
        raise AssertionError("two concurrent batched Cholesky factorisations hung (the batched-LAPACK deadlock) "
                             "although jvf set " + FLAG + "=false") from None
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.strip().endswith("finished")


def test_provenance_records_the_host_cpu_versions_and_xla_flags(monkeypatch, tmp_path):
    from jvf import logs

    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text("processor\t: 0\nmodel name\t: Test CPU 9000\nflags\t\t: fpu sse4_2 avx avx2 fma\n")
    real_open = open
    monkeypatch.setattr("builtins.open", lambda p, *a, **k: real_open(cpuinfo if p == "/proc/cpuinfo" else p, *a, **k))
    logs.host_cpu.cache_clear()
    try:
        assert logs.host_cpu() == {"model": "Test CPU 9000", "isa": "avx2"}
        prov = logs.provenance("cmd")
    finally:
        logs.host_cpu.cache_clear()
    assert (prov["cpu_model"], prov["cpu_isa"]) == ("Test CPU 9000", "avx2")
    assert prov["jaxlib"] not in ("", "?") and prov["mujoco"] == "3.17.0"
    assert f"{FLAG}=false" in prov["xla_flags"]  # set by importing jvf
