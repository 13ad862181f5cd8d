"""Episode logs in MCAP: a crash-safe writer, a bounded reader that recovers damaged files, and schema checks.

File layout (a decision): ONE FILE PER EPISODE. A planning run or a data-generation run writes a directory of
``*.mcap`` files, one per episode, rather than one growing file per run. Reasons: an episode is the unit every tool
wants (replay, re-simulation, a video, "show me the failure"); a crash or a full disk damages at most the episode in
flight; files can be sampled, copied and deleted independently; and Foxglove Studio opens one episode with its own
time axis starting at 0. Data generation logs only an opt-in sample of episodes (the shards are the training data;
the logs are for looking at), planning logs every episode.

Topics, schemas and encodings. Every channel uses ``message_encoding="json"`` and a ``jsonschema`` schema record
whose data is the JSON-Schema text below, so Foxglove Studio decodes and plots everything without set-up:

================  ==========================  ==================================================================
topic             schema                      content
================  ==========================  ==================================================================
``/episode``      ``jvf.EpisodeInfo``         env, split, reset_key ([2] uint32, raw ``jax.random.PRNGKey``
                                              layout), dt (s), image_size ([H, W] or null), jvf_version,
                                              git_rev, source ("plan" / "data"), plus any extra JSON fields
``/instruction``  ``jvf.Instruction``         ``spec`` (dict: task, object indices / colour names) and ``text``
``/state``        ``jvf.State``               ``t``, ``s`` (7-D s_t: ee xyz, ee extrinsic-xyz euler, gripper
                                              opening), ``diverged``, optional ``reward``
``/action``       ``jvf.Action``              ``t``, ``a`` (7-D action)
``/camera/image`` ``foxglove.CompressedImage`` timestamp {sec, nsec}, frame_id "camera", data (PNG, base64 in
                                              JSON), format "png"
``/tf``           ``foxglove.FrameTransform`` the end effector: parent "world", child "ee", translation {x,y,z},
                                              rotation {x,y,z,w} (from the euler angles in s_t; written with
                                              every state)
``/success``      ``jvf.Success``             ``t``, ``success`` (episode instruction), optional ``labels``:
                                              [{text, success, spec?}] for other instructions
``/plan``         ``jvf.PlanInfo``            ``t``, planner, candidate_values, chosen, predicted_values,
                                              latency_ms
``/warning``      ``jvf.Warning``             ``t``, message, optional code
``/goal/image``   ``foxglove.CompressedImage`` B1's goal image (planner cem-image): as ``/camera/image``, frame_id
                                              "goal", at the time of the instruction
================  ==========================  ==================================================================

Time. Message ``log_time`` and ``publish_time`` are SIMULATED time in integer nanoseconds: step ``t`` is logged at
``t * round(dt * 1e9)``. The EpisodeInfo (and an instruction written before the first step) is at time 0. Wall-clock
facts (planner latency) are fields, never timestamps, so a log is reproducible bit for bit.

Finite numbers only. JSON cannot hold NaN or infinity, and a NaN in a log hides the step where things went wrong.
The writer refuses any non-finite float with :class:`NonFiniteError` naming the topic, field and step, and writes
nothing for that step. Log a diverged episode by passing the last finite state with ``diverged=True``. The reader
refuses the tokens ``NaN`` / ``Infinity`` too.

Crash safety. The writer compresses each chunk with zstd, ends a chunk after every ``write_step`` /
``write_instruction`` (and whenever a chunk passes ``chunk_size``, 64 KiB by default), and hands every write straight
to the operating system (no user-space buffer). A process killed with SIGKILL therefore leaves a file whose every
completed step is recoverable; ``fsync=True`` also survives power loss, at the cost of one fsync per step. The writer
enables both MCAP CRCs (chunk CRCs and the data-section CRC) so the reader detects any damage. It never overwrites an
existing file unless ``force=True``.

Reading. :func:`read_log` parses the file itself, record by record, bounded by the file's size (no record can make it
read or allocate more than the file, and decompression stops at the declared size), so it never hangs on garbage. It
recovers every complete message before the first break, skips a damaged chunk whose framing is intact (and goes on),
and reports the problem with its byte offset in ``EpisodeLog.error``. It raises :class:`LogError` only when there is
nothing to recover: the file is missing or unreadable, or is not an MCAP file.

Public API::

    with EpisodeLogWriter(path, info={"env": "drawer", "split": "train", "reset_key": key_to_list(key),
                                      "dt": 0.1, "image_size": [64, 64], "source": "plan"}) as w:
        w.write_instruction({"task": "open_drawer"}, "open the drawer")
        for t in range(T):
            w.write_step(t, state=s_t, action=a_t, image=frame_t, plan=info_t)   # s_t [7], a_t [7], frame [H, W, 3]
        w.write_step(T, state=s_T, success=True)
    log = read_log(path)           # EpisodeLog: .messages[topic], .info, .states() [T, 7], .images() [T, H, W, 3], ...
    problems = validate_schemas(log)   # [] when every channel and message matches its schema

    episode_path(root, source="data", env="drawer", split="train", index=17)  # root/data-drawer-train-000017.mcap
    sampled_for_logging(index, fraction=0.05, seed=0)  # data generation: log a deterministic 5 % sample

This module imports neither JAX nor the envs, so writing and reading logs costs no JAX start-up.
"""

from __future__ import annotations

import base64
import dataclasses
import functools
import io
import json
import math
import operator
import os
import struct
import subprocess
import zlib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "DEFAULT_DT",
    "SCHEMAS",
    "TOPIC_SCHEMAS",
    "ChannelInfo",
    "EpisodeLog",
    "EpisodeLogWriter",
    "LogError",
    "LogMessage",
    "NonFiniteError",
    "episode_path",
    "euler_xyz_to_quat",
    "key_to_list",
    "read_log",
    "sampled_for_logging",
    "validate_schemas",
]

DEFAULT_DT = 0.1  # s, the control period
STATE_DIM = 7
ACTION_DIM = 7
DEFAULT_CHUNK_SIZE = 64 * 1024
MAX_CHUNK_UNCOMPRESSED = 256 * 1024 * 1024  # a chunk claiming more than this is treated as corrupt

MCAP_MAGIC = b"\x89MCAP0\r\n"

# ----------------------------------------------------------------------------------------------------------------
# Errors
# ----------------------------------------------------------------------------------------------------------------


class LogError(Exception):
    """An episode log cannot be written or read: the message says what, where and what to do."""


class NonFiniteError(LogError, ValueError):
    """A value to be logged holds NaN or infinity. Nothing of that step was written."""


# ----------------------------------------------------------------------------------------------------------------
# Schemas (JSON Schema text embedded in the MCAP schema records)
# ----------------------------------------------------------------------------------------------------------------


def _time_schema(description: str) -> dict:
    return {
        "type": "object",
        "title": "time",
        "description": description,
        "properties": {
            "sec": {"type": "integer", "minimum": 0},
            "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
        },
        "required": ["sec", "nsec"],
    }


def _vector(n: int, description: str) -> dict:
    return {"type": "array", "items": {"type": "number"}, "minItems": n, "maxItems": n, "description": description}


