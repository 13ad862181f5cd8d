"""Tests for jvf.logs: round trip, schemas, refusals, SIGKILL crash safety, and a fuzzed reader."""

from __future__ import annotations

import base64
import json
import math
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jvf import logs
from jvf.logs import EpisodeLogWriter, LogError, NonFiniteError, read_log, validate_schemas

REPO = Path(__file__).resolve().parents[1]
T = 20
HW = (16, 16)


def _info(**extra):
    return {"env": "drawer", "split": "train", "reset_key": np.array([7, 4294967295], np.uint32), "dt": 0.1,
            "image_size": list(HW), "source": "plan", **extra}


def _episode_data(seed: int = 0):
    rng = np.random.default_rng(seed)
    states = rng.normal(size=(T, 7)).astype(np.float32)  # [T, 7]
    actions = rng.uniform(-1, 1, size=(T, 7)).astype(np.float32)  # [T, 7]
    images = rng.integers(0, 256, size=(T, *HW, 3), dtype=np.uint8)  # [T, H, W, 3]
    plans = [{"planner": "cem", "candidate_values": rng.normal(size=5).astype(np.float32),
              "chosen": int(rng.integers(0, 5)), "predicted_values": rng.normal(size=3), "latency_ms": 1.5 + t}
             for t in range(T)]
    return states, actions, images, plans


def _write_episode(path, seed=0, force=False, sizes=None):
    states, actions, images, plans = _episode_data(seed)
    with EpisodeLogWriter(path, info=_info(seed=seed), force=force) as w:
        w.write_instruction({"task": "open_drawer", "objects": [0, 2], "colours": ["red", "blue"]},
                            "open the drawer")
        if sizes is not None:
            sizes.append(os.path.getsize(path))
        for t in range(T):
            last = t == T - 1
            w.write_step(t, state=states[t], action=actions[t], image=images[t], plan=plans[t],
                         warning="planner fell back to the prior" if t == 5 else None,
                         success={"success": True, "labels": [{"text": "open the drawer", "success": True},
                                                              {"text": "stack red on blue", "success": False}]}
                         if last else None)
            if sizes is not None:
                sizes.append(os.path.getsize(path))
    return states, actions, images, plans


# ------------------------------------------------------------------------------------------------ round trip


