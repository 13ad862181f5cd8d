"""jvf.plan's boundary: every bad input exits non-zero with a clear message, never a traceback."""

from __future__ import annotations

import subprocess
import sys

import pytest

from jvf import plan


def run(*argv):
    return subprocess.run([sys.executable, "-m", "jvf.plan", *argv], capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("argv,needle", [
    (["--env", "kitchen"], "known envs: drawer, pick, place, stack"),
    (["--planner", "mppi"], "known planners"),
    (["--split", "test"], "known splits"),
    (["--instruction", "   "], "bad --instruction"),
    (["--instruction", ""], "bad --instruction"),
    (["--K", "0"], "--K must be >= 1"),
    (["--H", "5", "--h", "6"], "cannot exceed"),
])
def test_bad_input_is_rejected(argv, needle, capsys):
    assert plan.main(argv) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err


def test_missing_checkpoints_is_a_clear_error(tmp_path, capsys):
    assert plan.main(["--env", "drawer", "--checkpoints", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "no checkpoints for env 'drawer'" in err and str(tmp_path) in err


def test_existing_log_is_not_overwritten(tmp_path, capsys):
    log = tmp_path / "x.mcap"
    log.write_bytes(b"keep me")
    assert plan.main(["--log", str(log)]) == 2
    assert "already exists" in capsys.readouterr().err
    assert log.read_bytes() == b"keep me"


def test_subprocess_exit_code_and_message():
    r = run("--env", "nope")
    assert r.returncode == 2 and "unknown env 'nope'" in r.stderr and "Traceback" not in r.stderr