def _numbers(description: str) -> dict:
    return {"type": "array", "items": {"type": "number"}, "description": description}


_STEP = {"type": "integer", "minimum": 0, "description": "control step t (log_time = t * dt)"}

SCHEMAS: dict[str, dict] = {
    "foxglove.CompressedImage": {
        "title": "foxglove.CompressedImage",
        "description": "A compressed image",
        "type": "object",
        "properties": {
            "timestamp": _time_schema("Timestamp of image"),
            "frame_id": {"type": "string", "description": "Frame of reference for the image"},
            "data": {"type": "string", "contentEncoding": "base64", "description": "Compressed image data"},
            "format": {"type": "string", "description": "Image format: png"},
        },
        "required": ["timestamp", "frame_id", "data", "format"],
    },
    "foxglove.FrameTransform": {
        "title": "foxglove.FrameTransform",
        "description": "A transform between two reference frames in 3D space",
        "type": "object",
        "properties": {
            "timestamp": _time_schema("Timestamp of transform"),
            "parent_frame_id": {"type": "string", "description": "Name of the parent frame"},
            "child_frame_id": {"type": "string", "description": "Name of the child frame"},
            "translation": {
                "title": "foxglove.Vector3",
                "type": "object",
                "description": "Translation component of the transform",
                "properties": {k: {"type": "number"} for k in "xyz"},
                "required": ["x", "y", "z"],
            },
            "rotation": {
                "title": "foxglove.Quaternion",
                "type": "object",
                "description": "Rotation component of the transform",
                "properties": {k: {"type": "number"} for k in "xyzw"},
                "required": ["x", "y", "z", "w"],
            },
        },
        "required": ["timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"],
    },
    "jvf.EpisodeInfo": {
        "title": "jvf.EpisodeInfo",
        "description": "What is needed to reproduce the episode",
        "type": "object",
        "properties": {
            "env": {"type": "string", "description": "registered env name (envs.make)"},
            "split": {"type": "string", "description": "task split, e.g. train / test"},
            "reset_key": {
                "type": "array",
                "items": {"type": "integer", "minimum": 0, "maximum": 2**32 - 1},
                "minItems": 2,
                "maxItems": 2,
                "description": "raw jax.random.PRNGKey (two uint32) passed to env.reset",
            },
            "dt": {"type": "number", "exclusiveMinimum": 0, "description": "control period, s"},
            "image_size": {
                "type": ["array", "null"],
                "items": {"type": "integer", "minimum": 1},
                "minItems": 2,
                "maxItems": 2,
                "description": "camera frame [H, W], or null without a camera",
            },
            "camera": {"type": "string", "description": "scene camera of the frames (envs.scene.CAMERAS); optional"},
            "jvf_version": {"type": ["string", "null"]},
            "git_rev": {"type": ["string", "null"], "description": "git describe --always --dirty, if available"},
            "source": {"type": "string", "description": "who wrote the log: plan / data / ..."},
        },
        "required": ["env", "split", "reset_key", "dt", "image_size", "jvf_version", "git_rev", "source"],
    },
    "jvf.Instruction": {
        "title": "jvf.Instruction",
        "description": "The language instruction of the episode",
        "type": "object",
        "properties": {
            "spec": {"type": "object", "description": "structured task: task name, object indices, colour names"},
            "text": {"type": "string", "description": "the instruction as given to the value function"},
        },
        "required": ["spec", "text"],
    },
    "jvf.State": {
        "title": "jvf.State",
        "description": "Robot state s_t",
        "type": "object",
        "properties": {
            "t": _STEP,
            "s": _vector(STATE_DIM, "ee x, y, z (m); ee extrinsic-xyz euler (rad); gripper opening (m)"),
            "diverged": {"type": "boolean", "description": "physics diverged at or before this step"},
            "reward": {"type": "number", "description": "optional per-step reward"},
        },
        "required": ["t", "s", "diverged"],
    },
    "jvf.Action": {
        "title": "jvf.Action",
        "description": "The action applied at step t",
        "type": "object",
        "properties": {"t": _STEP, "a": _vector(ACTION_DIM, "7-D action")},
        "required": ["t", "a"],
    },
    "jvf.Success": {
        "title": "jvf.Success",
        "description": "Success of the episode instruction (and optionally of other instructions)",
        "type": "object",
        "properties": {
            "t": _STEP,
            "success": {"type": "boolean"},
            "reward": {"type": "number", "description": "optional reward"},
            "labels": {
                "type": "array",
                "items": {
                    "type": "object",
                    "properties": {
                        "text": {"type": "string"},
                        "success": {"type": "boolean"},
                        "spec": {"type": "object"},
                    },
                    "required": ["text", "success"],
                },
            },
        },
        "required": ["t", "success"],
    },
    "jvf.PlanInfo": {
        "title": "jvf.PlanInfo",
        "description": "One planner call",
        "type": "object",
        "properties": {
            "t": _STEP,
            "planner": {"type": "string"},
            "candidate_values": _numbers("value of each candidate chunk"),
            "chosen": {"type": "integer", "minimum": 0, "description": "index of the chosen candidate"},
            "predicted_values": _numbers("predicted values along the chosen chunk"),
            "latency_ms": {"type": "number", "minimum": 0, "description": "wall-clock planning time"},
        },
        "required": ["t", "planner", "candidate_values", "chosen", "predicted_values", "latency_ms"],
    },
    "jvf.Warning": {
        "title": "jvf.Warning",
        "description": "Something worth a look",
        "type": "object",
        "properties": {"t": _STEP, "message": {"type": "string"}, "code": {"type": "string"}},
        "required": ["t", "message"],
    },
}

TOPIC_SCHEMAS: dict[str, str] = {
    "/episode": "jvf.EpisodeInfo",
    "/instruction": "jvf.Instruction",
    "/state": "jvf.State",
    "/action": "jvf.Action",
    "/camera/image": "foxglove.CompressedImage",
    "/tf": "foxglove.FrameTransform",
    "/success": "jvf.Success",
    "/plan": "jvf.PlanInfo",
    "/warning": "jvf.Warning",
    "/goal/image": "foxglove.CompressedImage",
}
IMAGE_TOPICS = ("/camera/image", "/goal/image")  # decoded into LogMessage.image

# ----------------------------------------------------------------------------------------------------------------
# Small helpers
# ----------------------------------------------------------------------------------------------------------------


def key_to_list(key: Any) -> list[int]:
    """A raw ``jax.random.PRNGKey`` (uint32 [2]) as the two-int list that EpisodeInfo.reset_key holds.

    A new-style typed key (``jax.random.key``) must be converted first with ``jax.random.key_data``.
    """
    try:
        arr = np.asarray(key)
    except TypeError as e:  # typed JAX keys refuse conversion
        raise LogError(f"cannot convert key {key!r} to two uint32: use jax.random.key_data(key) first") from e
    if arr.shape != (2,) or arr.dtype.kind not in "ui":
        raise LogError(f"reset_key must be a raw PRNG key of two uint32, got shape {arr.shape} dtype {arr.dtype}")
    out = [int(v) for v in arr]
    if any(v < 0 or v >= 2**32 for v in out):
        raise LogError(f"reset_key values must be uint32, got {out}")
    return out