def test_round_trip_every_field(tmp_path):
    path = tmp_path / "ep.mcap"
    states, actions, images, plans = _write_episode(path)
    log = read_log(path)
    assert log.complete and log.error is None and log.errors == []
    assert log.valid_until == log.file_size == path.stat().st_size

    info = log.info
    assert info["env"] == "drawer" and info["split"] == "train" and info["source"] == "plan"
    assert info["reset_key"] == [7, 4294967295]
    assert info["dt"] == 0.1 and info["image_size"] == [16, 16] and info["seed"] == 0
    import jvf

    assert info["jvf_version"] == jvf.__version__
    assert "git_rev" in info

    assert log.instruction == {"spec": {"task": "open_drawer", "objects": [0, 2], "colours": ["red", "blue"]},
                               "text": "open the drawer"}
    assert log.num_steps == T and log.steps("/state") == list(range(T))
    np.testing.assert_array_equal(log.states(), states)  # float32 survives JSON exactly
    np.testing.assert_array_equal(log.actions(), actions)
    np.testing.assert_array_equal(log.images(), images)  # PNG is lossless
    assert [m.data["diverged"] for m in log.topic("/state")] == [False] * T

    dt_ns = 100_000_000
    for topic in ("/state", "/action", "/camera/image", "/tf", "/plan"):
        msgs = log.topic(topic)
        assert [m.log_time for m in msgs] == [t * dt_ns for t in range(T)], topic  # simulated time
        assert [m.publish_time for m in msgs] == [t * dt_ns for t in range(T)], topic
        assert [m.sequence for m in msgs] == list(range(T)), topic
    assert log.topic("/episode")[0].log_time == 0 and log.topic("/instruction")[0].log_time == 0

    for t, m in enumerate(log.topic("/plan")):
        assert m.data["planner"] == "cem" and m.data["t"] == t and m.data["chosen"] == plans[t]["chosen"]
        np.testing.assert_array_equal(np.float32(m.data["candidate_values"]), plans[t]["candidate_values"])
        assert m.data["predicted_values"] == [float(v) for v in plans[t]["predicted_values"]]
        assert m.data["latency_ms"] == 1.5 + t

    warnings = log.topic("/warning")
    assert [(m.data["t"], m.data["message"]) for m in warnings] == [(5, "planner fell back to the prior")]
    assert warnings[0].log_time == 5 * dt_ns
    (succ,) = log.topic("/success")
    assert succ.data == {"t": T - 1, "success": True, "labels": [{"text": "open the drawer", "success": True},
                                                                 {"text": "stack red on blue", "success": False}]}
    assert log.success is True

    for t, m in enumerate(log.topic("/tf")):
        d = m.data
        assert d["timestamp"] == {"sec": (t * dt_ns) // 10**9, "nsec": (t * dt_ns) % 10**9}
        assert (d["parent_frame_id"], d["child_frame_id"]) == ("world", "ee")
        assert [d["translation"][k] for k in "xyz"] == [float(v) for v in states[t, :3]]
        q = [d["rotation"][k] for k in "xyzw"]
        assert q == pytest.approx(list(logs.euler_xyz_to_quat(states[t, 3:6])), abs=1e-12)
        assert math.isclose(sum(v * v for v in q), 1.0, rel_tol=1e-12)
    assert log.topic_counts() == {"/action": T, "/camera/image": T, "/episode": 1, "/instruction": 1, "/plan": T,
                                  "/state": T, "/success": 1, "/tf": T, "/warning": 1}


def test_quaternion_is_extrinsic_xyz():
    def rot(q):
        x, y, z, w = q
        return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                         [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                         [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])

    def rx(a):
        return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])

    def ry(a):
        return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])

    def rz(a):
        return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])

    for a, b, c in [(0.3, -0.7, 2.1), (np.pi, 0.1, -0.2), (-1.0, 1.2, 0.0)]:
        np.testing.assert_allclose(rot(logs.euler_xyz_to_quat([a, b, c])), rz(c) @ ry(b) @ rx(a), atol=1e-12)


def test_foxglove_schemas_and_validation(tmp_path):
    path = tmp_path / "ep.mcap"
    _write_episode(path)
    log = read_log(path)
    assert validate_schemas(log) == []

    img, tf = log.channels["/camera/image"], log.channels["/tf"]
    assert (img.schema_name, img.schema_encoding, img.message_encoding) == ("foxglove.CompressedImage",
                                                                           "jsonschema", "json")
    assert (tf.schema_name, tf.schema_encoding, tf.message_encoding) == ("foxglove.FrameTransform",
                                                                        "jsonschema", "json")
    img_schema, tf_schema = json.loads(img.schema_text), json.loads(tf.schema_text)
    assert set(img_schema["required"]) == {"timestamp", "frame_id", "data", "format"}
    assert img_schema["properties"]["data"]["contentEncoding"] == "base64"
    assert set(tf_schema["required"]) == {"timestamp", "parent_frame_id", "child_frame_id", "translation",
                                          "rotation"}
    assert set(tf_schema["properties"]["rotation"]["properties"]) == {"x", "y", "z", "w"}
    assert set(tf_schema["properties"]["translation"]["properties"]) == {"x", "y", "z"}
    assert set(tf_schema["properties"]["timestamp"]["properties"]) == {"sec", "nsec"}
    for topic, name in logs.TOPIC_SCHEMAS.items():
        if topic != "/goal/image":  # only image-goal (B1) episodes have one: test_goal_image_round_trip
            assert log.channels[topic].schema_name == name

    m = log.topic("/camera/image")[0].data
    assert set(m) == {"timestamp", "frame_id", "data", "format"} and m["format"] == "png"
    assert base64.b64decode(m["data"])[:8] == b"\x89PNG\r\n\x1a\n"
    assert set(log.topic("/tf")[0].data) == {"timestamp", "parent_frame_id", "child_frame_id", "translation",
                                             "rotation"}

    # The validator does catch problems: a missing required field, a wrong type, a wrong schema name.
    del log.topic("/camera/image")[3].data["format"]
    log.topic("/tf")[2].data["rotation"]["w"] = "one"
    log.channels["/state"] = logs.ChannelInfo("/state", "json", "jvf.Wrong", "jsonschema", "{}")
    problems = validate_schemas(log)
    assert any("/camera/image[3]" in p and "'format'" in p for p in problems)
    assert any("/tf[2].rotation.w" in p for p in problems)
    assert any(p.startswith("/state: schema 'jvf.Wrong'") for p in problems)
    assert len(problems) == 3


