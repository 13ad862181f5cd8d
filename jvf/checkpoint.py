"""Atomic, pickle-free checkpoints: safetensors for arrays, JSON for the config and metadata.

Layout::

    ckpt_dir/
      step_000123/
        params.safetensors       # param pytree, nested dict/list keys flattened to dotted names ("blocks.0.attn.q.w")
        opt_state.safetensors    # optional: optimizer state, named by pytree path; loaded against a template
        meta.json                # format version, config (type + fields), step, metrics/extra, tree structure,
                                 # dtype/shape of every tensor, size and sha256 of every file
      latest                     # text: "step_000123", written last

A step is written into a hidden temp directory (``.tmp-step_000123-<random>``) in ``ckpt_dir``; every file is
fsynced, the directory is renamed into place, the parent directory is fsynced, and only then is ``latest`` replaced
(temp file, fsync, ``os.replace``). A process killed at any point leaves every completed checkpoint readable;
leftover temp entries are ignored. Anything that does not match -- truncated or altered file, missing or extra
tensor, wrong shape or dtype, wrong config type or fields -- raises ``CheckpointError`` naming what is wrong.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import shutil
import tempfile
import typing
from typing import Any

import jax
import numpy as np
import safetensors.numpy

FORMAT_VERSION = 2  # 2: meta.json carries "meta_sha256", a checksum of the rest of itself
READABLE_VERSIONS = (1, 2)
PARAMS_FILE = "params.safetensors"
OPT_FILE = "opt_state.safetensors"
META_FILE = "meta.json"
LATEST = "latest"
_STEP_RE = re.compile(r"^step_(\d+)$")
_STORED_AS = {"bfloat16": np.uint16}  # dtypes numpy/safetensors lack, stored as raw bits


class CheckpointError(ValueError):
    """A checkpoint is missing, corrupt, or does not match what the caller expects."""


def step_dirname(step: int) -> str:
    return f"step_{int(step):06d}"


# --------------------------------------------------------------------------------------------------------------------
# Config (de)serialisation
# --------------------------------------------------------------------------------------------------------------------
def config_to_json(cfg) -> dict:
    """Frozen dataclass -> {"type": name, "fields": {...}}; nested dataclasses recurse, tuples become lists."""
    if not dataclasses.is_dataclass(cfg):
        raise TypeError(f"config must be a dataclass instance, got {type(cfg).__name__}")

    def enc(v):
        if dataclasses.is_dataclass(v):
            return config_to_json(v)
        if isinstance(v, (tuple, list)):
            return [enc(x) for x in v]
        if isinstance(v, (bool, int, float, str)) or v is None:
            return v
        raise TypeError(f"config field value {v!r} of type {type(v).__name__} is not JSON-serialisable")

    return {"type": type(cfg).__name__, "fields": {f.name: enc(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}}


def complete_config_json(data, cfg_cls):
    """A serialised config of ``cfg_cls`` with the fields its class attribute ``FIELDS_ADDED_LATER`` ({name: the
    value it implies}) filled in where absent, recursing into nested dataclass fields: checkpoints and manifests
    written before such a field existed stay readable. Anything that is not a serialised config is returned as is."""
    if not (isinstance(data, dict) and isinstance(data.get("fields"), dict)):
        return data
    hints = typing.get_type_hints(cfg_cls)
    fields = {**getattr(cfg_cls, "FIELDS_ADDED_LATER", {}), **data["fields"]}
    for name, v in fields.items():
        if dataclasses.is_dataclass(hints.get(name)):
            fields[name] = complete_config_json(v, hints[name])
    return {**data, "fields": fields}


def config_from_json(data: dict, cfg_cls, where: str = "config"):
    """Inverse of ``config_to_json`` for class ``cfg_cls``; raises CheckpointError naming a mismatched field."""
    if not isinstance(data, dict) or "type" not in data or "fields" not in data:
        raise CheckpointError(f"{where}: not a serialised config")
    data = complete_config_json(data, cfg_cls)
    if data["type"] != cfg_cls.__name__:
        raise CheckpointError(f"{where}: config type is {data['type']!r}, expected {cfg_cls.__name__!r}")
    hints = typing.get_type_hints(cfg_cls)
    fields = {f.name: f for f in dataclasses.fields(cfg_cls)}
    stored = data["fields"]
    missing = sorted(set(fields) - set(stored))
    unknown = sorted(set(stored) - set(fields))
    if missing:
        raise CheckpointError(f"{where}: field(s) {missing} missing from the checkpoint's {cfg_cls.__name__}")
    if unknown:
        raise CheckpointError(f"{where}: unknown field(s) {unknown} for {cfg_cls.__name__}")

    def dec(v, tp, name):
        if dataclasses.is_dataclass(tp):
            return config_from_json(v, tp, f"{where}.{name}")
        origin = typing.get_origin(tp)
        if origin is tuple and isinstance(v, list):
            args = typing.get_args(tp)
            inner = args[0] if args and (len(args) == 2 and args[1] is Ellipsis) else None
            if inner is not None:
                return tuple(dec(x, inner, name) for x in v)
            if args and len(args) == len(v):
                return tuple(dec(x, a, name) for x, a in zip(v, args))
            return tuple(v)
        if tp is float and isinstance(v, int) and not isinstance(v, bool):
            return float(v)
        return v

    kwargs = {name: dec(stored[name], hints.get(name, Any), name) for name in fields}
    try:
        return cfg_cls(**kwargs)
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{where}: cannot build {cfg_cls.__name__}: {e}") from e


def config_diff(a, b) -> list[str]:
    """Names (dotted for nested configs) of the fields where dataclasses a and b differ, with both values."""
    out = []
    if type(a) is not type(b):
        return [f"type: {type(a).__name__} != {type(b).__name__}"]
    for f in dataclasses.fields(a):
        va, vb = getattr(a, f.name), getattr(b, f.name)
        if dataclasses.is_dataclass(va) and dataclasses.is_dataclass(vb):
            out += [f"{f.name}.{d}" for d in config_diff(va, vb)]
        elif va != vb:
            out.append(f"{f.name}: checkpoint has {va!r}, expected {vb!r}")
    return out


# --------------------------------------------------------------------------------------------------------------------
# Pytree flattening
# --------------------------------------------------------------------------------------------------------------------
def flatten_params(tree, prefix: str = "") -> tuple[dict[str, np.ndarray], Any]:
    """Nested dicts/lists of arrays -> ({dotted name: array}, structure). structure mirrors the tree in JSON terms:
    dicts stay dicts, lists stay lists, leaves become None."""
    flat: dict[str, np.ndarray] = {}

    def rec(node, name):
        if isinstance(node, dict):
            out = {}
            for k in node:
                if not isinstance(k, str) or "." in k or not k:
                    raise TypeError(f"param key {k!r} at {name or '<root>'} must be a non-empty str without '.'")
                out[k] = rec(node[k], f"{name}.{k}" if name else k)
            return out
        if isinstance(node, (list, tuple)):
            return [rec(x, f"{name}.{i}" if name else str(i)) for i, x in enumerate(node)]
        if node is None:
            raise TypeError(f"param leaf {name} is None")
        flat[name] = np.asarray(jax.device_get(node))
        return None

    structure = rec(tree, prefix)
    return flat, structure


def unflatten_params(flat: dict[str, np.ndarray], structure, prefix: str = ""):
    def rec(node, name):
        if isinstance(node, dict):
            return {k: rec(v, f"{name}.{k}" if name else k) for k, v in node.items()}
        if isinstance(node, list):
            return [rec(v, f"{name}.{i}" if name else str(i)) for i, v in enumerate(node)]
        if name not in flat:
            raise CheckpointError(f"tensor {name!r} missing from checkpoint")
        return flat[name]

    return rec(structure, prefix)


def _path_name(path) -> str:
    parts = []
    for entry in path:
        if isinstance(entry, jax.tree_util.DictKey):
            parts.append(str(entry.key))
        elif isinstance(entry, jax.tree_util.SequenceKey):
            parts.append(str(entry.idx))
        elif isinstance(entry, jax.tree_util.GetAttrKey):
            parts.append(entry.name)
        elif isinstance(entry, jax.tree_util.FlattenedIndexKey):
            parts.append(str(entry.key))
        else:
            parts.append(str(entry))
    return ".".join(parts) if parts else "<root>"


def flatten_by_path(tree) -> dict[str, np.ndarray]:
    """Any pytree (e.g. an optax state) -> {path name: array}. Reloading needs a template of the same structure."""
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    flat = {}
    for path, leaf in leaves:
        name = _path_name(path)
        if name in flat:
            raise TypeError(f"duplicate pytree path name {name!r}")
        flat[name] = np.asarray(jax.device_get(leaf))
    return flat


def _check_against(flat: dict[str, np.ndarray], like, what: str):
    """Raise CheckpointError unless flat has exactly like's leaves (names, shapes, dtypes); return like-structured."""
    leaves, treedef = jax.tree_util.tree_flatten_with_path(like)
    names = [_path_name(p) for p, _ in leaves]
    missing = [n for n in names if n not in flat]
    if missing:
        raise CheckpointError(f"{what}: tensor(s) {missing[:5]} missing from checkpoint")
    extra = sorted(set(flat) - set(names))
    if extra:
        raise CheckpointError(f"{what}: unexpected tensor(s) {extra[:5]} in checkpoint")
    out = []
    for name, (_, leaf) in zip(names, leaves):
        arr = flat[name]
        shape, dtype = tuple(np.shape(leaf)), np.dtype(leaf.dtype) if hasattr(leaf, "dtype") else np.asarray(leaf).dtype
        if tuple(arr.shape) != shape:
            raise CheckpointError(f"{what}: tensor {name!r} has shape {tuple(arr.shape)}, expected {shape}")
        if arr.dtype != dtype:
            raise CheckpointError(f"{what}: tensor {name!r} has dtype {arr.dtype}, expected {dtype}")
        out.append(arr)
    return jax.tree_util.tree_unflatten(treedef, out)


