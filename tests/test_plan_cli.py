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
    (["--h", "0"], "--h must be >= 1"),
    (["--max-steps", "0"], "--max-steps must be >= 1"),
    (["--video", "x.avi"], "--video must end in"),
])
def test_bad_input_is_rejected(argv, needle, capsys):
    assert plan.main(argv) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err


def test_missing_checkpoints_is_a_clear_error(tmp_path, capsys):
    assert plan.main(["--env", "drawer", "--checkpoints", str(tmp_path), "--log", str(tmp_path / "ep.mcap")]) == 2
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


def test_cli_end_to_end_with_tiny_checkpoints(tiny_run, tmp_path, capsys):
    """Plan one episode on CPU with the tiny checkpoints, cut to two re-plans by --max-steps; the MCAP log replays and
    matches the printed result."""
    from jvf import logs

    _, ckpt, _, _ = tiny_run
    log = tmp_path / "ep.mcap"
    argv = ["--env", "drawer", "--checkpoints", str(ckpt.parent), "--K", "4", "--h", "4", "--max-steps", "7",
            "--log", str(log), "--video", str(tmp_path / "ep.gif")]
    assert plan.main(argv) == 0
    out = capsys.readouterr().out
    assert "compiling the MPC program" in out and "wrote 1 MCAP log" in out
    assert "each episode ends after 8 steps at most" in out
    ep = logs.read_log(log)
    assert ep.error is None and logs.validate_schemas(ep) == []
    assert ep.info["source"] == "plan" and ep.info["planner"] == "select"
    assert 2 <= ep.num_steps <= 9 and 1 <= len(ep.topic("/plan")) <= 2  # /state: the reset state and <= 8 steps
    plan_msg = ep.topic("/plan")[0].data
    assert len(plan_msg["candidate_values"]) == 4 and len(plan_msg["predicted_values"]) == 4
    assert ep.success in (True, False)
    assert ("SUCCESS" in out) == bool(ep.success)
    assert (tmp_path / "ep.gif").stat().st_size > 0
    # The log is never overwritten without --force.
    assert plan.main(argv) == 2
    assert "already exists" in capsys.readouterr().err


def test_corrupt_checkpoint_is_a_clear_error(tiny_run, tmp_path, capsys):
    import shutil

    _, ckpt, _, _ = tiny_run
    root = tmp_path / "ck"
    shutil.copytree(ckpt, root / "drawer")
    step = (root / "drawer" / "value" / "latest").read_text().strip()
    (root / "drawer" / "value" / step / "params.safetensors").write_bytes(b"truncated")
    # --log under tmp_path: the default, runs/ in the working directory, may hold a log of an earlier demo there
    assert plan.main(["--env", "drawer", "--checkpoints", str(root), "--K", "4",
                      "--log", str(tmp_path / "ep.mcap")]) == 2
    err = capsys.readouterr().err
    assert "checkpoint problem" in err and "params.safetensors" in err and "Traceback" not in err
