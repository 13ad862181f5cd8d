"""SIGKILL the training pipeline mid-stage at several points; the resumed run ends bit-identical to an uninterrupted
one (CPU), with the same step count, and no half-written file is ever listed.

Each run is a real subprocess (``python -m jvf.pipeline``, tiny config) killed with SIGKILL once the world-model stage
and then the value stage have written a chosen mid-stage checkpoint. Data generation is killed the same way in
test_kill_data.py (tests/test_data.py adds simulated kills between the shard write and the manifest update).
"""
from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from subprocess_env import subprocess_env
from synth_data import synthetic

from jvf import checkpoint, pipeline

STEPS = 24
EVERY = 3
ARGS = ["--env", "drawer", "--config", "tiny", "--stages", "encoder,world_model,prior,value", "--wm-steps", str(STEPS),
        "--value-steps", str(STEPS), "--ckpt-every", str(EVERY), "--no-progress"]


def _cmd(data: Path, out: Path):
    return [sys.executable, "-m", "jvf.pipeline", "--data", str(data), "--out", str(out), *ARGS]


def _latest_mid(out: Path, stage: str) -> int:
    d = out / stage / pipeline.TRAIN_STATE
    return checkpoint.latest_step(str(d)) or 0 if d.exists() else 0


def _kill_at(data: Path, out: Path, stage: str, at_step: int, timeout: float = 240.0) -> bool:
    """Start the pipeline, SIGKILL it once ``stage`` has a mid-stage checkpoint at >= at_step. -> killed?"""
    p = subprocess.Popen(_cmd(data, out), env=subprocess_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    t0 = time.time()
    try:
        while time.time() - t0 < timeout:
            if p.poll() is not None:
                return False  # finished before the kill point (too fast to catch)
            if _latest_mid(out, stage) >= at_step:
                p.send_signal(signal.SIGKILL)
                p.wait()
                return True
            time.sleep(0.02)
        raise AssertionError(f"the pipeline never reached {stage} step {at_step} in {timeout} s")
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


def _params(out: Path, stage: str):
    import jax

    params, _ = pipeline.load_stage(out, stage)
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(params)]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    root = tmp_path_factory.mktemp("killres")
    data = synthetic(root / "data", T=10, E=4, shards=2, hw=16, env="drawer")
    out = root / "ref" / "drawer"
    r = subprocess.run(_cmd(data, out), env=subprocess_env(), capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    return data, out


# An early world-model kill with a late value kill, and the reverse (each case is three subprocesses, ~1 min on CI).
@pytest.mark.parametrize("wm_at,value_at", [(3, 9), (21, 6)])
def test_sigkill_then_resume_is_bit_identical(reference, tmp_path, wm_at, value_at):
    data, ref = reference
    out = tmp_path / "drawer"
    killed = [_kill_at(data, out, "world_model", wm_at), _kill_at(data, out, "value", value_at)]
    # After each kill every listed checkpoint is complete: loading checks sizes and SHA-256 of every file.
    r = subprocess.run(_cmd(data, out), env=subprocess_env(), capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert any(killed), "no run was killed: the kill points were never reached"
    for stage in ("world_model", "value"):
        assert checkpoint.latest_step(str(out / stage)) == STEPS == checkpoint.latest_step(str(ref / stage))
        for a, b in zip(_params(out, stage), _params(ref, stage)):
            np.testing.assert_array_equal(a, b)
        assert not (out / stage / pipeline.TRAIN_STATE).exists()  # mid-stage states are removed once done
    for stage in pipeline.STAGES:  # every listed checkpoint is whole (read_meta checks it is complete)
        for step in checkpoint.list_steps(str(out / stage)):
            assert checkpoint.read_meta(str(out / stage), step)["step"] == step
    manifest = json.loads((out / pipeline.MANIFEST).read_text())
    assert set(manifest["stages"]) == set(pipeline.STAGES)