def test_goal_image_round_trip(tmp_path):
    """B1's goal image: written after the instruction at time 0, read back exactly, schema-valid, and readable by the
    mcap library; a goal image of the wrong size is refused before anything is written."""
    from mcap.reader import make_reader

    path = tmp_path / "ep.mcap"
    states, _, images, _ = _episode_data(0)
    goal = images[-1][::-1].copy()  # any frame of the episode's size
    with EpisodeLogWriter(path, info=_info(seed=0)) as w:
        w.write_instruction({"task": "open_drawer"}, "open the drawer")
        with pytest.raises(logs.LogError, match="/goal/image has size"):
            w.write_goal_image(goal[:-1])
        w.write_goal_image(goal)
        w.write_step(0, state=states[0], image=images[0])
    log = read_log(path)
    assert log.error is None and validate_schemas(log) == []
    np.testing.assert_array_equal(log.goal_image(), goal)
    msgs = log.topic("/goal/image")
    assert len(msgs) == 1 and msgs[0].log_time == 0 and msgs[0].data["frame_id"] == "goal"
    assert log.images().shape[0] == 1  # the camera stream does not include the goal
    with open(path, "rb") as f:
        topics = [ch.topic for _, ch, _ in make_reader(f, validate_crcs=True).iter_messages()]
    assert topics.count("/goal/image") == 1
    _write_episode(tmp_path / "plain.mcap")
    assert read_log(tmp_path / "plain.mcap").goal_image() is None


def test_the_mcap_library_reads_our_files(tmp_path):
    from mcap.reader import make_reader

    path = tmp_path / "ep.mcap"
    _write_episode(path)
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert {s.name for s in summary.schemas.values()} == set(logs.TOPIC_SCHEMAS.values())
        assert all(s.encoding == "jsonschema" for s in summary.schemas.values())
        topics = [ch.topic for _, ch, _ in reader.iter_messages()]
    assert topics.count("/camera/image") == T and len(topics) == 5 * T + 4
    assert summary.statistics.chunk_count == T + 2  # one chunk per step, plus the info and the instruction


# ------------------------------------------------------------------------------------------------ refusals


def test_refuses_to_overwrite_without_force(tmp_path):
    path = tmp_path / "ep.mcap"
    _write_episode(path, seed=0)
    before = path.read_bytes()
    with pytest.raises(FileExistsError, match="force=True"):
        EpisodeLogWriter(path, info=_info())
    assert path.read_bytes() == before
    _write_episode(path, seed=1, force=True)
    assert read_log(path).info["seed"] == 1


def test_refuses_non_finite_numbers(tmp_path):
    path = tmp_path / "ep.mcap"
    with pytest.raises(NonFiniteError, match="non-finite"):
        EpisodeLogWriter(path, info=_info(scale=float("inf")))
    assert not path.exists()  # info is validated before the file is created

    s = np.zeros(7, np.float32)
    with EpisodeLogWriter(path, info=_info()) as w:
        w.write_step(0, state=s, action=s)
        bad = s.copy()
        bad[4] = np.nan
        with pytest.raises(NonFiniteError, match=r"/state\.s \(step 1\)\[4\]"):
            w.write_step(1, state=bad, action=s)
        with pytest.raises(NonFiniteError, match=r"/action\.a \(step 1\)\[2\]"):
            w.write_step(1, state=s, action=[0, 0, np.inf, 0, 0, 0, 0])
        with pytest.raises(NonFiniteError, match="candidate_values"):
            w.write_step(1, state=s, plan={"planner": "cem", "candidate_values": [1.0, float("nan")], "chosen": 0,
                                           "predicted_values": [], "latency_ms": 1.0})
        with pytest.raises(NonFiniteError):
            w.write_step(1, state=s, reward=float("nan"))
        with pytest.raises(NonFiniteError):
            w.write_instruction({"weight": float("-inf")}, "x")
        w.write_step(1, state=s + 1, action=s)  # the writer is still usable; nothing of the refused steps leaked
    log = read_log(path)
    assert log.complete and log.steps("/state") == [0, 1] and log.steps("/action") == [0, 1]
    assert log.topic("/plan") == [] and log.topic("/instruction") == []
    assert b"NaN" not in path.read_bytes() and b"Infinity" not in path.read_bytes()