# --------------------------------------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------------------------------------
def _fsync_dir(path: str):
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _write_file(path: str, data: bytes):
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def atomic_write(path: str, data: bytes):
    """Write data to path atomically: temp file in the same directory, fsync, os.replace, fsync the directory."""
    d = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=f".tmp-{os.path.basename(path)}-", dir=d)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    _fsync_dir(d)


def _encode_tensors(flat: dict[str, np.ndarray]) -> tuple[bytes, dict]:
    stored, info = {}, {}
    for name, arr in flat.items():
        dtype = str(arr.dtype)
        if dtype in _STORED_AS:
            arr = arr.view(_STORED_AS[dtype])
        stored[name] = np.ascontiguousarray(arr).reshape(arr.shape)  # (0-d arrays stay 0-d)
        info[name] = {"dtype": dtype, "shape": list(arr.shape)}
    return safetensors.numpy.save(stored) if stored else safetensors.numpy.save({}), info


def _decode_tensors(data: bytes, info: dict, fname: str) -> dict[str, np.ndarray]:
    try:
        raw = safetensors.numpy.load(data)
    except Exception as e:  # safetensors raises its own error types for corrupt headers/lengths
        raise CheckpointError(f"{fname}: unreadable safetensors file ({e})") from e
    missing = sorted(set(info) - set(raw))
    if missing:
        raise CheckpointError(f"{fname}: tensor(s) {missing[:5]} missing")
    extra = sorted(set(raw) - set(info))
    if extra:
        raise CheckpointError(f"{fname}: tensor(s) {extra[:5]} not listed in {META_FILE}")
    out = {}
    for name, spec in info.items():
        arr = raw[name]
        if spec["dtype"] in _STORED_AS:
            import ml_dtypes  # ships with jax

            arr = arr.view(getattr(ml_dtypes, spec["dtype"]))
        elif str(arr.dtype) != spec["dtype"]:
            raise CheckpointError(f"{fname}: tensor {name!r} has dtype {arr.dtype}, meta says {spec['dtype']}")
        if list(arr.shape) != list(spec["shape"]):
            raise CheckpointError(f"{fname}: tensor {name!r} has shape {list(arr.shape)}, meta says {spec['shape']}")
        out[name] = arr
    return out


