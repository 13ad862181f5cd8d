"""SIGKILL ``python -m jvf.data generate`` at random points inside three different shards; every kill leaves the
listed shards valid (checksums verified), nothing half-written is listed, every MCAP episode log it was writing reads
back up to its last complete chunk, and the resumed runs end with shards that are bit-identical to an uninterrupted
generation and with every episode log complete.

The subprocesses run the same tiny generation program (batch 2, 5 steps, 16 px) as tests/test_data.py and the
in-process reference below, so the persistent compilation cache serves all of them after one compile.
"""
from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from jvf import data
from jvf.data import Dataset, GenerateConfig

CFG = GenerateConfig(env="drawer", episodes=8, shard_episodes=2, batch=2, steps=5, image_size=16, seed=3,
                     source="mix")  # 4 shards of 2 episodes
ARGS = ["-m", "jvf.data", "generate", "--env", "drawer", "--episodes", "8", "--shard-episodes", "2", "--batch", "2",
        "--steps", "5", "--image-size", "16", "--seed", "3", "--source", "mix", "--no-progress"]


def _digest(root: Path) -> dict[str, str]:
    return {f"{d.name}/{f.name}": hashlib.sha256(f.read_bytes()).hexdigest()
            for d in sorted(root.glob("shard_*")) for f in sorted(d.iterdir())}


def _listed(root: Path) -> int:
    try:
        return len(json.loads((root / "manifest.json").read_text())["shards"])
    except (FileNotFoundError, json.JSONDecodeError, KeyError):
        return 0  # not written yet (the manifest itself is replaced atomically, so never half-read)


def _env():
    env = dict(os.environ)
    env.setdefault("JAX_PLATFORMS", "cpu")
    env["JAX_COMPILATION_CACHE_DIR"] = os.environ.get("JAX_COMPILATION_CACHE_DIR",
                                                      os.path.expanduser("~/.cache/jvf/jax"))
    return env


def _cmd(out: Path) -> list[str]:
    return [sys.executable, *ARGS, "--out", str(out), "--log-fraction", "1", "--log-dir", str(out.parent / "logs")]


def _check_logs(log_dir: Path, complete: bool) -> list[str]:
    """Every episode log reads back: whole, or (a log cut by the kill) up to its last complete chunk with the damage
    named. -> the recovery messages."""
    from jvf import logs

    notes = []
    for f in sorted(log_dir.glob("*.mcap")) if log_dir.exists() else []:
        ep = logs.read_log(f)
        if ep.error is None:
            assert ep.info["source"] == "data"
            assert ep.num_steps == CFG.num_steps + 1 and logs.validate_schemas(ep) == []
        else:
            assert not complete, ep.error
            assert "recovered" in ep.error and ep.num_steps <= CFG.num_steps + 1
            notes.append(ep.error)
        assert np.isfinite(ep.states()).all()
    return notes


def _run_until(out: Path, shards_listed: int, delay: float, timeout: float = 300.0) -> bool:
    """Start generation; once the manifest lists ``shards_listed`` shards, wait ``delay`` s (so the kill lands at a
    random point of the next shard's simulation or write) and SIGKILL it. -> killed (False: it finished first)."""
    p = subprocess.Popen(_cmd(out), env=_env(), stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE)
    t0 = time.time()
    try:
        while time.time() - t0 < timeout:
            if p.poll() is not None:
                assert p.returncode == 0, p.stderr.read().decode()[-2000:]
                return False
            if _listed(out) >= shards_listed:
                time.sleep(delay)
                if p.poll() is not None:
                    return False
                p.send_signal(signal.SIGKILL)
                p.wait()
                return True
            time.sleep(0.01)
        raise AssertionError(f"generation never listed {shards_listed} shards in {timeout} s")
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    root = tmp_path_factory.mktemp("killdata") / "ref"
    print("\n[jvf tests] compiling the data generation program (once per session)...", flush=True)
    data.generate(CFG, root, progress=False, command=["test"])
    return _digest(root)


def test_sigkill_inside_three_shards_then_resume(reference, tmp_path):
    out = tmp_path / "killed"
    rng = np.random.default_rng(0)
    kills = []
    for listed in (1, 2, 3):  # kill inside shard 1's, 2's and 3's generation (after `listed` shards are complete)
        before = _listed(out)
        delay = float(rng.uniform(0.0, 4.0))  # a shard takes about 6 s here: simulation, checksums, writes
        killed = _run_until(out, listed, delay)
        kills.append((listed, round(delay, 3), killed))
        print(f"[kill-data] {time.strftime('%T')} listed>={listed} delay {delay:.2f}s killed={killed}", flush=True)
        n = _listed(out)
        assert n >= before  # a kill never un-lists a completed shard
        if n:
            ds = Dataset(out, verify=True)  # every listed shard's checksums, dtypes and shapes
            assert len(ds) == 2 * n
            assert all(reference[k] == v for k, v in _digest(out).items()
                       if k.split("/")[0] in {s["name"] for s in ds.manifest["shards"]})
        _check_logs(tmp_path / "logs", complete=False)
    assert any(k for _, _, k in kills), f"no run was killed before it finished: {kills}"
    r = subprocess.run(_cmd(out), env=_env(), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads(r.stdout.strip().splitlines()[-1])["complete"]
    assert _digest(out) == reference  # bit-identical to the uninterrupted run
    assert not list(out.glob(".tmp-*"))
    assert len(Dataset(out, verify=True)) == CFG.episodes
    assert len(list((tmp_path / "logs").glob("*.mcap"))) == CFG.episodes
    assert _check_logs(tmp_path / "logs", complete=True) == []