def episode_path(root: str | os.PathLike, *, source: str, env: str, split: str, index: int) -> Path:
    """The conventional file of one episode: ``<root>/<source>-<env>-<split>-<index:06d>.mcap``."""
    for name, v in (("source", source), ("env", env), ("split", split)):
        if not v or any(c in v for c in "/\\\0") or v in (".", ".."):
            raise LogError(f"{name}={v!r} cannot be part of a file name")
    if operator.index(index) < 0:
        raise LogError(f"episode index must be >= 0, got {index}")
    return Path(root) / f"{source}-{env}-{split}-{operator.index(index):06d}.mcap"


def sampled_for_logging(index: int, fraction: float, seed: int = 0) -> bool:
    """Whether data generation logs episode ``index`` when it logs a ``fraction`` of episodes (opt-in).

    Deterministic and independent of batching: a hash of (seed, index), so a resumed or re-sharded run logs the same
    episodes. ``fraction`` 0 logs none, 1 logs all.
    """
    if not 0.0 <= fraction <= 1.0:
        raise LogError(f"log fraction must be in [0, 1], got {fraction}")
    h = zlib.crc32(struct.pack("<qq", int(seed), operator.index(index)))
    return h < fraction * 2**32


def euler_xyz_to_quat(euler: Sequence[float]) -> tuple[float, float, float, float]:
    """Extrinsic x-y-z euler angles (rad; R = Rz(c) @ Ry(b) @ Rx(a)) -> unit quaternion (x, y, z, w)."""
    a, b, c = (0.5 * float(v) for v in euler)
    ca, sa, cb, sb, cc, sc = math.cos(a), math.sin(a), math.cos(b), math.sin(b), math.cos(c), math.sin(c)
    w = ca * cb * cc + sa * sb * sc
    x = sa * cb * cc - ca * sb * sc
    y = ca * sb * cc + sa * cb * sc
    z = ca * cb * sc - sa * sb * cc
    return x, y, z, w


def _jsonable(value: Any, where: str) -> Any:
    """Plain JSON types from numpy / JAX arrays, tuples and mappings; refuses non-finite floats."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        f = float(value)
        if not math.isfinite(f):
            raise NonFiniteError(f"refusing to log a non-finite number ({f}) at {where}: a NaN must never reach a log")
        return f
    if isinstance(value, Mapping):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise LogError(f"JSON keys must be strings, got {k!r} at {where}")
            out[k] = _jsonable(v, f"{where}.{k}")
        return out
    if isinstance(value, (list, tuple)):
        return [_jsonable(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if hasattr(value, "__array__") or isinstance(value, np.ndarray):
        try:
            arr = np.asarray(value)
        except (TypeError, ValueError) as e:  # e.g. a typed JAX key
            raise LogError(f"cannot log {type(value).__name__} at {where}: {e}") from e
        if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
            bad = np.argwhere(~np.isfinite(arr))[0].tolist()
            raise NonFiniteError(
                f"refusing to log a non-finite number ({arr[tuple(bad)]}) at {where}{bad}: a NaN must never reach a log"
            )
        if arr.dtype.kind not in "biuf":
            raise LogError(f"cannot log an array of dtype {arr.dtype} at {where}")
        return arr.tolist()
    raise LogError(f"cannot log a value of type {type(value).__name__} at {where}: use JSON types or numpy arrays")


def _vector_field(value: Any, n: int, where: str) -> list[float]:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise LogError(f"{where} must be a float array of shape [{n}], got {value!r}") from e
    if arr.shape != (n,):
        raise LogError(f"{where} must have shape [{n}], got {list(arr.shape)}")
    if not np.all(np.isfinite(arr)):
        i = int(np.argwhere(~np.isfinite(arr))[0][0])
        raise NonFiniteError(f"refusing to log a non-finite number ({arr[i]}) at {where}[{i}]: a NaN must never "
                             f"reach a log (log the last finite state with diverged=True)")
    return [float(v) for v in arr]


def _dumps(payload: dict, where: str) -> bytes:
    try:
        return json.dumps(payload, allow_nan=False, separators=(",", ":")).encode()
    except ValueError as e:  # belt and braces: _jsonable already refused non-finite numbers
        raise NonFiniteError(f"refusing to log {where}: {e}") from e


def _png(image: Any, image_size: list[int] | None, where: str) -> bytes:
    from PIL import Image

    arr = np.asarray(image)
    if arr.dtype != np.uint8 or arr.ndim != 3 or arr.shape[2] != 3:
        raise LogError(f"{where} must be a uint8 array [H, W, 3], got dtype {arr.dtype} shape {list(arr.shape)}")
    if image_size is None:
        raise LogError(f"{where}: the episode info has image_size=None; give info['image_size'] = [H, W] to log images")
    if list(arr.shape[:2]) != list(image_size):
        raise LogError(f"{where} has size {list(arr.shape[:2])} but the episode info says image_size={image_size}")
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(arr)).save(buf, format="PNG", compress_level=6)
    return buf.getvalue()


@functools.lru_cache(maxsize=None)
def _package_version(pkg: str) -> str:
    """An installed distribution's version, "?" where it is not installed."""
    import importlib.metadata

    try:
        return importlib.metadata.version(pkg)
    except importlib.metadata.PackageNotFoundError:  # pragma: no cover
        return "?"


def _mcap_version() -> str:
    return _package_version("mcap")


@functools.lru_cache(maxsize=1)
def host_cpu() -> dict:
    """The host CPU: {"model": its model name, "isa": the widest x86 vector extension it has ("avx512f", "avx2",
    ...; "" elsewhere)}. XLA compiles CPU programs for the host's ISA, so floating-point results (MJX physics, and the
    scenes and encoders made from it) may differ between machines although code and seeds agree."""
    import platform

    model, flags = platform.processor() or platform.machine(), set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, val = line.partition(":")
                if key.strip() == "model name" and val.strip():
                    model = val.strip()
                elif key.strip() == "flags":
                    flags = set(val.split())
                    break
    except OSError:
        pass
    isa = next((x for x in ("avx512f", "avx2", "avx", "sse4_2") if x in flags), "")
    return {"model": model, "isa": isa}