def _json_safe(x):
    """Metrics/extra values -> JSON (arrays and numpy scalars become lists / Python numbers)."""
    if isinstance(x, dict):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, (jax.Array, np.ndarray, np.generic)):
        return np.asarray(jax.device_get(x)).tolist()
    return x


# --------------------------------------------------------------------------------------------------------------------
# Public API
# --------------------------------------------------------------------------------------------------------------------
def save(ckpt_dir: str, step: int, params, cfg, *, opt_state=None, extra: dict | None = None,
         metrics: dict | None = None) -> str:
    """Write ckpt_dir/step_XXXXXX atomically, then point ``latest`` at it. Returns the step directory.

    params: nested dict/list of arrays; cfg: frozen dataclass; opt_state: any pytree (reload with a template);
    extra / metrics: JSON-serialisable dicts (arrays are converted) stored in meta.json.
    """
    os.makedirs(ckpt_dir, exist_ok=True)
    name = step_dirname(step)
    final = os.path.join(ckpt_dir, name)
    tmp = tempfile.mkdtemp(prefix=f".tmp-{name}-", dir=ckpt_dir)
    try:
        flat, structure = flatten_params(params)
        pdata, pinfo = _encode_tensors(flat)
        files = {PARAMS_FILE: pdata}
        meta = {
            "format_version": FORMAT_VERSION,
            "step": int(step),
            "config": config_to_json(cfg),
            "params_structure": structure,
            "tensors": {PARAMS_FILE: pinfo},
            "metrics": _json_safe(metrics or {}),
            "extra": _json_safe(extra or {}),
        }
        if opt_state is not None:
            odata, oinfo = _encode_tensors(flatten_by_path(opt_state))
            files[OPT_FILE] = odata
            meta["tensors"][OPT_FILE] = oinfo
        meta["files"] = {f: {"bytes": len(b), "sha256": hashlib.sha256(b).hexdigest()} for f, b in files.items()}
        for fname, data in files.items():
            _write_file(os.path.join(tmp, fname), data)
        meta["meta_sha256"] = _meta_digest(meta)
        _write_file(os.path.join(tmp, META_FILE), json.dumps(meta, indent=1, sort_keys=True).encode())
        _fsync_dir(tmp)
        if os.path.exists(final):  # re-saving a step: move the old one aside, then swap
            trash = tempfile.mkdtemp(prefix=f".tmp-old-{name}-", dir=ckpt_dir)
            os.rename(final, os.path.join(trash, name))
            os.rename(tmp, final)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.rename(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    _fsync_dir(ckpt_dir)
    atomic_write(os.path.join(ckpt_dir, LATEST), (name + "\n").encode())
    return final


def list_steps(ckpt_dir: str) -> list[int]:
    """Steps with a complete directory (meta.json present), ascending. Temp entries are ignored."""
    if not os.path.isdir(ckpt_dir):
        return []
    steps = []
    for entry in os.listdir(ckpt_dir):
        m = _STEP_RE.match(entry)
        if m and os.path.isfile(os.path.join(ckpt_dir, entry, META_FILE)):
            steps.append(int(m.group(1)))
    return sorted(steps)


def latest_step(ckpt_dir: str) -> int | None:
    """The step ``latest`` points to; if there is no pointer, the highest complete step; None if there is none."""
    ptr = os.path.join(ckpt_dir, LATEST)
    if os.path.isfile(ptr):
        with open(ptr, "rb") as f:
            raw = f.read()
        try:
            text = raw.decode("ascii").strip()
        except UnicodeDecodeError:
            raise CheckpointError(f"{ptr}: malformed pointer {raw[:40]!r}") from None
        m = _STEP_RE.match(text)
        if not m:
            raise CheckpointError(f"{ptr}: malformed pointer {text!r}")
        return int(m.group(1))
    steps = list_steps(ckpt_dir)
    return steps[-1] if steps else None


def _resolve(ckpt_dir: str, step: int | None) -> str:
    if step is None:
        step = latest_step(ckpt_dir)
        if step is None:
            raise CheckpointError(f"no checkpoint in {ckpt_dir}")
    d = os.path.join(ckpt_dir, step_dirname(step))
    if not os.path.isdir(d):
        raise CheckpointError(f"checkpoint directory {d} does not exist")
    return d


def read_meta(ckpt_dir: str, step: int | None = None) -> dict:
    d = _resolve(ckpt_dir, step)
    path = os.path.join(d, META_FILE)
    try:
        with open(path, "rb") as f:
            meta = json.loads(f.read())
    except FileNotFoundError as e:
        raise CheckpointError(f"{path} missing") from e
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{path}: unreadable JSON ({e})") from e
    if not isinstance(meta, dict) or meta.get("format_version") not in READABLE_VERSIONS:
        got = meta.get("format_version") if isinstance(meta, dict) else type(meta).__name__
        raise CheckpointError(f"{path}: format_version {got!r}, expected one of {READABLE_VERSIONS}")
    if meta["format_version"] >= 2 and meta.get("meta_sha256") != _meta_digest(meta):
        raise CheckpointError(f"{path}: field 'meta_sha256' does not match the file's content (corrupt or edited)")
    for key in ("step", "config", "params_structure", "tensors", "files"):
        if key not in meta:
            raise CheckpointError(f"{path}: field {key!r} missing")
    meta["_dir"] = d
    return meta


def _meta_digest(meta: dict) -> str:
    """SHA-256 of the canonical JSON of meta without its own checksum (and without the reader's '_dir')."""
    body = {k: v for k, v in meta.items() if k not in ("meta_sha256", "_dir")}
    return hashlib.sha256(json.dumps(body, indent=1, sort_keys=True).encode()).hexdigest()


def _read_checked(meta: dict, fname: str) -> bytes:
    path = os.path.join(meta["_dir"], fname)
    if fname not in meta["files"]:
        raise CheckpointError(f"{path}: not part of this checkpoint")
    try:
        with open(path, "rb") as f:
            data = f.read()
    except FileNotFoundError as e:
        raise CheckpointError(f"{path} missing") from e
    spec = meta["files"][fname]
    if len(data) != spec["bytes"]:
        raise CheckpointError(f"{path}: {len(data)} bytes, expected {spec['bytes']} (truncated or altered)")
    if hashlib.sha256(data).hexdigest() != spec["sha256"]:
        raise CheckpointError(f"{path}: sha256 mismatch (corrupt)")
    return data


def _guard(fn):
    """Malformed metadata (a version-1 meta.json with a renamed or retyped field) -> CheckpointError, not KeyError."""
    import functools

    @functools.wraps(fn)
    def wrapped(ckpt_dir, *args, **kwargs):
        try:
            return fn(ckpt_dir, *args, **kwargs)
        except CheckpointError:
            raise
        except (KeyError, TypeError, IndexError, AttributeError, ValueError) as e:
            raise CheckpointError(f"{ckpt_dir}: malformed checkpoint metadata ({type(e).__name__}: {e})") from e

    return wrapped


@_guard
def verify_files(ckpt_dir: str, step: int | None = None) -> dict:
    """Check the step's meta.json and that every file it lists has its recorded size and SHA-256, without a config
    or any decoding (a copied or unpacked checkpoint is complete and intact). Returns the meta; CheckpointError
    names the first file that is missing, truncated or corrupt."""
    meta = read_meta(ckpt_dir, step)
    for fname in meta["files"]:
        _read_checked(meta, fname)
    return meta


@_guard
def load(ckpt_dir: str, *, cfg_cls, expected_cfg=None, step: int | None = None, like=None):
    """Load params from ckpt_dir (``latest`` unless step is given) -> (params, cfg, meta).

    params come back as nested dicts/lists of numpy arrays. cfg_cls: the config dataclass; expected_cfg: if given,
    any differing field raises; like: if given (e.g. ``init(key, expected_cfg)``), the tree, shapes and dtypes must
    match it exactly.
    """
    meta = read_meta(ckpt_dir, step)
    cfg = config_from_json(meta["config"], cfg_cls)
    if expected_cfg is not None:
        diff = config_diff(cfg, expected_cfg)
        if diff:
            raise CheckpointError(f"config mismatch in {meta['_dir']}: " + "; ".join(diff))
    flat = _decode_tensors(_read_checked(meta, PARAMS_FILE), meta["tensors"][PARAMS_FILE], PARAMS_FILE)
    names = _structure_names(meta["params_structure"])
    missing = [n for n in names if n not in flat]
    if missing:
        raise CheckpointError(f"{PARAMS_FILE}: tensor(s) {missing[:5]} missing")
    extra = sorted(set(flat) - set(names))
    if extra:
        raise CheckpointError(f"{PARAMS_FILE}: tensor(s) {extra[:5]} not in the stored structure")
    if like is not None:
        params = _check_against(flat, like, PARAMS_FILE)
    else:
        params = unflatten_params(flat, meta["params_structure"])
    return params, cfg, meta


def _structure_names(structure, prefix: str = "") -> list[str]:
    if isinstance(structure, dict):
        return [n for k, v in structure.items() for n in _structure_names(v, f"{prefix}.{k}" if prefix else k)]
    if isinstance(structure, list):
        return [n for i, v in enumerate(structure) for n in _structure_names(v, f"{prefix}.{i}" if prefix else str(i))]
    return [prefix]


@_guard
def load_opt_state(ckpt_dir: str, like, *, step: int | None = None):
    """Load the optimizer state saved with ``save(..., opt_state=...)`` into the structure of ``like``."""
    meta = read_meta(ckpt_dir, step)
    if OPT_FILE not in meta["files"]:
        raise CheckpointError(f"{meta['_dir']}: no {OPT_FILE} in this checkpoint")
    flat = _decode_tensors(_read_checked(meta, OPT_FILE), meta["tensors"][OPT_FILE], OPT_FILE)
    return _check_against(flat, like, OPT_FILE)
