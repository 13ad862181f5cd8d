"""The dataset layer: generate demonstrations and play in MJX, store them as memory-mappable shards, load batches.

Generate (one jitted program for every task, split, source and noise level; see :func:`generate`)::

    python -m jvf.data generate --env drawer --episodes 2000 --out data/drawer-train \
        [--split train] [--source expert|play|mix] [--expert-noise nominal|noisy] [--batch 64] [--steps T] \
        [--image-size 64] [--seed 0] [--shard-episodes 256] [--log-fraction 0.05 --log-dir logs/] [--force]
    python -m jvf.data info DIR            # print the manifest summary (and verify checksums)
    python -m jvf.data bench DIR           # loader samples/s for every batch kind, as JSON

The program vmaps ``B`` episodes and ``lax.scan``s over ``T`` control steps; the policy of each episode (scripted
expert or play) is chosen by a traced per-episode flag, and frames are rendered inside the scan. The task and
split are data (``env.params``), so the program compiles once per (steps, image size, batch) and is cached.

Layout of a dataset directory (E = episodes in the shard, T = control steps, H = W = image size)::

    DIR/manifest.json
    DIR/shard_00000/images.npy         uint8   [E, T+1, H, W, 3]  frame of s_t (rendered by envs.render)
                    block_seg.npy      uint8   [E, T+1, H, W]     k + 1 where the frame shows block k, else 0
                                                                  (for colour augmentation; absent in datasets
                                                                  written before it existed)
                    states.npy         float32 [E, T+1, 7]        s_t (ee xyz, ee euler, gripper opening)
                    actions.npy        float32 [E, T, 7]          a_t, applied in s_t, leads to s_{t+1}
                    success.npy        bool    [E, T+1, 16]       env.success_all(s_t): EVERY scene instruction,
                                                                  in envs.tasks.ALL_SPECS order
                    done.npy           bool    [E, T+1]           state.done at s_t (success, divergence, time-out)
                    diverged.npy       bool    [E, T+1]           state.info["diverged"] at s_t
                    specs.npy          int32   [E, 3]             the episode's instruction spec (task, a, b); it is
                                                                  constant over the episode, so stored once
                    instruction.npy    int32   [E]                row of specs in ALL_SPECS
                    reset_keys.npy     uint32  [E, 2]             raw PRNG key given to env.reset (re-simulation)
                    block_colors.npy   int32   [E, 3]             scene colours (envs.splits.COLOR_NAMES indices)
                    bowl_colors.npy    int32   [E, 2]
                    is_expert.npy      bool    [E]                policy: scripted expert (True) or play (False)
                    episode_success.npy bool   [E]                state.info["success"] at the end
                    valid_steps.npy    int32   [E]                transitions before the first divergence (= T
                                                                  when the episode never diverged)
                    first_success.npy  int32   [E]                first t with success of the episode's own
                                                                  instruction (within valid steps), -1 if none
                    episode_index.npy  int64   [E]                global episode index (shard * shard_episodes + e)
                    texts.json                                    {"phrasing": [E][16], "scene_instructions":
                                                                  [E][16] texts, "instruction": [E] texts}

Texts are rendered by ``envs.language.render_text`` from the spec and the scene colours, with a phrasing sampled
per (episode, instruction) from a numpy Generator seeded by (seed, shard, episode); the episode's own text is
``scene_instructions[e][instruction[e]]``, so matched and mismatched instructions are phrased alike. Under
``--split heldout_paraphrase`` the phrasings come from the held-out paraphrases (on train scenes).

Divergence: an episode whose physics diverged is kept but flagged (``diverged``); the env rolls back to the last
finite state, so every number stays finite, and the loaders use only steps ``t <= valid_steps``.

Crash safety and resumption: a shard is written into ``DIR/.tmp-shard_XXXXX-<pid>``, every file fsynced, the
directory renamed into place, and THEN the manifest is rewritten atomically (temp file + ``os.replace``). A killed
run leaves every listed shard complete; re-running the same command removes temp dirs and unlisted shard dirs,
skips listed shards and regenerates the rest. Shard ``i`` uses ``fold_in(PRNGKey(seed), i)`` and episode ``e`` of
it ``fold_in(shard_key, e)``, so a resumed run writes bit-identical shards (for the same batch size and device).
An existing dataset with a different config is refused (:class:`DataError`) unless ``force=True``.

Loading (:class:`Dataset`, memory-mapped, ``allow_pickle=False``; checksums verified on open unless
``verify=False``). All samplers take a ``numpy.random.Generator`` and are deterministic given it:

- :meth:`Dataset.windows` -> ``{"frames" [B, L+1, H, W, 3] uint8, "s" [B, L+1, 7], "a" [B, L, 7]}``: L consecutive
  transitions inside ONE episode's valid steps (never across episodes or past a divergence);
- :meth:`Dataset.chunks` -> ``{"frames" [B, H, W, 3], "s" [B, 7], "u" [B, K, 7], "mask" [B, K]}``: the action chunk
  a_t..a_{t+K-1} that followed the frame. Pad policy ``pad="none"`` (default) samples only chunks that fit inside
  the episode's valid steps; ``pad="hold"`` also samples chunks running past the end and pads them with zero
  actions (zero deltas = hold the pose and gripper target), marked ``mask=False``;
- :meth:`Dataset.value_states` -> ``{"frames" [B, H, W, 3], "s" [B, 7], "spec" [B, 3], "y" [B] float32, "text"
  list[str]}``: a state and one of ALL 16 scene instructions (mismatched ones are real negatives, labelled by
  ``success``); ``positive_fraction`` draws that share from the positive (state, instruction) pairs;
- :meth:`Dataset.value_pairs` -> ``{"frames_earlier", "frames_later" [B, H, W, 3], "spec" [B, 3], "text", ...}``:
  two steps t_earlier < t_later <= first_success of a successful episode, under its own instruction.

:func:`bench_loader` times the samplers and returns samples/s.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import hashlib
import json
import os
import shutil
import sys
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from jvf import logs

__all__ = [
    "FORMAT",
    "DataError",
    "Dataset",
    "GenerateConfig",
    "bench_loader",
    "generate",
    "main",
]

FORMAT = "jvf.data/1"
MANIFEST = "manifest.json"
TEXTS = "texts.json"
TMP_PREFIX = ".tmp-"
SOURCES = {"expert": 0, "play": 1, "mix": 2}
NOISE = ("nominal", "noisy")
MIX_EXPERT_PROB = 0.5
STATE_DIM = 7
ACTION_DIM = 7
NUM_INSTRUCTIONS = 16
OBJECT_DIM = 10

# name -> (dtype, shape after the episode axis; "T1" = T + 1 steps, "T" = T steps, "H"/"W" = image size)
FIELDS: dict[str, tuple[str, tuple]] = {
    "images": ("uint8", ("T1", "H", "W", 3)),
    "block_seg": ("uint8", ("T1", "H", "W")),  # envs.render.Renderer.render_with_blocks' block mask
    "states": ("float32", ("T1", STATE_DIM)),
    "actions": ("float32", ("T", ACTION_DIM)),
    "success": ("bool", ("T1", NUM_INSTRUCTIONS)),
    "done": ("bool", ("T1",)),
    "diverged": ("bool", ("T1",)),
    "objects": ("float32", ("T1", OBJECT_DIM)),  # block xyz x3, drawer opening (m): probe targets, not model inputs
    "specs": ("int32", (3,)),
    "instruction": ("int32", ()),
    "reset_keys": ("uint32", (2,)),
    "block_colors": ("int32", (3,)),
    "bowl_colors": ("int32", (2,)),
    "is_expert": ("bool", ()),
    "episode_success": ("bool", ()),
    "valid_steps": ("int32", ()),
    "first_success": ("int32", ()),
    "episode_index": ("int64", ()),
}


# Fields a dataset may lack because it was written before they existed; readers treat them as absent.
OPTIONAL_FIELDS = ("block_seg",)


class DataError(ValueError):
    """A dataset cannot be generated, written or read as asked; the message names the field and what to do."""


# ----------------------------------------------------------------------------------------------------------------
# Config
# ----------------------------------------------------------------------------------------------------------------


def splits() -> tuple[str, ...]:
    """The split names a dataset may have: the scene splits of envs.splits, then the held-out paraphrases."""
    import envs

    return (*envs.SCENE_SPLITS, "heldout_paraphrase")


@dataclasses.dataclass(frozen=True)
class GenerateConfig:
    """What determines a dataset's content. Two runs with equal configs write bit-identical shards."""

    env: str = "drawer"
    episodes: int = 256
    split: str = "train"
    source: str = "expert"  # expert | play | mix (each episode expert with probability 0.5)
    expert_noise: str = "nominal"  # nominal | noisy (envs.experts.NOMINAL / NOISY)
    batch: int = 64  # episodes per call of the jitted program
    steps: int | None = None  # control steps T per episode; None = envs.core.EPISODE_STEPS[env]
    image_size: int = 64
    seed: int = 0
    shard_episodes: int = 256
    camera: str = "front"

    def __post_init__(self):
        import envs  # light: the package imports mujoco, not the JAX programs

        if self.env not in envs.ENV_NAMES:
            raise DataError(f"env={self.env!r} is unknown; known envs: {', '.join(envs.ENV_NAMES)}")
        if self.split not in splits():
            raise DataError(f"split={self.split!r} is unknown; known splits: {', '.join(splits())}")
        if self.source not in SOURCES:
            raise DataError(f"source={self.source!r} is unknown; choose one of {', '.join(SOURCES)}")
        if self.expert_noise not in NOISE:
            raise DataError(f"expert_noise={self.expert_noise!r} is unknown; choose one of {', '.join(NOISE)}")
        for name in ("episodes", "batch", "shard_episodes"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise DataError(f"{name} must be a positive int, got {v!r}")
        if self.steps is not None and (not isinstance(self.steps, int) or isinstance(self.steps, bool)
                                       or self.steps < 1):
            raise DataError(f"steps must be a positive int or None, got {self.steps!r}")
        if not isinstance(self.image_size, int) or not 8 <= self.image_size <= 224:
            raise DataError(f"image_size must be an int in [8, 224], got {self.image_size!r}")
        from envs import scene

        if self.camera not in scene.CAMERAS:
            raise DataError(f"camera={self.camera!r} is unknown; cameras: {', '.join(scene.CAMERAS)}")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or not 0 <= self.seed < 2**32:
            raise DataError(f"seed must be an int in [0, 2**32), got {self.seed!r}")

    @property
    def num_steps(self) -> int:
        from envs.core import EPISODE_STEPS

        return int(self.steps if self.steps is not None else EPISODE_STEPS[self.env])

    @property
    def num_shards(self) -> int:
        return -(-self.episodes // self.shard_episodes)

    def shard_size(self, i: int) -> int:
        return min(self.shard_episodes, self.episodes - i * self.shard_episodes)

    @property
    def language_split(self) -> str:
        return "heldout_paraphrase" if self.split == "heldout_paraphrase" else "train"

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["steps"] = self.num_steps
        return d


# ----------------------------------------------------------------------------------------------------------------
# Small helpers: fsync'd writes, checksums
# ----------------------------------------------------------------------------------------------------------------


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_npy(path: Path, arr: np.ndarray) -> None:
    with open(path, "wb") as f:
        np.lib.format.write_array(f, np.ascontiguousarray(arr), allow_pickle=False)
        f.flush()
        os.fsync(f.fileno())


def _write_json(path: Path, payload: Any) -> None:
    with open(path, "w") as f:
        json.dump(payload, f, indent=1)
        f.flush()
        os.fsync(f.fileno())


def _sha256(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def _shard_name(i: int) -> str:
    return f"shard_{i:05d}"


def _write_manifest(root: Path, manifest: dict) -> None:
    """Atomically replace DIR/manifest.json (temp file, fsync, os.replace, fsync the directory)."""
    manifest = dict(manifest, updated_utc=_now())
    tmp = root / f"{TMP_PREFIX}{MANIFEST}.{os.getpid()}"
    _write_json(tmp, manifest)
    os.replace(tmp, root / MANIFEST)
    _fsync_dir(root)


def _read_manifest(root: Path) -> dict:
    path = root / MANIFEST
    try:
        with open(path) as f:
            manifest = json.load(f)
    except FileNotFoundError:
        raise DataError(f"{str(path)!r} does not exist: {str(root)!r} is not a jvf dataset "
                        f"(generate one with `python -m jvf.data generate`)") from None
    except (OSError, json.JSONDecodeError) as e:
        raise DataError(f"manifest {str(path)!r} is unreadable: {e}") from None
    fmt = manifest.get("format") if isinstance(manifest, dict) else None
    if fmt != FORMAT:
        raise DataError(f"manifest {str(path)!r} has format {fmt!r}, expected {FORMAT!r}")
    return manifest


def _episode_meta(arrays: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Derived per-episode fields from the per-step arrays: valid_steps [E], first_success [E], instruction [E]."""
    from envs.tasks import spec_rows

    diverged = np.asarray(arrays["diverged"], bool)  # [E, T+1]
    E, T1 = diverged.shape
    T = T1 - 1
    # Transition t -> t+1 is valid iff s_{t+1} did not diverge; valid_steps = number of leading valid transitions.
    bad = diverged[:, 1:]
    valid = np.where(bad.any(1), bad.argmax(1), T).astype(np.int32)
    instruction = spec_rows(np.asarray(arrays["specs"], np.int32))  # [E]
    if (instruction < 0).any():
        raise DataError(f"specs: episode(s) {np.nonzero(instruction < 0)[0].tolist()} hold a spec not in ALL_SPECS")
    own = np.asarray(arrays["success"], bool)[np.arange(E), :, instruction]  # [E, T+1]
    own = own & (np.arange(T1)[None] <= valid[:, None])
    first = np.where(own.any(1), own.argmax(1), -1).astype(np.int32)
    return {"valid_steps": valid, "first_success": first, "instruction": instruction}


def _texts(cfg: GenerateConfig, shard: int, specs: np.ndarray, block_colors: np.ndarray,
           bowl_colors: np.ndarray, instruction: np.ndarray) -> dict:
    """Per-shard texts: every scene instruction of every episode, phrased by a Generator of (seed, shard, e)."""
    from envs import language
    from envs.tasks import ALL_SPECS, TASK_NAMES

    phrasing, scene_texts = [], []
    for e in range(len(specs)):
        rng = np.random.default_rng([cfg.seed, shard, e])
        ph_e, tx_e = [], []
        for spec in ALL_SPECS:
            task = TASK_NAMES[int(spec[0])]
            a_col = int(block_colors[e, spec[1]])
            b_col = int(bowl_colors[e, spec[2]] if task == "place" else block_colors[e, spec[2]])
            ph = language.sample_phrasing(rng, task, cfg.language_split)
            ph_e.append(ph)
            tx_e.append(language.render_text(task, a_col, b_col, phrasing=ph, split=cfg.language_split))
        phrasing.append(ph_e)
        scene_texts.append(tx_e)
    return {"phrasing": phrasing, "scene_instructions": scene_texts,
            "instruction": [scene_texts[e][int(instruction[e])] for e in range(len(specs))]}


def _check_shard_arrays(arrays: Mapping[str, np.ndarray], T: int, hw: int, where: str, *,
                        finite: bool = True, allow_optional_missing: bool = False) -> int:
    """Dtypes and shapes of every field (and, with ``finite``, no NaN/inf in float fields). -> episodes E.
    ``allow_optional_missing``: a field of OPTIONAL_FIELDS may be absent (reading older datasets)."""
    E = None
    dims = {"T1": T + 1, "T": T, "H": hw, "W": hw}
    for name, (dtype, shape) in FIELDS.items():
        if name not in arrays:
            if allow_optional_missing and name in OPTIONAL_FIELDS:
                continue
            raise DataError(f"{where}: field {name!r} is missing")
        arr = arrays[name]
        want = tuple(dims.get(d, d) for d in shape)
        E = arr.shape[0] if E is None else E
        if str(arr.dtype) != dtype or tuple(arr.shape) != (E, *want):
            raise DataError(f"{where}: field {name!r} has dtype {arr.dtype} shape {tuple(arr.shape)}, expected "
                            f"{dtype} {(E, *want)}")
        if finite and arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
            raise DataError(f"{where}: field {name!r} holds non-finite values")
    return int(E)


def _commit_shard(root: Path, index: int, arrays: Mapping[str, np.ndarray], texts: dict) -> dict:
    """Write one shard into a temp dir, fsync, rename into place. -> its manifest entry (checksums, counts)."""
    name = _shard_name(index)
    tmp = root / f"{TMP_PREFIX}{name}-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    sha = {}
    for field in FIELDS:
        _write_npy(tmp / f"{field}.npy", arrays[field])
        sha[f"{field}.npy"] = _sha256(tmp / f"{field}.npy")
    _write_json(tmp / TEXTS, texts)
    sha[TEXTS] = _sha256(tmp / TEXTS)
    _fsync_dir(tmp)
    final = root / name
    if final.exists():  # an unlisted leftover: it is regenerated, never trusted
        shutil.rmtree(final)
    os.rename(tmp, final)
    _fsync_dir(root)
    E = int(arrays["states"].shape[0])
    T = int(arrays["actions"].shape[1])
    return {
        "name": name, "index": index, "episodes": E, "first_episode": int(arrays["episode_index"][0]),
        "frames": E * (T + 1), "successes": int(arrays["episode_success"].sum()),
        "expert_episodes": int(arrays["is_expert"].sum()), "diverged_episodes": int(arrays["diverged"].any(1).sum()),
        "sha256": sha,
    }


def _counts(manifest: dict) -> dict:
    shards = manifest["shards"]
    cfg = manifest["config"]
    n_total = -(-cfg["episodes"] // cfg["shard_episodes"])
    return {
        "episodes": sum(s["episodes"] for s in shards), "episodes_total": cfg["episodes"],
        "frames": sum(s["frames"] for s in shards), "transitions": sum(s["episodes"] for s in shards) * cfg["steps"],
        "shards": len(shards), "shards_total": n_total, "complete": len(shards) == n_total,
        "successes": sum(s["successes"] for s in shards),
        "expert_episodes": sum(s["expert_episodes"] for s in shards),
        "diverged_episodes": sum(s["diverged_episodes"] for s in shards),
    }


# ----------------------------------------------------------------------------------------------------------------
# The generation program (pure JAX; compiled once per (core, steps, render config, batch))
# ----------------------------------------------------------------------------------------------------------------

_PROGRAMS: dict = {}


def _program(env, steps: int, image_size: int, camera: str):
    """-> jitted ``fn(params, shard_key [2] u32, index [B] i32, source i32, waypoint_noise f32, action_noise f32)``
    returning a dict of per-episode arrays with a leading B axis (see the module docstring for the fields)."""
    cache_key = (env.core, int(steps), int(image_size), camera)
    if cache_key in _PROGRAMS:
        return _PROGRAMS[cache_key]
    import jax
    import jax.numpy as jnp

    from envs import experts, tasks
    from envs.render import Renderer, RenderConfig

    core = env.core
    renderer = Renderer(env, RenderConfig(image_size, image_size, camera))

    def record(s):
        image, block_seg = renderer.render_with_blocks(s)  # [H, W, 3] u8, [H, W] u8
        return {
            "images": image,
            "block_seg": block_seg,
            "states": s.obs,  # [7]
            "success": tasks.success_all(core.object_state(s.pipeline_state)),  # [16]
            "done": s.done > 0.5,
            "diverged": s.info["diverged"],
            "objects": _objects(core.object_state(s.pipeline_state)),  # [10]
        }

    def _objects(o):
        return jnp.concatenate([o.block_pos.reshape(-1), o.drawer.reshape(1)]).astype(jnp.float32)

    def episode(params, shard_key, index, source, waypoint_noise, action_noise):
        ep_key = jax.random.fold_in(shard_key, index)
        k_reset, k_source, k_expert, k_play, k_steps = jax.random.split(ep_key, 5)
        coin = jax.random.bernoulli(k_source, MIX_EXPERT_PROB)
        is_expert = jnp.where(source == SOURCES["expert"], True, jnp.where(source == SOURCES["play"], False, coin))
        cfg = experts.ExpertConfig(waypoint_noise=waypoint_noise, action_noise=action_noise)
        s0 = core.reset(params, k_reset)
        pe0 = experts.expert_init(k_expert, cfg)
        pp0 = experts.play_init(k_play)

        def body(carry, k_step):
            s, pe, pp = carry
            k_exp_act, k_play_act = jax.random.split(k_step)
            a_exp, pe = experts.expert_act(env, s, pe, k_exp_act, cfg)
            a_play, pp = experts.play_act(env, s, pp, k_play_act)
            a = jnp.where(is_expert, a_exp, a_play)  # [7]
            s = core.step(s, a)
            return (s, pe, pp), dict(record(s), actions=a)

        (s_T, _, _), traj = jax.lax.scan(body, (s0, pe0, pp0), jax.random.split(k_steps, steps))
        first = record(s0)
        out = {k: jnp.concatenate([first[k][None], traj[k]], 0) for k in first}  # [T+1, ...]
        out["actions"] = traj["actions"]  # [T, 7]
        out.update(
            reset_keys=k_reset.astype(jnp.uint32), is_expert=is_expert, specs=s0.info["spec"].astype(jnp.int32),
            block_colors=s0.info["scene"]["block_color"].astype(jnp.int32),
            bowl_colors=s0.info["scene"]["bowl_color"].astype(jnp.int32), episode_success=s_T.info["success"])
        return out

    fn = jax.jit(jax.vmap(episode, in_axes=(None, None, 0, None, None, None)))
    _PROGRAMS[cache_key] = fn
    return fn


def await_ready(tree, what: str, **kw):
    """``jvf.await_ready`` for a generation batch: a stall (jaxlib 0.10.2's batched-LAPACK deadlock on a CPU) raises
    DataError naming --batch 1 instead of hanging forever. -> tree."""
    import jvf

    try:
        return jvf.await_ready(tree, what, hint="Completed shards are kept. A batch of one episode does not hang: "
                               "rerun with --batch 1 into a new --out, or with --force to replace this dataset.", **kw)
    except jvf.StalledError as e:
        raise DataError(str(e)) from None


def _simulate_shard(env, cfg: GenerateConfig, shard: int, on_batch=None) -> dict[str, np.ndarray]:
    """Run the episodes of shard ``shard`` in batches of ``cfg.batch`` -> numpy arrays (all FIELDS)."""
    import jax
    import jax.numpy as jnp

    from envs import experts

    fn = _program(env, cfg.num_steps, cfg.image_size, cfg.camera)
    E, B = cfg.shard_size(shard), cfg.batch
    seed_key = jax.random.PRNGKey(cfg.seed)
    shard_key = jax.random.fold_in(seed_key, shard)
    noise = experts.NOMINAL if cfg.expert_noise == "nominal" else experts.NOISY
    parts, pending = [], None

    def collect(item):
        out, n = item
        out = jax.device_get(await_ready(out, f"shard {shard}, a batch of {B} episodes"))
        parts.append({k: np.asarray(v)[:n] for k, v in out.items()})
        if on_batch is not None:
            on_batch(n)

    for start in range(0, E, B):
        idx = np.arange(start, start + B, dtype=np.int32)  # the last batch is padded; its extra rows are dropped
        out = fn(env.params, shard_key, jnp.asarray(idx), jnp.int32(SOURCES[cfg.source]),
                 jnp.float32(noise.waypoint_noise), jnp.float32(noise.action_noise))  # dispatched asynchronously
        if pending is not None:  # copy the previous batch to the host while this one runs
            collect(pending)
        pending = (out, min(B, E - start))
    collect(pending)
    arrays = {k: np.concatenate([p[k] for p in parts], 0) for k in parts[0]}
    arrays["done"] = arrays["done"].astype(bool)
    arrays["episode_index"] = (shard * cfg.shard_episodes + np.arange(E)).astype(np.int64)
    arrays.update(_episode_meta(arrays))
    return arrays


def _log_episodes(cfg: GenerateConfig, arrays: Mapping[str, np.ndarray], texts: dict, log_dir: Path,
                  fraction: float, dataset_dir: Path) -> int:
    """MCAP logs (one file per episode, jvf.logs) of the deterministic sample of this shard's episodes."""
    from envs.splits import COLOR_NAMES
    from envs.tasks import ALL_SPECS, TASK_NAMES

    n = 0
    for e, g in enumerate(arrays["episode_index"]):
        if not logs.sampled_for_logging(int(g), fraction, cfg.seed):
            continue
        spec = arrays["specs"][e]
        task = TASK_NAMES[int(spec[0])]
        bcol, wcol = arrays["block_colors"][e], arrays["bowl_colors"][e]
        b_col = wcol[spec[2]] if task == "place" else bcol[spec[2]]
        info = {"env": cfg.env, "split": cfg.split, "reset_key": logs.key_to_list(arrays["reset_keys"][e]),
                "dt": logs.DEFAULT_DT, "image_size": [cfg.image_size, cfg.image_size], "camera": cfg.camera,
                "source": "data", "policy": "expert" if bool(arrays["is_expert"][e]) else "play", "expert_noise": cfg.expert_noise,
                "episode_index": int(g), "dataset": str(dataset_dir), "seed": cfg.seed}
        path = logs.episode_path(log_dir, source="data", env=cfg.env, split=cfg.split, index=int(g))
        scene_texts = texts["scene_instructions"][e]
        with logs.EpisodeLogWriter(path, info=info, force=True) as w:  # a regenerated shard owns its episodes
            w.write_instruction({"task": task, "spec": [int(x) for x in spec],
                                 "a_color": COLOR_NAMES[int(bcol[spec[1]])], "b_color": COLOR_NAMES[int(b_col)]},
                                texts["instruction"][e])
            T = arrays["actions"].shape[1]
            own = int(arrays["instruction"][e])
            for t in range(T + 1):
                labels = [{"text": scene_texts[j], "success": bool(arrays["success"][e, t, j]),
                           "spec": {"task": TASK_NAMES[int(ALL_SPECS[j][0])], "a": int(ALL_SPECS[j][1]),
                                    "b": int(ALL_SPECS[j][2])}} for j in range(NUM_INSTRUCTIONS)]
                w.write_step(t, state=arrays["states"][e, t], action=arrays["actions"][e, t] if t < T else None,
                             image=arrays["images"][e, t], diverged=bool(arrays["diverged"][e, t]),
                             success={"success": bool(arrays["success"][e, t, own]), "labels": labels})
        n += 1
    return n


# ----------------------------------------------------------------------------------------------------------------
# generate
# ----------------------------------------------------------------------------------------------------------------


def _config_diff(old: Mapping[str, Any], new: Mapping[str, Any]) -> list[str]:
    keys = sorted(set(old) | set(new))
    return [f"{k}: existing {old.get(k)!r} vs requested {new.get(k)!r}" for k in keys if old.get(k) != new.get(k)]


def _clear_dataset(root: Path) -> None:
    """Remove what a jvf dataset consists of (manifest, shards, temp files); leave anything else alone."""
    for p in root.iterdir():
        if p.name == MANIFEST or p.name.startswith("shard_") or p.name.startswith(TMP_PREFIX):
            shutil.rmtree(p) if p.is_dir() else p.unlink()


def generate(cfg: GenerateConfig, out: str | os.PathLike, *, force: bool = False, progress: bool = True,
             log_fraction: float = 0.0, log_dir: str | os.PathLike | None = None,
             command: list[str] | None = None) -> dict:
    """Generate (or resume) the dataset ``cfg`` in directory ``out``. -> the final manifest (dict).

    The CLI calls exactly this. ``log_fraction`` of the episodes (a deterministic sample, ``jvf.logs.
    sampled_for_logging``) is also written as MCAP files under ``log_dir``, one per episode.
    """
    if not isinstance(cfg, GenerateConfig):
        raise DataError(f"cfg must be a GenerateConfig, got {type(cfg).__name__}")
    if not 0.0 <= float(log_fraction) <= 1.0:
        raise DataError(f"log_fraction must be in [0, 1], got {log_fraction}")
    if log_fraction > 0 and log_dir is None:
        raise DataError("log_dir is required when log_fraction > 0")
    root = Path(out)
    if root.exists() and not root.is_dir():
        raise DataError(f"out={str(root)!r} exists and is not a directory")
    root.mkdir(parents=True, exist_ok=True)
    cfg_json = cfg.to_json()
    manifest = None
    if (root / MANIFEST).exists():
        try:
            old = _read_manifest(root)
        except DataError:
            if not force:
                raise
            old = {"config": {}}
        diff = _config_diff(old.get("config", {}), cfg_json)
        if diff and not force:
            raise DataError(f"{str(root)!r} holds a dataset with a different config ({'; '.join(diff)}); use a new "
                            f"--out directory, re-run with the same options to resume, or pass --force to replace it")
        if diff:
            _clear_dataset(root)
        else:
            manifest = old
    elif force:
        _clear_dataset(root)
    # Leftovers of a killed run: temp dirs/files, shard dirs that never made it into the manifest, listed shards
    # whose directory was removed.
    listed = {s["name"]: s for s in (manifest or {}).get("shards", [])
              if all((root / s["name"] / f).is_file() for f in s["sha256"])}
    for p in list(root.iterdir()):
        if p.name.startswith(TMP_PREFIX) or (p.name.startswith("shard_") and p.name not in listed):
            shutil.rmtree(p) if p.is_dir() else p.unlink()
    import jax

    import envs

    dev = jax.devices()[0]
    manifest = {
        "format": FORMAT, "config": cfg_json,
        "env_config": {"task": cfg.env, "split": cfg.split, "language_split": cfg.language_split,
                       "episode_steps": cfg.num_steps, "control_dt": envs.CONTROL_DT,
                       "image_size": [cfg.image_size, cfg.image_size], "camera": cfg.camera,
                       "instructions": envs.ALL_SPECS.tolist()},
        "fields": {k: {"dtype": d, "shape": ["E", *shp]} for k, (d, shp) in FIELDS.items()},
        "fields_note": "E = episodes of the shard, T1 = steps + 1 (states s_0..s_T), T = steps (actions), H = W = "
                       "image size; success[..., j] is instruction env_config.instructions[j]",
        "seed": cfg.seed, "split": cfg.split,
        "git_revision": logs.git_revision(), "command": command if command is not None else [sys.executable, *sys.argv],
        "created_utc": (manifest or {}).get("created_utc", _now()),
        "generator": {"jax": jax.__version__, "backend": jax.default_backend(),
                      "device": getattr(dev, "device_kind", str(dev))},
        "shards": sorted(listed.values(), key=lambda s: s["index"]),
    }
    manifest["counts"] = _counts(manifest)
    _write_manifest(root, manifest)

    env = envs.make(cfg.env, split=cfg.split, episode_steps=cfg.num_steps)
    todo = [i for i in range(cfg.num_shards) if _shard_name(i) not in listed]
    done_eps = manifest["counts"]["episodes"]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.episodes, initial=done_eps, unit="ep", desc=f"jvf.data {cfg.env}/{cfg.split}",
                   dynamic_ncols=True)
    t0, made = time.time(), 0

    def on_batch(n):
        nonlocal made
        made += n
        if bar is not None:
            dt = max(time.time() - t0, 1e-9)
            bar.update(n)
            bar.set_postfix(ep_s=f"{made / dt:.2f}", frames_s=f"{made * (cfg.num_steps + 1) / dt:.1f}")

    if todo:
        print(f"[jvf] data: compiling the generation program (batch {cfg.batch}, {cfg.num_steps} steps, "
              f"{cfg.image_size} px; minutes on a CPU unless the persistent compilation cache has it) and writing "
              f"{len(todo)} shard(s)",
              file=sys.stderr, flush=True)
    try:
        for i in todo:
            arrays = _simulate_shard(env, cfg, i, on_batch)
            _check_shard_arrays(arrays, cfg.num_steps, cfg.image_size, f"generated shard {i}")
            texts = _texts(cfg, i, arrays["specs"], arrays["block_colors"], arrays["bowl_colors"],
                           arrays["instruction"])
            if log_fraction > 0:
                _log_episodes(cfg, arrays, texts, Path(log_dir), float(log_fraction), root)
            entry = dict(_commit_shard(root, i, arrays, texts), git_revision=manifest["git_revision"],
                         written_utc=_now())
            manifest["shards"] = sorted([*manifest["shards"], entry], key=lambda s: s["index"])
            manifest["counts"] = _counts(manifest)
            _write_manifest(root, manifest)
    finally:
        if bar is not None:
            bar.close()
    return manifest


# ----------------------------------------------------------------------------------------------------------------
# Loading
# ----------------------------------------------------------------------------------------------------------------


class Dataset:
    """A generated dataset, memory-mapped (``np.load(mmap_mode="r", allow_pickle=False)``).

    ``Dataset(dir, verify=True)`` checks every listed shard's SHA-256 checksums, dtypes and shapes on open and raises
    :class:`DataError` naming the shard and file on any mismatch. Samplers take a ``numpy.random.Generator``.
    """

    def __init__(self, root: str | os.PathLike, *, verify: bool = True):
        self.root = Path(root)
        self.manifest = _read_manifest(self.root)
        self.config = self.manifest["config"]
        self.steps = int(self.config["steps"])  # T
        self.image_size = int(self.config["image_size"])
        if not self.manifest["shards"]:
            raise DataError(f"{str(self.root)!r} lists no completed shard yet")
        self.shards: list[dict[str, np.ndarray]] = []
        self.texts: list[dict] = []
        for entry in self.manifest["shards"]:
            d = self.root / entry["name"]
            where = f"{str(self.root)!r} shard {entry['name']}"
            for fname, digest in entry["sha256"].items():
                if not (d / fname).is_file():
                    raise DataError(f"{where}: file {fname!r} is missing")
                if verify and _sha256(d / fname) != digest:
                    raise DataError(f"{where}: file {fname!r} fails its SHA-256 checksum (corrupt or modified); "
                                    f"delete the shard directory and re-run the generate command to regenerate it")
            arrays = {}
            for field in FIELDS:
                if field in OPTIONAL_FIELDS and f"{field}.npy" not in entry["sha256"]:
                    continue  # written before the field existed
                try:
                    arrays[field] = np.load(d / f"{field}.npy", mmap_mode="r", allow_pickle=False)
                except (OSError, ValueError) as e:
                    raise DataError(f"{where}: file '{field}.npy' is unreadable: {e}") from None
            E = _check_shard_arrays(arrays, self.steps, self.image_size, where, finite=False,
                                    allow_optional_missing=True)
            if E != entry["episodes"]:
                raise DataError(f"{where}: holds {E} episodes, the manifest says {entry['episodes']}")
            with open(d / TEXTS) as f:
                texts = json.load(f)
            if len(texts.get("scene_instructions", [])) != E:
                raise DataError(f"{where}: {TEXTS} lists {len(texts.get('scene_instructions', []))} episodes, not {E}")
            self.shards.append(arrays)
            self.texts.append(texts)
        # An optional field counts only where every shard holds it (a resumed old dataset may mix shards).
        self.optional_fields = tuple(f for f in OPTIONAL_FIELDS if all(f in a for a in self.shards))
        for arrays in self.shards:
            for f in OPTIONAL_FIELDS:
                if f not in self.optional_fields:
                    arrays.pop(f, None)
        sizes = np.array([a["states"].shape[0] for a in self.shards])
        self.offsets = np.concatenate([[0], np.cumsum(sizes)])  # [S+1]
        self.num_episodes = int(self.offsets[-1])
        # Small per-episode arrays, in memory.
        self.valid_steps = np.concatenate([a["valid_steps"] for a in self.shards]).astype(np.int64)  # [N]
        self.first_success = np.concatenate([a["first_success"] for a in self.shards]).astype(np.int64)  # [N]
        self.specs = np.concatenate([a["specs"] for a in self.shards])  # [N, 3]
        self._positives = None

    def __len__(self) -> int:
        return self.num_episodes

    def locate(self, episode: int) -> tuple[int, int]:
        """Global episode index -> (shard, episode within the shard)."""
        if not 0 <= episode < self.num_episodes:
            raise DataError(f"episode {episode} out of range [0, {self.num_episodes})")
        s = int(np.searchsorted(self.offsets, episode, side="right") - 1)
        return s, int(episode - self.offsets[s])

    def episode(self, episode: int) -> dict[str, Any]:
        """All fields of one episode (memory-mapped views) plus its texts."""
        s, e = self.locate(episode)
        out = {k: v[e] for k, v in self.shards[s].items()}
        out["text"] = self.texts[s]["instruction"][e]
        out["scene_instructions"] = self.texts[s]["scene_instructions"][e]
        out["phrasing"] = self.texts[s]["phrasing"][e]  # [16] the phrasing index each scene text was rendered with
        return out

    def _gather(self, field: str, episodes: np.ndarray, starts: np.ndarray, length: int | None) -> np.ndarray:
        rows = []
        for g, t in zip(episodes, starts):
            s, e = self.locate(int(g))
            arr = self.shards[s][field]
            rows.append(arr[e, t] if length is None else arr[e, t:t + length])
        return np.stack(rows)

    @staticmethod
    def _check_batch(batch: int) -> None:
        if not isinstance(batch, (int, np.integer)) or batch < 1:
            raise DataError(f"batch must be a positive int, got {batch!r}")

    def _sample_starts(self, rng: np.random.Generator, batch: int, counts: np.ndarray, what: str):
        """Uniform over all (episode, start) pairs with counts[e] starts in episode e. -> (episodes [B], starts [B])."""
        counts = np.maximum(counts, 0)
        total = int(counts.sum())
        if total == 0:
            raise DataError(f"no episode is long enough for {what}")
        cum = np.cumsum(counts)
        u = rng.integers(0, total, size=batch)
        ep = np.searchsorted(cum, u, side="right")
        start = u - (cum[ep] - counts[ep])
        return ep.astype(np.int64), start.astype(np.int64)

    def windows(self, rng: np.random.Generator, batch: int, length: int) -> dict[str, np.ndarray]:
        """Random windows of ``length`` consecutive transitions for the world model.

        -> {"frames" [B, L+1, H, W, 3] uint8, "s" [B, L+1, 7] f32, "a" [B, L, 7] f32, "episode" [B], "t" [B]}.
        A window lies inside one episode's valid steps (t + L <= valid_steps): never across episodes or divergence.
        """
        self._check_batch(batch)
        if not isinstance(length, (int, np.integer)) or not 1 <= length <= self.steps:
            raise DataError(f"window length must be an int in [1, {self.steps}], got {length!r}")
        ep, t = self._sample_starts(rng, batch, self.valid_steps - length + 1, f"windows of length {length}")
        return {"frames": self._gather("images", ep, t, length + 1), "s": self._gather("states", ep, t, length + 1),
                "a": self._gather("actions", ep, t, length), "episode": ep, "t": t}

    def chunks(self, rng: np.random.Generator, batch: int, horizon: int, pad: str = "none") -> dict[str, np.ndarray]:
        """(frame, s, u) chunks for the flow prior.

        -> {"frames" [B, H, W, 3] uint8, "s" [B, 7], "u" [B, K, 7], "mask" [B, K] bool, "episode" [B], "t" [B]}.
        pad="none": only chunks inside the valid steps (t + K <= valid_steps), mask all True. pad="hold": any t <
        valid_steps; actions past the episode's valid end are zeros (hold still) with mask False.
        """
        self._check_batch(batch)
        if pad not in ("none", "hold"):
            raise DataError(f"pad must be 'none' or 'hold', got {pad!r}")
        if not isinstance(horizon, (int, np.integer)) or horizon < 1 or (pad == "none" and horizon > self.steps):
            raise DataError(f"chunk horizon must be an int in [1, {self.steps}] (pad='none'), got {horizon!r}")
        counts = self.valid_steps - horizon + 1 if pad == "none" else self.valid_steps
        ep, t = self._sample_starts(rng, batch, counts, f"chunks of horizon {horizon} (pad={pad!r})")
        u = np.zeros((batch, horizon, ACTION_DIM), np.float32)
        mask = np.zeros((batch, horizon), bool)
        for i, (g, t0) in enumerate(zip(ep, t)):
            s, e = self.locate(int(g))
            n = int(min(horizon, self.valid_steps[g] - t0))
            u[i, :n] = self.shards[s]["actions"][e, t0:t0 + n]
            mask[i, :n] = True
        return {"frames": self._gather("images", ep, t, None), "s": self._gather("states", ep, t, None), "u": u,
                "mask": mask, "episode": ep, "t": t}

    def _positive_triples(self) -> np.ndarray:
        """[P, 3] (episode, t, instruction) with success, t <= valid_steps."""
        if self._positives is None:
            parts = []
            for s, arrays in enumerate(self.shards):
                succ = np.asarray(arrays["success"])  # [E, T+1, 16]
                valid = np.asarray(arrays["valid_steps"])
                succ = succ & (np.arange(self.steps + 1)[None, :, None] <= valid[:, None, None])
                e, t, j = np.nonzero(succ)
                parts.append(np.stack([e + self.offsets[s], t, j], 1))
            self._positives = np.concatenate(parts).astype(np.int64)
        return self._positives

    def value_states(self, rng: np.random.Generator, batch: int,
                     positive_fraction: float | None = None) -> dict[str, Any]:
        """Labelled states for the value function, under ANY of the 16 scene instructions.

        -> {"frames" [B, H, W, 3] uint8, "s" [B, 7], "spec" [B, 3] int32, "y" [B] f32 (success of that instruction
        in that state), "instruction" [B] (row of ALL_SPECS), "text" list[str] (B), "episode" [B], "t" [B]}.
        (episode, t) is uniform over valid states and the instruction uniform over all 16 (mismatched instructions
        are real negatives); with ``positive_fraction`` p, a share p of the batch is drawn from the positives.
        """
        from envs.tasks import ALL_SPECS

        self._check_batch(batch)
        ep, t = self._sample_starts(rng, batch, self.valid_steps + 1, "value states")
        j = rng.integers(0, NUM_INSTRUCTIONS, size=batch)
        if positive_fraction is not None:
            if not 0.0 <= positive_fraction <= 1.0:
                raise DataError(f"positive_fraction must be in [0, 1], got {positive_fraction}")
            pos = self._positive_triples()
            take = rng.random(batch) < positive_fraction
            if take.any():
                if len(pos) == 0:
                    raise DataError("positive_fraction > 0 but the dataset holds no successful (state, instruction)")
                pick = pos[rng.integers(0, len(pos), size=int(take.sum()))]
                ep[take], t[take], j[take] = pick[:, 0], pick[:, 1], pick[:, 2]
        y = np.empty(batch, np.float32)
        texts = []
        for i, (g, t0, jj) in enumerate(zip(ep, t, j)):
            s, e = self.locate(int(g))
            y[i] = float(self.shards[s]["success"][e, t0, jj])
            texts.append(self.texts[s]["scene_instructions"][e][int(jj)])
        return {"frames": self._gather("images", ep, t, None), "s": self._gather("states", ep, t, None),
                "spec": ALL_SPECS[j].astype(np.int32), "y": y, "instruction": j, "text": texts, "episode": ep, "t": t}

    def value_pairs(self, rng: np.random.Generator, batch: int) -> dict[str, Any]:
        """Ranking pairs: a later and an earlier state of a successful episode under its own instruction.

        -> {"frames_earlier", "frames_later" [B, H, W, 3] uint8, "s_earlier", "s_later" [B, 7], "spec" [B, 3],
        "text" list[str], "episode" [B], "t_earlier" [B], "t_later" [B]} with 0 <= t_earlier < t_later <=
        first_success (the first step at which the episode's instruction holds).
        """
        self._check_batch(batch)
        # Pairs (t_e < t_l <= f) per successful episode: f (f + 1) / 2; sample t_l weighted by t_l, then t_e.
        f = np.where(self.first_success >= 1, self.first_success, 0)
        ep, k = self._sample_starts(rng, batch, f * (f + 1) // 2, "value pairs (no successful episode after t=0)")
        # k-th pair in the triangle: t_l = the smallest l with l (l + 1) / 2 > k, t_e = k - (t_l - 1) t_l / 2.
        t_late = np.floor((np.sqrt(8 * k + 1) + 1) / 2).astype(np.int64)
        t_late = np.where(t_late * (t_late - 1) // 2 > k, t_late - 1, t_late)
        t_late = np.where((t_late + 1) * t_late // 2 <= k, t_late + 1, t_late)
        t_early = k - t_late * (t_late - 1) // 2
        texts = []
        for g in ep:
            s, e = self.locate(int(g))
            texts.append(self.texts[s]["instruction"][e])
        return {"frames_earlier": self._gather("images", ep, t_early, None),
                "frames_later": self._gather("images", ep, t_late, None),
                "s_earlier": self._gather("states", ep, t_early, None),
                "s_later": self._gather("states", ep, t_late, None),
                "spec": self.specs[ep].astype(np.int32), "text": texts, "episode": ep, "t_earlier": t_early,
                "t_later": t_late}

    def iterate(self, kind: str, batch: int, seed: int = 0, **kwargs) -> Iterator[dict[str, Any]]:
        """An endless, deterministic stream of batches: kind in windows | chunks | value_states | value_pairs."""
        if kind not in ("windows", "chunks", "value_states", "value_pairs"):
            raise DataError(f"unknown batch kind {kind!r}; choose windows, chunks, value_states or value_pairs")
        rng = np.random.default_rng(seed)
        sampler = getattr(self, kind)
        while True:
            yield sampler(rng, batch, **kwargs)


def bench_loader(root: str | os.PathLike, *, batch: int = 64, window: int = 8, horizon: int = 8, iters: int = 20,
                 seed: int = 0, verify: bool = False) -> dict:
    """Time every sampler on the dataset at ``root``. -> {kind: {"samples_per_s", "batches_per_s", "mb_per_s",
    "batch", "iters"}} plus "dataset" facts. Kinds the dataset cannot serve (e.g. pairs without successes) report
    an "error" instead. Not a test: it prints nothing and asserts nothing."""
    ds = Dataset(root, verify=verify)
    window = min(window, ds.steps)
    horizon = min(horizon, ds.steps)
    kinds = {"windows": {"length": window}, "chunks": {"horizon": horizon}, "value_states": {},
             "value_pairs": {}}
    out: dict[str, Any] = {"dataset": {"root": str(ds.root), "episodes": ds.num_episodes, "steps": ds.steps,
                                       "image_size": ds.image_size}}
    for kind, kw in kinds.items():
        rng = np.random.default_rng(seed)
        sampler = getattr(ds, kind)
        try:
            sampler(rng, batch, **kw)  # warm the page cache and the code path
        except DataError as e:
            out[kind] = {"error": str(e)}
            continue
        nbytes = 0
        t0 = time.perf_counter()
        for _ in range(iters):
            b = sampler(rng, batch, **kw)
            nbytes += sum(v.nbytes for v in b.values() if isinstance(v, np.ndarray))
        dt = max(time.perf_counter() - t0, 1e-9)
        out[kind] = {"samples_per_s": batch * iters / dt, "batches_per_s": iters / dt, "mb_per_s": nbytes / dt / 1e6,
                     "batch": batch, "iters": iters, **kw}
    return out


# ----------------------------------------------------------------------------------------------------------------
# CLI
# ----------------------------------------------------------------------------------------------------------------


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m jvf.data", description="jvf datasets: generate, inspect, benchmark")
    sub = ap.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("generate", help="generate (or resume) a dataset")
    g.add_argument("--env", required=True)
    g.add_argument("--episodes", type=int, required=True)
    g.add_argument("--out", required=True)
    g.add_argument("--split", default="train")
    g.add_argument("--source", default="expert", choices=tuple(SOURCES))
    g.add_argument("--expert-noise", default="nominal", choices=NOISE)
    g.add_argument("--batch", type=int, default=64,
                   help="episodes per compiled call; 1 avoids jaxlib 0.10.2's batched-LAPACK hang on a CPU")
    g.add_argument("--steps", type=int, default=None, help="control steps per episode (default: the task's)")
    g.add_argument("--image-size", type=int, default=64)
    g.add_argument("--camera", default="front", help="scene camera (envs.scene.CAMERAS); checkpoints trained on the "
                                                     "dataset render the same camera when they plan")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--shard-episodes", type=int, default=256)
    g.add_argument("--log-fraction", type=float, default=0.0, help="share of episodes also logged as MCAP")
    g.add_argument("--log-dir", default=None)
    g.add_argument("--force", action="store_true", help="replace an existing dataset with a different config")
    g.add_argument("--no-progress", action="store_true")
    i = sub.add_parser("info", help="print a dataset's manifest summary and verify its checksums")
    i.add_argument("dir")
    i.add_argument("--no-verify", action="store_true")
    b = sub.add_parser("bench", help="loader samples/s, as JSON")
    b.add_argument("dir")
    b.add_argument("--batch", type=int, default=64)
    b.add_argument("--iters", type=int, default=20)
    b.add_argument("--out", default=None, help="also write the JSON here")
    return ap


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = _parser().parse_args(argv)
    try:
        if args.cmd == "generate":
            cfg = GenerateConfig(env=args.env, episodes=args.episodes, split=args.split, source=args.source,
                                 expert_noise=args.expert_noise, batch=args.batch, steps=args.steps,
                                 image_size=args.image_size, seed=args.seed, shard_episodes=args.shard_episodes,
                                 camera=args.camera)
            m = generate(cfg, args.out, force=args.force, progress=not args.no_progress,
                         log_fraction=args.log_fraction, log_dir=args.log_dir,
                         command=["python", "-m", "jvf.data", *argv])
            print(json.dumps({"out": args.out, **m["counts"]}))
        elif args.cmd == "info":
            ds = Dataset(args.dir, verify=not args.no_verify)
            m = ds.manifest
            print(json.dumps({"config": m["config"], "counts": m["counts"], "git_revision": m["git_revision"],
                              "verified": not args.no_verify}, indent=1))
        else:
            res = bench_loader(args.dir, batch=args.batch, iters=args.iters)
            res["provenance"] = logs.provenance("python -m jvf.data " + " ".join(argv))
            text = json.dumps(res, indent=1)
            print(text)
            if args.out:
                from jvf.checkpoint import atomic_write

                Path(args.out).parent.mkdir(parents=True, exist_ok=True)
                atomic_write(str(args.out), text.encode())
    except DataError as e:
        print(f"jvf.data: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    import jvf

    jvf.enable_compilation_cache()
    raise SystemExit(main())