def test_rejects_bad_steps_and_images(tmp_path):
    s = np.zeros(7)
    with EpisodeLogWriter(tmp_path / "a.mcap", info=_info()) as w:
        w.write_step(3, state=s)
        with pytest.raises(LogError, match="strictly increasing"):
            w.write_step(3, state=s)
        with pytest.raises(LogError, match="shape"):
            w.write_step(4, state=np.zeros(6))
        with pytest.raises(LogError, match="image_size"):
            w.write_step(4, state=s, image=np.zeros((8, 8, 3), np.uint8))
        with pytest.raises(LogError, match="uint8"):
            w.write_step(4, state=s, image=np.zeros((16, 16, 3), np.float32))
        with pytest.raises(LogError, match="chosen"):
            w.write_step(4, state=s, plan={"planner": "cem", "candidate_values": [1.0], "chosen": 3,
                                           "predicted_values": [], "latency_ms": 1.0})
    with pytest.raises(LogError, match="closed"):
        w.write_step(9, state=s)
    with pytest.raises(LogError, match="reset_key"):
        EpisodeLogWriter(tmp_path / "b.mcap", info={**_info(), "reset_key": [1, 2, 3]})
    assert read_log(tmp_path / "a.mcap").steps("/state") == [3]


def test_exception_inside_with_block_is_logged_and_file_finished(tmp_path):
    path = tmp_path / "ep.mcap"
    with pytest.raises(RuntimeError):
        with EpisodeLogWriter(path, info=_info()) as w:
            w.write_step(0, state=np.zeros(7))
            w.write_step(1, state=np.ones(7))
            raise RuntimeError("planner exploded")
    log = read_log(path)
    assert log.complete
    (warn,) = log.topic("/warning")
    assert warn.data["code"] == "aborted" and "planner exploded" in warn.data["message"] and warn.data["t"] == 1


def test_read_errors_are_log_errors(tmp_path):
    with pytest.raises(LogError, match="no such episode log"):
        read_log(tmp_path / "missing.mcap")
    (tmp_path / "x.mcap").write_text("hello, not an mcap file")
    with pytest.raises(LogError, match="not an MCAP file"):
        read_log(tmp_path / "x.mcap")
    with pytest.raises(LogError, match="directory"):
        read_log(tmp_path)


def test_reader_refuses_nan_tokens_in_json(tmp_path):
    """A foreign writer could put NaN in JSON; the reader drops that message and reports it."""
    from mcap.writer import Writer

    path = tmp_path / "foreign.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("jvf.State", "jsonschema", json.dumps(logs.SCHEMAS["jvf.State"]).encode())
        cid = w.register_channel("/state", "json", sid)
        w.add_message(cid, 0, b'{"t":0,"s":[0,0,0,0,0,0,0],"diverged":false}', 0)
        w.add_message(cid, 1, b'{"t":1,"s":[NaN,0,0,0,0,0,0],"diverged":false}', 1)
        w.finish()
    log = read_log(path)
    assert log.steps("/state") == [0] and not log.complete and "NaN" in log.error


# ------------------------------------------------------------------------------------------------ crash safety

_SLOW_WRITER = textwrap.dedent("""
    import sys, time, numpy as np
    from jvf.logs import EpisodeLogWriter
    w = EpisodeLogWriter(sys.argv[1], info={"env": "drawer", "split": "train", "reset_key": [1, 2],
                                            "image_size": [16, 16], "source": "data"})
    for t in range(10_000):
        s = np.full(7, t, np.float32)
        img = np.full((16, 16, 3), t % 256, np.uint8)
        w.write_step(t, state=s, action=-s, image=img)
        print(t, flush=True)
        time.sleep(0.02)
""")


