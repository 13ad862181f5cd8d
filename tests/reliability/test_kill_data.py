"""SIGKILL ``python -m jvf.data generate`` at random points inside two different shards; every kill leaves the
listed shards valid (checksums verified), nothing half-written is listed, every MCAP episode log on disk reads back
(whole, or up to its last complete chunk with the damage named), and the resumed runs end with shards that are
bit-identical to an uninterrupted generation and with every episode log complete.

Each run is killed a random fraction (0.05-0.7) of one shard's generation time after it listed a new shard, so the
kill lands inside the next shard's simulation, checksums, log or file writes. Logs take milliseconds of a shard's
seconds, so a kill rarely cuts one; cutting logs at every byte offset is fuzzed in tests/test_logs.py.

The subprocesses run the same tiny generation program (batch 2, 5 steps, 16 px) as tests/test_data.py and the
in-process reference below, so the persistent compilation cache serves all of them after one compile.
"""
from __future__ import annotations

import hashlib
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from subprocess_env import subprocess_env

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


def _cmd(out: Path) -> list[str]:
    return [sys.executable, *ARGS, "--out", str(out), "--log-fraction", "1", "--log-dir", str(out.parent / "logs")]


def _check_logs(log_dir: Path, complete: bool) -> list[str]:
    """Every episode log reads back: whole, or (a log cut by the kill) up to its last complete chunk with the damage
    named. -> the recovery messages."""
    from jvf import logs

    notes = []
    for f in sorted(log_dir.glob("*.mcap")) if log_dir.exists() else []:
        if not complete and f.stat().st_size < len(logs.MCAP_MAGIC):
            notes.append(f"{f.name}: cut before its header")  # killed between creating the file and its header
            continue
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


def _kill_after_next_shard(out: Path, delay: float, stderr: Path, timeout: float = 300.0) -> tuple[int, int]:
    """Start generation; once it has listed one more shard than at its start, wait ``delay`` s and SIGKILL it.
    -> (shards listed when the delay began, shards listed after the kill)."""
    start = _listed(out)
    with open(stderr, "wb") as err:
        p = subprocess.Popen(_cmd(out), env=subprocess_env(), stdout=subprocess.DEVNULL, stderr=err)
    t0 = time.time()
    try:
        while time.time() - t0 < timeout:
            assert p.poll() is None, f"generation ended (rc={p.returncode}) before the kill: " + \
                stderr.read_text(errors="replace")[-2000:]
            n = _listed(out)
            if n > start:
                time.sleep(delay)
                assert p.poll() is None, f"generation ended (rc={p.returncode}) during the delay"
                p.send_signal(signal.SIGKILL)
                p.wait()
                return n, _listed(out)
            time.sleep(0.01)
        raise AssertionError(f"generation listed no new shard in {timeout} s")
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The uninterrupted dataset's file digests, and the steady-state seconds per shard (commit to commit)."""
    root = tmp_path_factory.mktemp("killdata") / "ref"
    print("\n[jvf tests] compiling the data generation program (once per session)...", flush=True)
    stamps, real = [], data._commit_shard

    def timed(*a, **k):
        out = real(*a, **k)
        stamps.append(time.perf_counter())
        return out

    data._commit_shard = timed
    try:
        data.generate(CFG, root, progress=False, command=["test"])
    finally:
        data._commit_shard = real
    return _digest(root), float(np.median(np.diff(stamps)))


def test_sigkill_inside_two_shards_then_resume(reference, tmp_path):
    digest, shard_s = reference
    out = tmp_path / "killed"
    rng = np.random.default_rng(0)
    kills, notes = [], []
    for run in range(2):  # each subprocess spends ~40 s tracing on CI
        before = _listed(out)
        delay = float(rng.uniform(0.05, 0.7)) * shard_s
        at, after = _kill_after_next_shard(out, delay, tmp_path / f"stderr{run}.txt")
        kills.append({"listed_at_trigger": at, "delay_s": round(delay, 3), "listed_after_kill": after})
        print(f"[kill-data] run {run}: {kills[-1]} (shard takes {shard_s:.2f} s)", flush=True)
        assert before <= at <= after < CFG.num_shards  # never un-lists a shard; killed before generation ended
        ds = Dataset(out, verify=True)  # every listed shard's checksums, dtypes and shapes
        assert len(ds) == 2 * after
        listed = {s["name"] for s in ds.manifest["shards"]}
        assert all(digest[k] == v for k, v in _digest(out).items() if k.split("/")[0] in listed)
        notes += _check_logs(tmp_path / "logs", complete=False)
    print(f"[kill-data] logs cut by a kill and recovered: {notes}", flush=True)
    r = subprocess.run(_cmd(out), env=subprocess_env(), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads(r.stdout.strip().splitlines()[-1])["complete"]
    assert _digest(out) == digest  # bit-identical to the uninterrupted run
    assert not list(out.glob(".tmp-*"))
    assert len(Dataset(out, verify=True)) == CFG.episodes
    assert len(list((tmp_path / "logs").glob("*.mcap"))) == CFG.episodes
    assert _check_logs(tmp_path / "logs", complete=True) == []
