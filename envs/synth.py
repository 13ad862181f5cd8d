"""Rendered synthetic scenes: thousands of labelled layouts in success and near-miss configurations, without simulating.

An expert episode gives one layout, and the label of every success state in it is the same, so a dataset of E
episodes teaches a colour detector from E layouts. This module makes layouts cheap: it poses a freshly reset scene
(the env's own ``reset``: palette, cells, lighting of the split) kinematically in one of six modes, renders it with
the env's renderer and labels it with ``tasks.success_all`` (the envs' predicate, as ``jvf.data`` relabels):

    rest    the arm somewhere above the table, fingers open to a random width; nothing achieved
    grasp   block a between the closed fingers but still on the table (a pick near miss: below 5 cm)
    pick    block a held between the fingers 6-18 cm up, above its own cell
    carry   block a held up over bowl j or over block b (a pick success; a near miss for place and stack)
    place   block a released in bowl j, the open hand above it
    stack   block a released on block b, the open hand above it

The arm is posed by iterating the env's damped-least-squares IK (``_Core._ik``) on forward kinematics, so the pad
midpoint lands where the mode puts the block. Only kinematics runs (no contacts or dynamics: the frame and the
predicate need positions alone, and velocities are zero). Everything is one jitted, vmapped program over keys.

A scene file (``save``/``load``, ``.npz``; no pickle) holds the fields of ``make_generator`` for n scenes plus
"meta", a JSON object: format, env, split, image_size, camera, seed, n, the modes, the command and git revision
that made it. ``jvf.pipeline --synth FILE`` adds them to the value stage (``jvf.pipeline.synth_value_loss``).

    python -m envs.synth --env pick --scenes 4096 --image-size 64 --out data/pick_synth.npz
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import time

import numpy as np

MODES = ("rest", "grasp", "pick", "carry", "place", "stack")
IK_ITERS = 4
_GENERATORS: dict = {}  # (env, split, image size, camera) -> make_generator's jitted program
GRIP_HELD = 0.5  # per-finger slide 0.02 m: the pads touch a 4 cm block
FORMAT = "jvf.synth/1"
# field -> (dtype kind, trailing shape; None = any): what a scene file must hold for jvf.pipeline's value stage
REQUIRED = {"image": ("u1", None), "success": ("b", (16,)), "block_color": ("i", (3,)), "bowl_color": ("i", (2,)),
            "mode": ("i", ()), "own": ("i", ())}


class SynthError(ValueError):
    """A scene file that is missing, corrupt or does not fit what reads it."""


def pose_arm(core, d, target, rot):
    """IK iterations (``IK_ITERS``) on kinematics until the pad midpoint is at target [3] -> the posed Data."""
    import jax
    from mujoco import mjx

    def body(qpos, _):  # carries qpos only, not the whole Data
        dk = mjx.com_pos(core.mx, mjx.kinematics(core.mx, d.replace(qpos=qpos)))
        pad_mid = dk.geom_xpos[core.pads].mean(0)
        ee_target = target + (dk.site_xpos[core.ee_site] - pad_mid)
        return qpos.at[core.arm_q].set(core._ik(dk, ee_target, rot)), None

    qpos, _ = jax.lax.scan(body, d.qpos, None, length=IK_ITERS)
    return mjx.kinematics(core.mx, d.replace(qpos=qpos))


def make_generator(env, image_size: int, camera: str, mode_probs=None):
    """-> jitted f(keys [n]) -> dict of [n, ...]: "image" uint8 [H, W, 3], "success" bool [16], "mode" int32,
    "own" int32 (the mode's spec row, -1 for rest and grasp), "block_pos" [3, 3], "bowl_pos" [2, 3], "ee" [3],
    "pad_mid" [3], "hand_err" [] (m, the IK's miss), "block_color" [3], "bowl_color" [2], "grip" []."""
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    from envs import scene, tasks
    from envs.render import Renderer, RenderConfig

    core = env.core
    renderer = Renderer(env, RenderConfig(image_size, image_size, camera))
    probs = jnp.asarray(np.full(len(MODES), 1.0 / len(MODES)) if mode_probs is None else mode_probs, jnp.float32)
    specs = jnp.asarray(tasks.ALL_SPECS)
    half = scene.BLOCK_HALF

    def spec_row(task, a, b):  # -> int32 [] row of ALL_SPECS
        hit = (specs[:, 0] == task) & (specs[:, 1] == a) & (specs[:, 2] == b)
        return jnp.argmax(hit).astype(jnp.int32)

    def one(key):
        k_reset, k_mode, k_ab, k_j, k_xy, k_z, k_free, k_grip, k_side = jax.random.split(key, 9)
        state = core._reset(env.params, k_reset, full=False)  # the env's scene sampling, kinematics only
        d = state.pipeline_state
        rot = d.site_xmat[core.ee_site]  # the home pose's top-down orientation
        obj = core.object_state(d)
        blocks, bowls = obj.block_pos, obj.bowl_pos  # [3, 3], [2, 3]
        mode = jax.random.choice(k_mode, len(MODES), p=probs).astype(jnp.int32)
        ab = jax.random.permutation(k_ab, 3)
        a, b = ab[0], ab[1]
        j = jax.random.randint(k_j, (), 0, 2)
        jit = jax.random.uniform(k_xy, (2,), minval=-0.008, maxval=0.008)
        up = jax.random.uniform(k_z, (), minval=0.06, maxval=0.18)
        over = jnp.where(jax.random.bernoulli(k_side), bowls[j, :2], blocks[b, :2])
        free = jnp.stack([jax.random.uniform(k_free, (), minval=0.3, maxval=0.5),
                          jax.random.uniform(jax.random.fold_in(k_free, 1), (), minval=-0.22, maxval=0.22),
                          jax.random.uniform(jax.random.fold_in(k_free, 2), (), minval=0.12, maxval=0.3)])
        r = jax.random.uniform(jax.random.fold_in(k_xy, 1), (), minval=0.0, maxval=scene.BOWL_RADIUS - 0.02)
        th = jax.random.uniform(jax.random.fold_in(k_xy, 2), (), minval=0.0, maxval=2 * np.pi)
        in_bowl = jnp.concatenate([bowls[j, :2] + r * jnp.stack([jnp.cos(th), jnp.sin(th)]), jnp.array([half + 0.004])])
        on_block = jnp.concatenate([blocks[b, :2] + jit, jnp.array([3 * half])])
        held_xyz = jnp.select(
            [mode == 1, mode == 2, mode == 3],
            [blocks[a], jnp.concatenate([blocks[a, :2] + jit, (half + up)[None]]),
             jnp.concatenate([over + jit, (half + up)[None]])], blocks[a])
        released_xyz = jnp.where(mode == 4, in_bowl, on_block)  # [3]
        new_a = jnp.select([mode == 0, mode <= 3], [blocks[a], held_xyz], released_xyz)
        hand = jnp.select([mode == 0, mode <= 3], [free, held_xyz],
                          released_xyz + jnp.array([0.0, 0.0, 0.08]) + jnp.array([0.0, 0.0, 0.07]) * up / 0.18)
        holding = (mode >= 1) & (mode <= 3)
        grip = jnp.where(holding, GRIP_HELD, jax.random.uniform(k_grip, (), minval=0.8, maxval=1.0))
        qpos = d.qpos.at[core.finger_q].set(grip * scene.FINGER_OPEN)
        d = pose_arm(core, d.replace(qpos=qpos), hand, rot)
        pad_mid = d.geom_xpos[core.pads].mean(0)
        hand_err = jnp.linalg.norm(pad_mid - hand)  # how far IK left the pads from where the mode wanted them
        new_a = jnp.where(holding, pad_mid, new_a)  # exactly between the pads
        qpos = jax.lax.dynamic_update_slice(d.qpos, new_a, (jnp.asarray(core.block_q)[a],))  # block a's xyz
        d = mjx.camlight(core.mx, mjx.kinematics(core.mx, d.replace(qpos=qpos, qvel=jnp.zeros_like(d.qvel))))
        state = state.replace(pipeline_state=d, obs=core.obs(d))
        o = core.object_state(d)
        own = jnp.select([mode == 0, mode == 1, mode <= 3, mode == 4], [-1, -1, spec_row(1, a, 0), spec_row(2, a, j)],
                         spec_row(3, a, b))
        return {"image": renderer.render(state), "success": tasks.success_all(o), "mode": mode, "own": own,
                "block_pos": o.block_pos, "bowl_pos": o.bowl_pos, "ee": state.obs[:3], "grip": o.grip,
                "pad_mid": o.pad_mid, "hand_err": hand_err,
                "block_color": state.info["scene"]["block_color"], "bowl_color": state.info["scene"]["bowl_color"]}

    return jax.jit(jax.vmap(one))


APPROACH_RADIUS = (0.0, 0.25)  # m: horizontal offset of the hand's target from the named block
APPROACH_HEIGHT = (0.0, 0.22)  # m: the target's height above the block's centre (0.05 more where the open fingers
                               # would cut into the block: 1.5 to 7 cm off to the side)
APPROACH_XY = ((0.2, 0.7), (-0.35, 0.35))  # m: the target's x and y are clipped to this box over the table


def make_approach_generator(env, image_size: int, camera: str, hands: int, radius_power: float = 1.0):
    """Approach scenes: per layout (the env's ``reset``), block a is named and the open hand is posed kinematically at
    ``hands`` random places around it (``APPROACH_*``), from right over it (the pre-grasp pose) to 25 cm away. The
    frames of one layout differ only in where the hand is, as select's candidate futures from one state do.

    -> jitted f(keys [n]) -> dict: "image" uint8 [n, M, H, W, 3], "pad_mid" [n, M, 3], "dist" [n, M] (pad midpoint to
    block a, m), "hand_err" [n, M] (the IK's miss), "success" bool [n, M, 16], "target" int32 [n] (block a),
    "own" int32 [n] (the spec row of "pick block a"), "block_pos" [n, 3, 3], "block_color" [n, 3],
    "bowl_color" [n, 2]."""
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    from envs import scene, tasks
    from envs.render import Renderer, RenderConfig

    core = env.core
    renderer = Renderer(env, RenderConfig(image_size, image_size, camera))
    specs = jnp.asarray(tasks.ALL_SPECS)
    lo = jnp.array([APPROACH_XY[0][0], APPROACH_XY[1][0]])
    hi = jnp.array([APPROACH_XY[0][1], APPROACH_XY[1][1]])

    def one(key):
        k_reset, k_a, k_hands = jax.random.split(key, 3)
        state = core._reset(env.params, k_reset, full=False)
        d0 = state.pipeline_state
        rot = d0.site_xmat[core.ee_site]  # the home pose's top-down orientation
        blocks = core.object_state(d0).block_pos  # [3, 3]
        a = jax.random.randint(k_a, (), 0, 3)

        def hand(k):
            k_r, k_th, k_h, k_g = jax.random.split(k, 4)
            u = jax.random.uniform(k_r, ())
            r = APPROACH_RADIUS[0] + (APPROACH_RADIUS[1] - APPROACH_RADIUS[0]) * u ** radius_power
            th = jax.random.uniform(k_th, (), minval=0.0, maxval=2 * np.pi)
            h = jax.random.uniform(k_h, (), minval=APPROACH_HEIGHT[0], maxval=APPROACH_HEIGHT[1])
            h = h + jnp.where((r > 0.015) & (r < 0.07), 0.05, 0.0)
            xy = jnp.clip(blocks[a, :2] + r * jnp.stack([jnp.cos(th), jnp.sin(th)]), lo, hi)
            target = jnp.concatenate([xy, (blocks[a, 2] + h)[None]])  # [3]
            grip = jax.random.uniform(k_g, (), minval=0.8, maxval=1.0)
            d = pose_arm(core, d0.replace(qpos=d0.qpos.at[core.finger_q].set(grip * scene.FINGER_OPEN)), target, rot)
            d = mjx.camlight(core.mx, d.replace(qvel=jnp.zeros_like(d.qvel)))
            st = state.replace(pipeline_state=d, obs=core.obs(d))
            o = core.object_state(d)
            return {"image": renderer.render(st), "pad_mid": o.pad_mid,
                    "dist": jnp.linalg.norm(o.pad_mid - o.block_pos[a]),
                    "hand_err": jnp.linalg.norm(o.pad_mid - target), "success": tasks.success_all(o)}

        out = jax.vmap(hand)(jax.random.split(k_hands, hands))
        own = jnp.argmax((specs[:, 0] == 1) & (specs[:, 1] == a)).astype(jnp.int32)
        return dict(out, target=a.astype(jnp.int32), own=own, block_pos=blocks,
                    block_color=state.info["scene"]["block_color"], bowl_color=state.info["scene"]["bowl_color"])

    return jax.jit(jax.vmap(one))


def _run_chunks(gen, keys, chunk: int, log, what: str) -> dict:
    """gen (one compiled program over ``chunk`` keys) over all keys, the last chunk padded -> numpy dict of [n, ...]."""
    import jax

    n, parts, t0 = len(keys), [], time.time()
    for i in range(0, n, chunk):
        k = keys[i:i + chunk]
        if len(k) < chunk:  # one program: pad the last chunk
            k = jax.numpy.concatenate([k, keys[:chunk - len(k)]])
        if i == 0:
            log(f"[synth] compiling {what}; minutes on a CPU unless cached)")
        parts.append(jax.tree_util.tree_map(np.asarray, gen(k)))
        log(f"[synth] {min(i + chunk, n)}/{n} scenes ({time.time() - t0:.0f} s)")
    return {key: np.concatenate([p[key] for p in parts])[:n] for key in parts[0]}


def generate_approach(env_name: str, split: str, n: int, seed: int, *, hands: int, image_size: int, camera: str,
                      radius_power: float = 1.0, chunk: int = 64, log=print) -> dict:
    """n layouts of ``make_approach_generator`` (``hands`` poses each) -> numpy dict. Raises if a pose meets any
    instruction (an open hand above the table lifts nothing) or the IK missed by more than 3 cm in over 5% of poses."""
    import jax

    from envs.registry import make

    spec = ("approach", env_name, split, image_size, camera, hands, radius_power)
    if spec not in _GENERATORS:
        _GENERATORS[spec] = make_approach_generator(make(env_name, split=split), image_size, camera, hands,
                                                    radius_power)
    out = _run_chunks(_GENERATORS[spec], jax.random.split(jax.random.key(seed), n), chunk, log,
                      f"the approach-scene program (chunk {chunk} x {hands} hands, {image_size} px, camera {camera}")
    if out["success"].any():
        raise RuntimeError(f"{int(out['success'].any(-1).sum())} approach poses meet an instruction")
    miss = float((out["hand_err"] > 0.03).mean())
    if miss > 0.05:
        raise RuntimeError(f"the IK missed its target by over 3 cm in {miss:.1%} of approach poses")
    return out


def generate(env_name: str, split: str, n: int, seed: int, *, image_size: int, camera: str, chunk: int = 256,
             cache_dir: str | None = None, log=print) -> dict:
    """n scenes -> numpy dict (see make_generator), generated in chunks of one compiled program. With cache_dir the
    scenes are kept in (and read back from) an .npz named by every argument that changes them, written atomically."""
    import os

    import jax

    path = None
    if cache_dir:
        path = os.path.join(cache_dir, f"synth_{env_name}_{split}_n{n}_seed{seed}_{image_size}px_{camera}"
                                       f"_ik{IK_ITERS}_chunk{chunk}.npz")
        if os.path.exists(path):
            with np.load(path) as z:
                log(f"[synth] {n} scenes read from {path}")
                return {k: z[k] for k in z.files if k != "meta"}

    from envs.registry import make

    spec = (env_name, split, image_size, camera)
    if spec not in _GENERATORS:  # one traced program per scene config, shared by the fit and test sets
        _GENERATORS[spec] = make_generator(make(env_name, split=split), image_size, camera)
    gen = _GENERATORS[spec]
    out = _run_chunks(gen, jax.random.split(jax.random.key(seed), n), chunk, log,
                      f"the scene program (chunk {chunk}, {image_size} px, camera {camera}")
    own = out["own"]
    has = own >= 0
    bad = ~out["success"][np.nonzero(has)[0], own[has]]
    if bad.any():  # the pose must meet its own instruction by the envs' predicate (a check that can fail)
        raise RuntimeError(f"{int(bad.sum())} of {int(has.sum())} posed scenes fail their own instruction")
    if path:
        os.makedirs(cache_dir, exist_ok=True)
        tmp = path + ".tmp.npz"
        np.savez(tmp, **out)
        os.replace(tmp, path)
    return out


def _git_revision() -> str:
    rev = os.environ.get("JVF_GIT_REV")
    if rev:
        return rev
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True,
                              cwd=os.path.dirname(os.path.abspath(__file__))).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def save(path: str, scenes: dict, meta: dict) -> None:
    """Write scenes (make_generator's fields, each [n, ...]) and meta to path (.npz), atomically: a killed write
    leaves no file, and an existing file is never replaced."""
    if os.path.exists(path):
        raise SynthError(f"{path!r} exists; choose another --out or delete it")
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    tmp = os.path.join(d, f".{os.path.basename(path)}.{os.getpid()}.tmp.npz")
    try:
        np.savez(tmp, meta=np.asarray(json.dumps(dict(meta, format=FORMAT))), **scenes)
        os.link(tmp, path)  # fails if path appeared meanwhile: never replaced
    except FileExistsError:
        raise SynthError(f"{path!r} exists; choose another --out or delete it") from None
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def load(path: str) -> tuple[dict, dict]:
    """-> (scenes {field: [n, ...]}, meta) of a scene file, checked: format, the REQUIRED fields with their dtypes
    and shapes, one n for all, colours >= 0. SynthError names what is wrong."""
    import zipfile

    if not os.path.isfile(path):
        raise SynthError(f"no scene file {path!r} (make one with `python -m envs.synth`)")
    try:
        with np.load(path, allow_pickle=False) as z:
            scenes = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise SynthError(f"scene file {path!r} is corrupt or truncated ({e})") from None
    try:
        meta = json.loads(str(scenes.pop("meta")))
    except (KeyError, ValueError):
        raise SynthError(f"scene file {path!r} has no readable meta (not written by envs.synth.save)") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise SynthError(f"scene file {path!r} is not in format {FORMAT!r}")
    n = None
    for k, (kind, trail) in REQUIRED.items():
        if k not in scenes:
            raise SynthError(f"scene file {path!r} lacks field {k!r}")
        a = scenes[k]
        if not (a.dtype.kind == kind or a.dtype.str[1:] == kind) or (trail is not None and a.shape[1:] != trail) \
                or a.ndim < 1:
            raise SynthError(f"scene file {path!r}: field {k!r} is {a.dtype}{list(a.shape)}, expected kind "
                             f"{kind!r} with trailing shape {trail}")
        n = len(a) if n is None else n
        if len(a) != n:
            raise SynthError(f"scene file {path!r}: field {k!r} has {len(a)} rows, others {n}")
    if scenes["image"].ndim != 4 or scenes["image"].shape[-1] != 3:
        raise SynthError(f"scene file {path!r}: image is {list(scenes['image'].shape)}, expected [n, h, w, 3]")
    if min(scenes["block_color"].min(initial=0), scenes["bowl_color"].min(initial=0)) < 0:
        raise SynthError(f"scene file {path!r} has negative colour indices")
    if n == 0:
        raise SynthError(f"scene file {path!r} holds no scenes")
    return scenes, meta


def file_digest(path: str) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m envs.synth", description=__doc__.split("\n")[0])
    ap.add_argument("--env", required=True)
    ap.add_argument("--scenes", type=int, required=True, help="how many scenes")
    ap.add_argument("--out", required=True, help="scene file to write (.npz; never overwritten)")
    ap.add_argument("--split", default="train", help="scene split (palette, cells, lighting)")
    ap.add_argument("--image-size", type=int, default=64)
    ap.add_argument("--camera", default="front")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--chunk", type=int, default=256, help="scenes per compiled call")
    ap.add_argument("--cache-dir", default=None,
                    help="read (or keep) the scenes in generate's cache, keyed by every argument that changes them")
    args = ap.parse_args(argv)
    from envs.registry import ENV_NAMES
    from envs.scene import CAMERAS
    from envs.splits import SCENE_SPLITS

    if args.env not in ENV_NAMES:
        ap.error(f"unknown env {args.env!r}; envs: {', '.join(ENV_NAMES)}")
    if args.split not in SCENE_SPLITS:
        ap.error(f"unknown split {args.split!r}; splits: {', '.join(SCENE_SPLITS)}")
    if args.camera not in CAMERAS:
        ap.error(f"unknown camera {args.camera!r}; cameras: {', '.join(CAMERAS)}")
    if args.scenes < 1 or args.chunk < 1 or args.image_size < 8:
        ap.error("--scenes and --chunk must be >= 1, --image-size >= 8")
    if not args.out.endswith(".npz"):
        ap.error("--out must end in .npz")
    if os.path.exists(args.out):
        ap.error(f"{args.out!r} exists; choose another --out or delete it")
    t0 = time.time()
    scenes = generate(args.env, args.split, args.scenes, args.seed, image_size=args.image_size, camera=args.camera,
                      chunk=min(args.chunk, args.scenes), cache_dir=args.cache_dir)
    counts = {m: int((scenes["mode"] == i).sum()) for i, m in enumerate(MODES)}
    meta = {"env": args.env, "split": args.split, "image_size": args.image_size, "camera": args.camera,
            "seed": args.seed, "n": args.scenes, "chunk": min(args.chunk, args.scenes), "ik_iters": IK_ITERS,
            "modes": list(MODES), "mode_counts": counts, "git_revision": _git_revision(),
            "cache_dir": args.cache_dir,  # scenes found there were made by the code of that earlier run
            "command": "python -m envs.synth " + " ".join(sys.argv[1:] if argv is None else argv),
            "seconds": round(time.time() - t0, 1)}
    save(args.out, scenes, meta)
    print(f"[synth] wrote {args.scenes} scenes to {args.out} ({json.dumps(counts)})", flush=True)
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except SynthError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