def test_sigkill_leaves_every_completed_step_readable(tmp_path):
    path = tmp_path / "killed.mcap"
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.Popen([sys.executable, "-c", _SLOW_WRITER, str(path)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, cwd=REPO)
    try:
        done = []
        while len(done) < 6:
            line = proc.stdout.readline()
            assert line, f"writer died early: {proc.stderr.read()}"
            done.append(int(line))
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
        proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL
    log = read_log(path)
    assert not log.complete and log.error is not None and log.break_offset is not None
    n = log.num_steps
    assert n >= len(done)  # at least every step reported written before the kill
    assert log.steps("/state") == list(range(n))
    np.testing.assert_array_equal(log.states(), np.repeat(np.arange(n, dtype=np.float32)[:, None], 7, axis=1))
    np.testing.assert_array_equal(log.actions(), -log.states())
    assert [int(f[0, 0, 0]) for f in log.images()] == [t % 256 for t in range(n)]
    assert log.info["source"] == "data"


# ------------------------------------------------------------------------------------------------ fuzzing


@pytest.fixture(scope="module")
def valid_log(tmp_path_factory):
    d = tmp_path_factory.mktemp("fuzz")
    sizes: list[int] = []  # file size after the instruction and after each step
    _write_episode(d / "valid.mcap", sizes=sizes)
    data = (d / "valid.mcap").read_bytes()
    return d, data, read_log(d / "valid.mcap"), sizes


def _read_mutant(d: Path, data: bytes):
    p = d / "mutant.mcap"
    p.write_bytes(data)
    try:
        return read_log(p)
    except LogError as e:
        assert str(e)
        return None


_FUZZ = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@_FUZZ
@given(frac=st.floats(0.0, 1.0, exclude_max=True))
def test_fuzz_truncation_recovers_every_complete_step(valid_log, frac):
    d, data, full, sizes = valid_log
    cut = int(frac * len(data))
    log = _read_mutant(d, data[:cut])
    if log is None:
        assert cut < 8  # only a file too short for the magic is unreadable
        return
    assert not log.complete and log.error is not None and f"at byte {log.break_offset}" in log.error
    assert log.break_offset <= cut
    for topic, msgs in log.messages.items():  # a prefix of the original messages on every topic
        orig = full.messages[topic]
        assert [(m.log_time, m.data) for m in msgs] == [(m.log_time, m.data) for m in orig[:len(msgs)]]
    complete_steps = sum(1 for s in sizes[1:] if s <= cut)
    assert log.num_steps >= complete_steps
    if sizes[0] <= cut:
        assert log.instruction == full.instruction


@_FUZZ
@given(flips=st.lists(st.tuples(st.floats(0.0, 1.0, exclude_max=True), st.integers(0, 7)), min_size=1, max_size=4))
def test_fuzz_bit_flips_are_detected_and_never_invent_messages(valid_log, flips):
    d, data, full, _ = valid_log
    mutant = bytearray(data)
    for frac, bit in flips:
        mutant[int(frac * len(data))] ^= 1 << bit
    if bytes(mutant) == data:  # flips that cancel out
        return
    log = _read_mutant(d, bytes(mutant))
    if log is None:
        return  # a clear LogError (e.g. the magic was hit)
    # Every byte is covered by a CRC (chunk, data section, summary) or the magic, so damage never goes unnoticed.
    assert not log.complete and log.error is not None
    for topic, msgs in log.messages.items():
        orig = [(m.log_time, m.data) for m in full.messages.get(topic, [])]
        for m in msgs:
            assert (m.log_time, m.data) in orig


def test_damage_is_located_and_only_the_damaged_chunk_is_lost(tmp_path):
    """Each CRC catches its own kind of damage; a bad chunk in the middle costs that step only."""
    from mcap.reader import make_reader

    path = tmp_path / "ep.mcap"
    _write_episode(path)
    data = path.read_bytes()
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    victim = chunks[7]  # chunks: info, instruction, step 0, ... -> this one holds step 5
    footer = len(data) - 8 - 29  # the footer record: opcode, length, 2 x u64, crc

    def flipped(offset):
        b = bytearray(data)
        b[offset] ^= 0x10
        p = tmp_path / f"flip{offset}.mcap"
        p.write_bytes(bytes(b))
        return read_log(p)

    # Inside the compressed records: the chunk CRC (or zstd) rejects the chunk; every other step survives.
    log = flipped(victim.chunk_start_offset + victim.chunk_length - 3)
    assert not log.complete and f"at byte {victim.chunk_start_offset}" in log.error and "Chunk" in log.error
    assert log.steps("/state") == [t for t in range(T) if t != 5]
    # The chunk's own header (message_start_time) is covered only by the data-section CRC: nothing is lost,
    # but the damage is reported.
    log = flipped(victim.chunk_start_offset + 9)
    assert log.num_steps == T and not log.complete and "data section CRC" in log.error
    # The summary section (statistics, indexes) is covered by the footer's summary CRC.
    log = flipped(footer - 10)
    assert log.num_steps == T and not log.complete and "summary CRC" in log.error


def test_episode_path_and_logging_sample(tmp_path):
    assert logs.episode_path(tmp_path, source="data", env="drawer", split="train", index=17) == \
        tmp_path / "data-drawer-train-000017.mcap"
    with pytest.raises(LogError):
        logs.episode_path(tmp_path, source="../x", env="drawer", split="train", index=0)
    picks = [logs.sampled_for_logging(i, 0.1, seed=3) for i in range(4000)]
    assert picks == [logs.sampled_for_logging(i, 0.1, seed=3) for i in range(4000)]  # deterministic
    assert 300 < sum(picks) < 500  # about 10 %
    assert picks != [logs.sampled_for_logging(i, 0.1, seed=4) for i in range(4000)]  # the seed matters
    assert not any(logs.sampled_for_logging(i, 0.0) for i in range(500))
    assert all(logs.sampled_for_logging(i, 1.0) for i in range(500))


def test_plan_log_summary_reads_what_was_logged(tmp_path):
    """experiments.plan_log_summary: each field is computed from a hand-written planning log with known numbers."""
    import json as _json

    from experiments import plan_log_summary

    folder = tmp_path / "run"
    folder.mkdir()
    states = np.array([[0.45, 0.0, 0.2, 0, 0, 0, 1.0], [0.58, -0.02, 0.1, 0, 0, 0, 0.3],
                       [0.50, 0.01, 0.1, 0, 0, 0, 0.2]], np.float32)  # [3, 7]
    actions = np.array([[0.01, -0.02, 0.03, 0, 0, 0, -1], [-0.03, 0.0, 0.0, 0, 0, 0, -1]], np.float32)  # [2, 7]
    with EpisodeLogWriter(folder / "plan-drawer-train-000000.mcap",
                          info={"env": "drawer", "split": "train", "source": "plan", "reset_key": [0, 1]}) as w:
        w.write_instruction({"task": "open_drawer"}, "open the drawer")
        for t in range(2):
            w.write_step(t, state=states[t], action=actions[t],
                         plan={"planner": "select", "candidate_values": [1.0, 3.0, 2.0, 0.0], "chosen": 1 + t,
                               "predicted_values": [0.0], "latency_ms": 1.0})
        w.write_step(2, state=states[2], success=True)
    out = tmp_path / "s.json"
    assert plan_log_summary.main([f"a={folder}", "--out", str(out)]) == 0
    run = _json.loads(out.read_text())["runs"]["a"]
    assert run["successes"] == 1 and run["wilson95"][1] == 1.0
    ep = run["episodes"][0]
    assert ep["success"] is True and ep["steps"] == 2  # executed actions
    assert ep["final_chosen_score"] == 2.0  # the last plan chose index 2
    assert ep["candidate_spread_median"] == pytest.approx(3.0 - 1.5)  # best minus median of [1, 3, 2, 0]
    assert ep["min_gripper"] == pytest.approx(0.2) and ep["ee_y_abs_max"] == pytest.approx(0.02)
    assert ep["ee_x_travel"] == pytest.approx(0.08) and ep["action_xyz_mean_abs"] == pytest.approx(0.015)
    assert (tmp_path / "s.md").exists()
    assert plan_log_summary.main([f"a={tmp_path / 'empty'}", "--out", str(out)]) == 2  # no logs: a clear error