def provenance(command: str | None = None) -> dict:
    """What made a result: the command (default: this process's argv), git revision, UTC date, JAX, jaxlib, MuJoCo and
    Python versions, backend, device kind and counts, the host CPU (``host_cpu``) and XLA_FLAGS. Every benchmark and
    experiment JSON carries one."""
    import datetime
    import platform
    import sys

    import jax

    dev = jax.devices()[0]
    cpu = host_cpu()
    return {
        "command": command if command is not None else " ".join([os.path.basename(sys.executable)] + sys.argv),
        "git_revision": git_revision() or "unknown",
        "date_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "jax": jax.__version__, "jaxlib": _package_version("jaxlib"), "mujoco": _package_version("mujoco"),
        "python": platform.python_version(),
        "backend": jax.default_backend(), "device": getattr(dev, "device_kind", str(dev)),
        "num_devices": jax.device_count(), "cpu_count": os.cpu_count(),
        "cpu_model": cpu["model"], "cpu_isa": cpu["isa"], "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }


@functools.lru_cache(maxsize=1)
def git_revision() -> str | None:
    """The checkout's revision (``git describe --always --dirty --abbrev=40``). ``JVF_GIT_REV``, when set, wins: a
    copy of the tree whose ``.git`` is not the one it came from (a remote device's copy) says where it came from."""
    if os.environ.get("JVF_GIT_REV"):
        return os.environ["JVF_GIT_REV"]
    here = Path(__file__).resolve().parent
    try:
        out = subprocess.run(
            ["git", "-C", str(here), "describe", "--always", "--dirty", "--abbrev=40"],
            capture_output=True, text=True, timeout=5, check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    rev = out.stdout.strip()
    return rev if out.returncode == 0 and rev else None


def _jvf_version() -> str | None:
    try:
        import jvf

        return getattr(jvf, "__version__", None)
    except ImportError:  # pragma: no cover - logs.py lives inside jvf
        return None


def _normalise_info(info: Mapping[str, Any]) -> dict:
    if not isinstance(info, Mapping):
        raise LogError(f"info must be a dict, got {type(info).__name__}")
    if "reset_key" not in info:
        raise LogError("info['reset_key'] is required: the two uint32 of the raw PRNG key passed to env.reset")
    out = _jsonable({**info, "reset_key": key_to_list(info["reset_key"])}, "/episode")
    for k in ("env", "split", "source"):
        if not isinstance(out.get(k), str) or not out[k]:
            raise LogError(f"info[{k!r}] must be a non-empty string, got {out.get(k)!r}")
    dt = out.get("dt", DEFAULT_DT)
    if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not dt > 0:
        raise LogError(f"info['dt'] must be a positive number of seconds, got {dt!r}")
    out["dt"] = float(dt)
    size = out.get("image_size")
    if size is not None:
        if not (isinstance(size, list) and len(size) == 2 and all(isinstance(v, int) and v > 0 for v in size)):
            raise LogError(f"info['image_size'] must be [H, W] (positive ints) or None, got {size!r}")
    out["image_size"] = size
    out.setdefault("jvf_version", _jvf_version())
    out.setdefault("git_rev", git_revision())
    return out


class _DirectFile:
    """A write-only file whose every write goes straight to the OS (no user-space buffer), for crash safety."""

    def __init__(self, fd: int, fsync: bool):
        self._fd = fd
        self._pos = 0
        self._fsync = fsync

    def write(self, data: bytes) -> int:
        view = memoryview(data)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]
            self._pos += n
        return len(data)

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        if self._fsync:
            os.fsync(self._fd)

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


# ----------------------------------------------------------------------------------------------------------------
# Writer
# ----------------------------------------------------------------------------------------------------------------


class EpisodeLogWriter:
    """Writes one episode to one MCAP file. Use as a context manager, or call :meth:`close`.

    Args:
      path: the ``.mcap`` file to create (parent directories are created).
      info: the EpisodeInfo: ``env``, ``split``, ``reset_key`` (two uint32; see :func:`key_to_list`) and
        ``source`` are required; ``dt`` defaults to 0.1 s; ``image_size`` = [H, W] is required to log images;
        ``jvf_version`` and ``git_rev`` are filled in when absent. Extra JSON fields are kept.
      force: replace an existing file. Without it an existing file raises :class:`FileExistsError`.
      chunk_size: bytes after which a chunk is ended early (a chunk also ends after every step).
      fsync: fsync after every step (survives power loss, not only a killed process).

    If the ``with`` block raises, a ``/warning`` saying so is logged and the file is still finished properly.
    """

    def __init__(self, path: str | os.PathLike, *, info: Mapping[str, Any], force: bool = False,
                 chunk_size: int = DEFAULT_CHUNK_SIZE, fsync: bool = False):
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self.info = _normalise_info(info)  # validate before touching the disk
        self.dt = self.info["dt"]
        self._dt_ns = int(round(self.dt * 1e9))
        self._closed = True
        self._last_t: int | None = None
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = {}

        mcap_version = _mcap_version()  # before the file exists: the header follows its creation at once
        self.path.parent.mkdir(parents=True, exist_ok=True)
        flags = os.O_WRONLY | os.O_CREAT | getattr(os, "O_CLOEXEC", 0) | (os.O_TRUNC if force else os.O_EXCL)
        try:
            fd = os.open(self.path, flags, 0o644)
        except FileExistsError:
            raise FileExistsError(
                f"refusing to overwrite the existing episode log {str(self.path)!r}: choose a new path or pass "
                f"force=True to replace it"
            ) from None
        self._file = _DirectFile(fd, fsync)
        try:
            self._mcap = Writer(self._file, chunk_size=int(chunk_size), compression=CompressionType.ZSTD,
                                enable_crcs=True, enable_data_crcs=True)
            self._mcap.start(profile="", library=f"jvf/{self.info.get('jvf_version')} mcap-python/{mcap_version}")
            self._closed = False
            self._write("/episode", 0, _dumps(self.info, "/episode"))
            self._mcap.flush()
        except BaseException:
            self._file.close()
            raise

    # -- internals ------------------------------------------------------------------------------------------------

    def _channel(self, topic: str) -> int:
        if topic not in self._channels:
            name = TOPIC_SCHEMAS[topic]
            schema_id = self._mcap.register_schema(name=name, encoding="jsonschema",
                                                   data=json.dumps(SCHEMAS[name], indent=1).encode())
            self._channels[topic] = self._mcap.register_channel(topic=topic, message_encoding="json",
                                                                schema_id=schema_id)
            self._sequence[topic] = 0
        return self._channels[topic]

    def _write(self, topic: str, time_ns: int, data: bytes) -> None:
        channel_id = self._channel(topic)
        self._mcap.add_message(channel_id=channel_id, log_time=time_ns, publish_time=time_ns, data=data,
                               sequence=self._sequence[topic])
        self._sequence[topic] += 1

    def _check_open(self) -> None:
        if self._closed:
            raise LogError(f"the episode log {str(self.path)!r} is closed")

    def _stamp(self, time_ns: int) -> dict:
        return {"sec": time_ns // 1_000_000_000, "nsec": time_ns % 1_000_000_000}

    def _commit(self, messages: list[tuple[str, int, bytes]]) -> None:
        for topic, time_ns, data in messages:
            self._write(topic, time_ns, data)
        self._mcap.flush()  # ends the chunk and hands it to the OS (and fsyncs if asked)

    # -- public ---------------------------------------------------------------------------------------------------

    def write_instruction(self, spec: Mapping[str, Any], text: str) -> None:
        """Logs the instruction (at the time of the last step written, 0 before the first)."""
        self._check_open()
        if not isinstance(spec, Mapping):
            raise LogError(f"instruction spec must be a dict, got {type(spec).__name__}")
        if not isinstance(text, str):
            raise LogError(f"instruction text must be a string, got {type(text).__name__}")
        payload = {"spec": _jsonable(spec, "/instruction.spec"), "text": text}
        t = self._last_t or 0
        self._commit([("/instruction", t * self._dt_ns, _dumps(payload, "/instruction"))])

    def write_goal_image(self, image: Any) -> None:
        """Logs the goal image of an image-goal planner (B1), uint8 [H, W, 3] matching ``info['image_size']``, at the
        time of the last step written (0 before the first)."""
        self._check_open()
        png = _png(image, self.info["image_size"], "/goal/image")
        time_ns = (self._last_t or 0) * self._dt_ns
        img = {"timestamp": self._stamp(time_ns), "frame_id": "goal", "data": base64.b64encode(png).decode("ascii"),
               "format": "png"}
        self._commit([("/goal/image", time_ns, _dumps(img, "/goal/image"))])

    def write_step(self, t: int, *, state: Any, action: Any = None, image: Any = None,
                   success: bool | Mapping[str, Any] | None = None, plan: Mapping[str, Any] | None = None,
                   warning: str | Mapping[str, Any] | None = None, reward: float | None = None,
                   diverged: bool = False) -> None:
        """Logs step ``t`` (strictly increasing) at simulated time ``t * dt``.

        Args:
          state: s_t, [7] floats; also logged as the ``/tf`` end-effector transform.
          action: the action applied at step t, [7] floats.
          image: the camera frame, uint8 [H, W, 3] matching ``info['image_size']``; stored as PNG.
          success: a bool for the episode instruction, or ``{"success": bool, "labels": [{"text", "success",
            "spec"?}, ...], "reward"?: float}``.
          plan: ``{"planner", "candidate_values" [K], "chosen", "predicted_values" [H], "latency_ms"}``.
          warning: a message, or ``{"message", "code"?}``.
          reward: optional per-step reward, stored in the State message.
          diverged: the physics diverged; ``state`` must still be finite (the last finite state).

        Everything is validated before anything is written: on an error (e.g. :class:`NonFiniteError`) the step is
        not logged and the writer stays usable.
        """
        self._check_open()
        try:
            t_int = operator.index(t)  # int, numpy or JAX integer scalar
        except TypeError:
            t_int = -1
        if isinstance(t, bool) or t_int < 0:
            raise LogError(f"step t must be a non-negative int, got {t!r}")
        t = t_int
        if self._last_t is not None and t <= self._last_t:
            raise LogError(f"steps must be strictly increasing: got t={t} after t={self._last_t}")
        time_ns = t * self._dt_ns
        msgs: list[tuple[str, int, bytes]] = []

        s = _vector_field(state, STATE_DIM, f"/state.s (step {t})")
        state_msg: dict[str, Any] = {"t": t, "s": s, "diverged": bool(diverged)}
        if reward is not None:
            state_msg["reward"] = _jsonable(float(reward), f"/state.reward (step {t})")
        msgs.append(("/state", time_ns, _dumps(state_msg, "/state")))
        qx, qy, qz, qw = euler_xyz_to_quat(s[3:6])
        tf = {"timestamp": self._stamp(time_ns), "parent_frame_id": "world", "child_frame_id": "ee",
              "translation": {"x": s[0], "y": s[1], "z": s[2]}, "rotation": {"x": qx, "y": qy, "z": qz, "w": qw}}
        msgs.append(("/tf", time_ns, _dumps(tf, "/tf")))

        if action is not None:
            a = _vector_field(action, ACTION_DIM, f"/action.a (step {t})")
            msgs.append(("/action", time_ns, _dumps({"t": t, "a": a}, "/action")))

        if image is not None:
            png = _png(image, self.info["image_size"], f"/camera/image (step {t})")
            img = {"timestamp": self._stamp(time_ns), "frame_id": "camera",
                   "data": base64.b64encode(png).decode("ascii"), "format": "png"}
            msgs.append(("/camera/image", time_ns, _dumps(img, "/camera/image")))

        if success is not None:
            msgs.append(("/success", time_ns, _dumps(self._success_msg(t, success), "/success")))

        if plan is not None:
            msgs.append(("/plan", time_ns, _dumps(self._plan_msg(t, plan), "/plan")))

        if warning is not None:
            if isinstance(warning, str):
                warning = {"message": warning}
            if not isinstance(warning, Mapping) or not isinstance(warning.get("message"), str):
                raise LogError(f"warning must be a string or {{'message': str, 'code'?: str}}, got {warning!r}")
            w = {"t": t, **_jsonable(warning, f"/warning (step {t})")}
            msgs.append(("/warning", time_ns, _dumps(w, "/warning")))

        self._commit(msgs)
        self._last_t = t

    @staticmethod
    def _success_msg(t: int, success: Any) -> dict:
        if isinstance(success, (bool, np.bool_)):
            return {"t": t, "success": bool(success)}
        if not isinstance(success, Mapping) or not isinstance(success.get("success"), (bool, np.bool_)):
            raise LogError(f"success must be a bool or {{'success': bool, 'labels'?: [...]}}, got {success!r}")
        out = {"t": t, **_jsonable(success, f"/success (step {t})")}
        for i, lab in enumerate(out.get("labels", [])):
            if not (isinstance(lab, dict) and isinstance(lab.get("text"), str) and isinstance(lab.get("success"), bool)):
                raise LogError(f"success label {i} must be {{'text': str, 'success': bool, 'spec'?: dict}}, got {lab!r}")
        return out

    @staticmethod
    def _plan_msg(t: int, plan: Mapping[str, Any]) -> dict:
        if not isinstance(plan, Mapping):
            raise LogError(f"plan must be a dict, got {type(plan).__name__}")
        missing = [k for k in ("planner", "candidate_values", "chosen", "predicted_values", "latency_ms")
                   if k not in plan]
        if missing:
            raise LogError(f"plan info at step {t} lacks {missing}")
        out = {"t": t, **_jsonable(plan, f"/plan (step {t})")}
        for k in ("candidate_values", "predicted_values"):
            v = out[k]
            v = v if isinstance(v, list) else [v]
            if not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
                raise LogError(f"plan[{k!r}] at step {t} must be a list of numbers")
            out[k] = [float(x) for x in v]
        chosen = out["chosen"]
        if not isinstance(chosen, int) or isinstance(chosen, bool) or not 0 <= chosen < max(1, len(out["candidate_values"])):
            raise LogError(f"plan['chosen']={chosen!r} at step {t} is not an index into {len(out['candidate_values'])} "
                           f"candidates")
        if not isinstance(out["planner"], str):
            raise LogError(f"plan['planner'] at step {t} must be a string")
        out["latency_ms"] = float(out["latency_ms"])
        return out

    def close(self) -> None:
        """Writes the summary and footer and closes the file. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._mcap.finish()
        finally:
            self._file.flush()
            self._file.close()

    def __enter__(self) -> EpisodeLogWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None and not self._closed:
            try:
                t = self._last_t or 0
                w = {"t": t, "message": f"episode aborted by {exc_type.__name__}: {exc}"[:2000], "code": "aborted"}
                self._commit([("/warning", t * self._dt_ns, _dumps(w, "/warning"))])
            except Exception:  # the original exception matters more; still finish the file below
                pass
        self.close()


# ----------------------------------------------------------------------------------------------------------------
# Reader
# ----------------------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class LogMessage:
    """One decoded message. ``data`` is the decoded JSON object; ``image`` the decoded frame (uint8 [H, W, 3]) on
    ``/camera/image`` and ``/goal/image``, else None."""

    topic: str
    log_time: int  # ns of simulated time
    publish_time: int
    sequence: int
    data: dict
    image: np.ndarray | None = None


@dataclasses.dataclass(frozen=True)
class ChannelInfo:
    topic: str
    message_encoding: str
    schema_name: str
    schema_encoding: str
    schema_text: str


@dataclasses.dataclass
class EpisodeLog:
    """What :func:`read_log` recovered from one file.

    ``complete`` is True only for a file that ends with a valid footer and passed every check (CRCs included).
    ``error`` is None then; otherwise it describes the first problem and its byte offset (``break_offset``) and
    ``errors`` lists every problem. ``valid_until`` is the end offset of the last record parsed without trouble.
    """

    path: str
    messages: dict[str, list[LogMessage]]
    channels: dict[str, ChannelInfo]
    complete: bool
    error: str | None
    errors: list[str]
    break_offset: int | None
    valid_until: int
    file_size: int
    library: str | None = None

    # -- conveniences ---------------------------------------------------------------------------------------------

    def topic(self, name: str) -> list[LogMessage]:
        return self.messages.get(name, [])

    @property
    def info(self) -> dict | None:
        """The EpisodeInfo, or None when it was not recovered."""
        msgs = self.topic("/episode")
        return msgs[0].data if msgs else None

    @property
    def instruction(self) -> dict | None:
        """The first instruction ({"spec", "text"}), or None."""
        msgs = self.topic("/instruction")
        return msgs[0].data if msgs else None

    @property
    def num_steps(self) -> int:
        return len(self.topic("/state"))

    @property
    def success(self) -> bool | None:
        """The last logged success of the episode instruction, or None when none was logged."""
        msgs = self.topic("/success")
        return bool(msgs[-1].data["success"]) if msgs else None

    def steps(self, topic: str = "/state") -> list[int]:
        """The step index t of each message on ``topic`` (from its ``t`` field, else from its log_time and dt)."""
        dt_ns = int(round((self.info or {}).get("dt", DEFAULT_DT) * 1e9)) or 1
        return [int(m.data["t"]) if "t" in m.data else int(round(m.log_time / dt_ns)) for m in self.topic(topic)]

    def states(self) -> np.ndarray:
        """s_t of every State message, float32 [T, 7]."""
        return np.asarray([m.data["s"] for m in self.topic("/state")], np.float32).reshape(-1, STATE_DIM)

    def actions(self) -> np.ndarray:
        """Every logged action, float32 [T_a, 7] (``steps('/action')`` gives their t)."""
        return np.asarray([m.data["a"] for m in self.topic("/action")], np.float32).reshape(-1, ACTION_DIM)

    def goal_image(self) -> np.ndarray | None:
        """B1's goal image, uint8 [H, W, 3], or None when the log has none."""
        msgs = self.topic("/goal/image")
        return msgs[0].image if msgs else None

    def images(self) -> np.ndarray:
        """Every camera frame, uint8 [N, H, W, 3] (N may be 0)."""
        frames = [m.image for m in self.topic("/camera/image")]
        if not frames:
            h, w = (self.info or {}).get("image_size") or (0, 0)
            return np.zeros((0, h, w, 3), np.uint8)
        return np.stack(frames)

    def topic_counts(self) -> dict[str, int]:
        """Messages per topic, for every channel seen (zero counts included)."""
        counts = {t: 0 for t in self.channels}
        for t, msgs in self.messages.items():
            counts[t] = len(msgs)
        return dict(sorted(counts.items()))


class _Corrupt(Exception):
    """Internal: a record cannot be parsed."""


class _Cursor:
    """Bounds-checked little-endian reads from buf[pos:end]."""

    def __init__(self, buf: bytes, pos: int, end: int):
        self.buf, self.pos, self.end = buf, pos, end

    def _take(self, n: int, what: str) -> int:
        if n < 0 or self.pos + n > self.end:
            raise _Corrupt(f"{what} needs {n} bytes but only {self.end - self.pos} remain in the record")
        p = self.pos
        self.pos += n
        return p

    def u16(self, what: str) -> int:
        return struct.unpack_from("<H", self.buf, self._take(2, what))[0]

    def u32(self, what: str) -> int:
        return struct.unpack_from("<I", self.buf, self._take(4, what))[0]

    def u64(self, what: str) -> int:
        return struct.unpack_from("<Q", self.buf, self._take(8, what))[0]

    def raw(self, n: int, what: str) -> bytes:
        p = self._take(n, what)
        return self.buf[p:p + n]

    def string(self, what: str) -> str:
        n = self.u32(what + " length")
        try:
            return self.raw(n, what).decode("utf-8")
        except UnicodeDecodeError as e:
            raise _Corrupt(f"{what} is not UTF-8") from e

    def rest(self) -> bytes:
        p = self.pos
        self.pos = self.end
        return self.buf[p:self.end]


_OPCODES = {0x01: "Header", 0x02: "Footer", 0x03: "Schema", 0x04: "Channel", 0x05: "Message", 0x06: "Chunk",
            0x07: "MessageIndex", 0x08: "ChunkIndex", 0x09: "Attachment", 0x0A: "AttachmentIndex",
            0x0B: "Statistics", 0x0C: "Metadata", 0x0D: "MetadataIndex", 0x0E: "SummaryOffset", 0x0F: "DataEnd"}


def _decompress(compression: str, payload: bytes, size: int) -> bytes:
    if size > MAX_CHUNK_UNCOMPRESSED:
        raise _Corrupt(f"chunk claims {size} uncompressed bytes (limit {MAX_CHUNK_UNCOMPRESSED})")
    if compression == "":
        if len(payload) != size:
            raise _Corrupt(f"uncompressed chunk holds {len(payload)} bytes but claims {size}")
        return payload
    parts: list[bytes] = []
    got = 0
    try:
        if compression == "zstd":
            import zstandard

            reader = zstandard.ZstdDecompressor().stream_reader(io.BytesIO(payload))
            while got <= size:
                part = reader.read(min(1 << 20, size + 1 - got))
                if not part:
                    break
                parts.append(part)
                got += len(part)
        elif compression == "lz4":
            import lz4.frame

            dec = lz4.frame.LZ4FrameDecompressor()
            part = dec.decompress(payload, max_length=size + 1)
            parts.append(part)
            got = len(part)
        else:
            raise _Corrupt(f"unsupported chunk compression {compression!r}")
    except _Corrupt:
        raise
    except Exception as e:  # the codecs raise their own error types on garbage
        raise _Corrupt(f"{compression} decompression failed ({type(e).__name__}: {e})") from e
    data = b"".join(parts)
    if len(data) != size:
        raise _Corrupt(f"chunk decompressed to {len(data)}{'+' if len(data) > size else ''} bytes, expected {size}")
    return data


class _Parser:
    def __init__(self, buf: bytes):
        self.buf = buf
        self.schemas: dict[int, tuple[str, str, bytes]] = {}
        self.channels: dict[int, tuple[str, str, int]] = {}
        self.messages: dict[str, list[LogMessage]] = {}
        self.errors: list[str] = []
        self.break_offset: int | None = None

    def problem(self, offset: int, text: str) -> None:
        if self.break_offset is None:
            self.break_offset = offset
        self.errors.append(f"at byte {offset}: {text}")

    # -- records --------------------------------------------------------------------------------------------------

    def schema(self, c: _Cursor) -> None:
        sid = c.u16("schema id")
        name = c.string("schema name")
        enc = c.string("schema encoding")
        data = c.raw(c.u32("schema data length"), "schema data")
        if sid == 0:
            raise _Corrupt("schema id 0 is reserved")
        old = self.schemas.get(sid)
        if old is not None and old != (name, enc, data):
            raise _Corrupt(f"schema id {sid} redefined differently")
        self.schemas[sid] = (name, enc, data)

    def channel(self, c: _Cursor) -> None:
        cid = c.u16("channel id")
        sid = c.u16("channel schema id")
        topic = c.string("channel topic")
        enc = c.string("message encoding")
        meta_len = c.u32("channel metadata length")
        c.raw(meta_len, "channel metadata")
        old = self.channels.get(cid)
        if old is not None and old != (topic, enc, sid):
            raise _Corrupt(f"channel id {cid} redefined differently")
        self.channels[cid] = (topic, enc, sid)

    def message(self, c: _Cursor, offset: int) -> None:
        cid = c.u16("message channel id")
        seq = c.u32("message sequence")
        log_time = c.u64("message log_time")
        publish_time = c.u64("message publish_time")
        payload = c.rest()
        if cid not in self.channels:
            self.problem(offset, f"message refers to unknown channel id {cid}; skipped")
            return
        topic, enc, _sid = self.channels[cid]
        if enc != "json":
            self.problem(offset, f"message on {topic} has encoding {enc!r}, only 'json' is decoded; skipped")
            return
        try:
            data = json.loads(payload, parse_constant=_refuse_constant)
            if not isinstance(data, dict):
                raise ValueError(f"expected a JSON object, got {type(data).__name__}")
            image = _decode_image(data) if topic in IMAGE_TOPICS else None
        except Exception as e:  # untrusted bytes: any decoding failure is a damaged message, never a crash
            self.problem(offset, f"message on {topic} cannot be decoded ({type(e).__name__}: {e}); skipped")
            return
        self.messages.setdefault(topic, []).append(LogMessage(topic, log_time, publish_time, seq, data, image))

    def chunk(self, c: _Cursor, offset: int) -> None:
        c.u64("chunk message_start_time")
        c.u64("chunk message_end_time")
        size = c.u64("chunk uncompressed_size")
        crc = c.u32("chunk uncompressed_crc")
        compression = c.string("chunk compression")
        payload = c.raw(c.u64("chunk records length"), "chunk records")
        data = _decompress(compression, payload, size)
        if crc != 0 and zlib.crc32(data) != crc:
            raise _Corrupt("chunk CRC mismatch")
        # Parse the inner records fully before keeping any, so that a bad chunk contributes nothing.
        inner = _Parser(b"")
        inner.schemas, inner.channels = dict(self.schemas), dict(self.channels)
        inner.buf = data
        pos = 0
        while pos < len(data):
            if len(data) - pos < 9:
                raise _Corrupt(f"truncated record header inside the chunk at chunk offset {pos}")
            opcode = data[pos]
            length = struct.unpack_from("<Q", data, pos + 1)[0]
            body = pos + 9
            if length > len(data) - body:
                raise _Corrupt(f"record inside the chunk at chunk offset {pos} overruns the chunk")
            rc = _Cursor(data, body, body + length)
            if opcode == 0x03:
                inner.schema(rc)
            elif opcode == 0x04:
                inner.channel(rc)
            elif opcode == 0x05:
                inner.message(rc, offset)
            pos = body + length
        self.schemas, self.channels = inner.schemas, inner.channels
        for topic, msgs in inner.messages.items():
            self.messages.setdefault(topic, []).extend(msgs)
        for e in inner.errors:
            self.errors.append(e)
            if self.break_offset is None:
                self.break_offset = offset


def _refuse_constant(name: str) -> Any:
    raise ValueError(f"non-finite number {name} in a log message")


def _decode_image(data: dict) -> np.ndarray:
    from PIL import Image

    raw = base64.b64decode(data["data"], validate=True)
    with Image.open(io.BytesIO(raw)) as im:
        im.load()
        arr = np.asarray(im.convert("RGB"), dtype=np.uint8)
    return arr


def read_log(path: str | os.PathLike) -> EpisodeLog:
    """Reads an episode log, recovering what it can from a truncated or damaged file.

    Raises :class:`LogError` if the file cannot be read or is not an MCAP file. Otherwise returns an
    :class:`EpisodeLog`; check ``complete`` / ``error``. Never raises another exception type for bad file contents.
    """
    p = Path(path)
    try:
        buf = p.read_bytes()
    except FileNotFoundError:
        raise LogError(f"no such episode log: {str(p)!r}") from None
    except IsADirectoryError:
        raise LogError(f"{str(p)!r} is a directory, not an episode log") from None
    except OSError as e:
        raise LogError(f"cannot read {str(p)!r}: {e.strerror or e}") from None
    if len(buf) < len(MCAP_MAGIC) or buf[:len(MCAP_MAGIC)] != MCAP_MAGIC:
        raise LogError(f"{str(p)!r} is not an MCAP file (it does not start with the MCAP magic bytes; "
                       f"{len(buf)} bytes)")

    ps = _Parser(buf)
    n = len(buf)
    pos = len(MCAP_MAGIC)
    valid_until = pos
    library = None
    saw_header = saw_data_end = saw_footer = False
    while True:
        if pos == n:
            ps.problem(pos, "the file ends without an MCAP footer: it was truncated (the writer did not finish)")
            break
        if n - pos < 9:
            ps.problem(pos, f"the file ends inside a record header ({n - pos} of 9 bytes): truncated")
            break
        opcode = buf[pos]
        length = struct.unpack_from("<Q", buf, pos + 1)[0]
        body = pos + 9
        name = _OPCODES.get(opcode, f"opcode 0x{opcode:02x}")
        if length > n - body:
            ps.problem(pos, f"{name} record needs {length} bytes but the file ends after {n - body}: truncated "
                            f"or corrupt")
            break
        c = _Cursor(buf, body, body + length)
        end = body + length
        try:
            if not saw_header:
                saw_header = True
                if opcode != 0x01:
                    raise _Corrupt(f"the first record is {name}, not a Header")
                c.string("header profile")
                library = c.string("header library")
            elif opcode == 0x03:
                ps.schema(c)
            elif opcode == 0x04:
                ps.channel(c)
            elif opcode == 0x05:
                ps.message(c, pos)
            elif opcode == 0x06:
                ps.chunk(c, pos)
            elif opcode == 0x0F:
                stored = c.u32("data section crc")
                saw_data_end = True
                if stored != 0 and zlib.crc32(memoryview(buf)[:pos]) != stored:
                    raise _Corrupt("data section CRC mismatch: the file was altered or damaged before this point")
            elif opcode == 0x02:
                saw_footer = True
                summary_start = c.u64("footer summary_start")
                c.u64("footer summary_offset_start")
                stored = c.u32("footer summary_crc")
                if stored != 0:
                    start = summary_start if summary_start != 0 else pos
                    if not len(MCAP_MAGIC) <= start <= pos:
                        raise _Corrupt(f"footer summary_start {summary_start} is outside the file")
                    if zlib.crc32(memoryview(buf)[start:pos + 9 + 16]) != stored:
                        raise _Corrupt("summary CRC mismatch: the summary or footer is damaged")
        except _Corrupt as e:
            ps.problem(pos, f"{name} record is damaged ({e}); skipped")
        else:
            if ps.break_offset is None:
                valid_until = end
        pos = end
        if saw_footer:
            if buf[pos:pos + len(MCAP_MAGIC)] != MCAP_MAGIC:
                ps.problem(pos, "the closing MCAP magic after the footer is missing or damaged")
            elif pos + len(MCAP_MAGIC) != n:
                ps.problem(pos + len(MCAP_MAGIC), f"{n - pos - len(MCAP_MAGIC)} unexpected bytes after the end")
            elif ps.break_offset is None:
                valid_until = n
            if not saw_data_end:
                ps.problem(pos, "no DataEnd record before the footer")
            break

    channels = {}
    for topic, enc, sid in ps.channels.values():
        sname, senc, sdata = ps.schemas.get(sid, ("", "", b""))
        channels[topic] = ChannelInfo(topic, enc, sname, senc, sdata.decode("utf-8", errors="replace"))
    error = None
    if ps.errors:
        total = sum(len(v) for v in ps.messages.values())
        error = (f"{str(p)!r} is incomplete or damaged {ps.errors[0]}; recovered {total} messages"
                 + (f" ({len(ps.errors) - 1} more problems)" if len(ps.errors) > 1 else ""))
    return EpisodeLog(path=str(p), messages=ps.messages, channels=channels, complete=not ps.errors, error=error,
                      errors=ps.errors, break_offset=ps.break_offset, valid_until=valid_until, file_size=n,
                      library=library)


# ----------------------------------------------------------------------------------------------------------------
# Schema validation
# ----------------------------------------------------------------------------------------------------------------

_JSON_TYPES = {
    "object": lambda v: isinstance(v, dict),
    "array": lambda v: isinstance(v, list),
    "string": lambda v: isinstance(v, str),
    "boolean": lambda v: isinstance(v, bool),
    "null": lambda v: v is None,
    "number": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool),
    "integer": lambda v: (isinstance(v, int) and not isinstance(v, bool)) or (isinstance(v, float) and v.is_integer()),
}


def _check(value: Any, schema: Mapping[str, Any], where: str, out: list[str]) -> None:
    """The JSON-Schema subset used in SCHEMAS: type, properties, required, items, min/maxItems, (exclusive)min/max."""
    types = schema.get("type")
    if types is not None:
        types = [types] if isinstance(types, str) else list(types)
        if not any(_JSON_TYPES[t](value) for t in types):
            out.append(f"{where}: expected {'/'.join(types)}, got {type(value).__name__}")
            return
    if isinstance(value, dict):
        for k in schema.get("required", []):
            if k not in value:
                out.append(f"{where}: missing required field {k!r}")
        for k, sub in schema.get("properties", {}).items():
            if k in value:
                _check(value[k], sub, f"{where}.{k}", out)
    elif isinstance(value, list):
        if "minItems" in schema and len(value) < schema["minItems"]:
            out.append(f"{where}: {len(value)} items, at least {schema['minItems']} required")
        if "maxItems" in schema and len(value) > schema["maxItems"]:
            out.append(f"{where}: {len(value)} items, at most {schema['maxItems']} allowed")
        if "items" in schema:
            for i, v in enumerate(value):
                _check(v, schema["items"], f"{where}[{i}]", out)
    elif _JSON_TYPES["number"](value):
        if "minimum" in schema and value < schema["minimum"]:
            out.append(f"{where}: {value} < minimum {schema['minimum']}")
        if "maximum" in schema and value > schema["maximum"]:
            out.append(f"{where}: {value} > maximum {schema['maximum']}")
        if "exclusiveMinimum" in schema and value <= schema["exclusiveMinimum"]:
            out.append(f"{where}: {value} <= exclusive minimum {schema['exclusiveMinimum']}")


def validate_schemas(log: EpisodeLog) -> list[str]:
    """Checks every known topic: its schema name, schema and message encodings, that the embedded JSON-Schema text
    parses and requires at least jvf's required fields, and that every message has the required fields with the
    right types. Also checks that CompressedImage timestamps equal the message log_time. Returns the problems found
    ([] when all is well)."""
    problems: list[str] = []
    for topic, ch in sorted(log.channels.items()):
        expected = TOPIC_SCHEMAS.get(topic)
        if expected is None:
            continue  # a topic jvf does not define: nothing to check it against
        if ch.schema_name != expected:
            problems.append(f"{topic}: schema {ch.schema_name!r}, expected {expected!r}")
            continue
        if ch.schema_encoding != "jsonschema":
            problems.append(f"{topic}: schema encoding {ch.schema_encoding!r}, expected 'jsonschema'")
        if ch.message_encoding != "json":
            problems.append(f"{topic}: message encoding {ch.message_encoding!r}, expected 'json'")
        canonical = SCHEMAS[expected]
        try:
            embedded = json.loads(ch.schema_text)
        except ValueError as e:
            problems.append(f"{topic}: the embedded schema is not JSON ({e})")
        else:
            if not isinstance(embedded, dict):
                problems.append(f"{topic}: the embedded schema is not a JSON object")
            else:
                if embedded.get("title") != expected:
                    problems.append(f"{topic}: embedded schema title {embedded.get('title')!r}, expected {expected!r}")
                lacking = set(canonical["required"]) - set(embedded.get("required", []))
                if lacking:
                    problems.append(f"{topic}: embedded schema does not require {sorted(lacking)}")
                missing_props = set(canonical["required"]) - set(embedded.get("properties", {}))
                if missing_props:
                    problems.append(f"{topic}: embedded schema does not define {sorted(missing_props)}")
        for i, m in enumerate(log.topic(topic)):
            _check(m.data, canonical, f"{topic}[{i}]", problems)
            ts = m.data.get("timestamp")
            if isinstance(ts, dict) and isinstance(ts.get("sec"), int) and isinstance(ts.get("nsec"), int):
                if ts["sec"] * 1_000_000_000 + ts["nsec"] != m.log_time:
                    problems.append(f"{topic}[{i}]: timestamp {ts} differs from log_time {m.log_time}")
    return problems
