"""The recipe of a shipped checkpoint: the data and training arguments its manifest recorded, ready to run again.

    python -m jvf.recipe pick --what train   # e.g. --config small_w256 --wm-residual --wm-rollout-steps 10 ...
    python -m jvf.recipe pick --what data    # e.g. --episodes 2048 --batch 256 --shard-episodes 256 --camera front
    python -m jvf.recipe ENV --what synth    # a value stage that read synthetic scenes: the envs.synth arguments
    make train-all ENV=pick RECIPE=shipped   # the Makefile's use: data and all four stages as shipped

The arguments come from ``checkpoints/<env>/manifest.json``: the stages' ``python -m jvf.pipeline`` command (the same
for every stage apart from ``--pause-after``) and ``data_command``. What only says where things live or how a run
reports (``--env``, ``--data``, ``--out``, ``--text-table``, ``--stages``, ``--no-progress``, ``--pause-after``,
``--ckpt-every``, ``--log-fraction``, ``--log-dir``, ``--force``) is left out; everything that changes what is trained
is kept, a ``--budget`` too. The printed training arguments are checked to rebuild exactly the manifest's stored
configs through ``jvf.pipeline``'s own parser, so a recipe that would train something else is refused rather than
printed. The data arguments are written out in full from the manifest's ``data_config`` (episodes, split, source,
expert noise, batch, steps, frame size, camera, seed, shard size), so they depend on no default. ``--check-data DIR``
also refuses a dataset in DIR whose config differs from that ``data_config``.

Synthetic scenes (``jvf.pipeline --synth FILE``, a run-local path) are not printed from the recorded command. A value
stage that read them recorded the scene file's meta; ``--what synth`` writes its ``envs.synth`` arguments out in full,
and ``--what train`` then needs ``--synth FILE``: a scene file whose meta has the recorded scene config (env, split,
frame size, camera, seed, count, chunk, IK iterations, modes), which goes into the printed arguments. A recipe without
recorded scenes refuses ``--synth``. The file's digest is not compared: its meta holds the git revision and the command
that made it, so a faithful rebuild has another digest.

Not reproduced exactly: the shipped pick, place and stack checkpoints were trained with the float16 MiniLM table
(``--text-table``, a run-local path); without one the pipeline embeds the instructions with float32 MiniLM.
"""
from __future__ import annotations

import argparse
import json
import re
import shlex
import sys
from pathlib import Path

CHECKPOINTS = Path(__file__).resolve().parents[1] / "checkpoints"
# option -> whether it takes a value; left out of a recipe (where things live, how a run reports, when it pauses)
_DROP_TRAIN = {"--env": True, "--data": True, "--out": True, "--text-table": True, "--stages": True,
               "--no-progress": False, "--pause-after": True, "--ckpt-every": True, "--synth": True}
_DROP_DATA = {"--env": True, "--out": True, "--no-progress": False, "--log-fraction": True, "--log-dir": True,
              "--force": False}
_DATA_FIELDS = ("episodes", "split", "source", "expert_noise", "batch", "steps", "image_size", "camera", "seed",
                "shard_episodes")
# scene-file meta field -> its envs.synth option: what makes the scenes (the rest of the meta says who made them)
_SYNTH_FIELDS = {"env": "--env", "n": "--scenes", "split": "--split", "image_size": "--image-size",
                 "camera": "--camera", "seed": "--seed", "chunk": "--chunk", "ik_iters": None, "modes": None}


class RecipeError(ValueError):
    pass


def _full_names(argv: list[str], parser: argparse.ArgumentParser) -> list[str]:
    """``argv`` with every option that argparse would accept as an abbreviation (``--no-prog``) written out in full,
    so that dropping and comparing options by name cannot miss one. An ambiguous or unknown prefix is refused."""
    known = sorted({s for a in parser._actions for s in a.option_strings if s.startswith("--")})
    out = []
    for a in argv:
        name, eq, value = a.partition("=")
        if a.startswith("--") and a != "--" and name not in known:
            hits = [k for k in known if k.startswith(name)]
            if len(hits) != 1:
                why = f"ambiguous ({', '.join(hits)})" if hits else "unknown"
                raise RecipeError(f"recorded option {name!r} is {why} for {parser.prog}")
            a = hits[0] + eq + value
        out.append(a)
    return out


def _strip(argv: list[str], drop: dict[str, bool]) -> list[str]:
    out, i = [], 0
    while i < len(argv):
        name = argv[i].split("=", 1)[0]
        if name in drop:
            i += 1 + (drop[name] and "=" not in argv[i])
            continue
        out.append(argv[i])
        i += 1
    return out


def read_manifest(env: str, root: str | Path = CHECKPOINTS) -> dict:
    if not re.fullmatch(r"[a-z][a-z0-9_]*", env or ""):
        raise RecipeError(f"env {env!r} is not an env name")
    path = Path(root) / env / "manifest.json"
    if not path.is_file():
        shipped = sorted(p.parent.name for p in Path(root).glob("*/manifest.json"))
        raise RecipeError(f"no shipped checkpoint for env {env!r} ({path} is missing); shipped: {', '.join(shipped)}")
    try:
        man = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise RecipeError(f"{path} is not readable JSON ({e})") from None
    if not isinstance(man, dict) or man.get("env") != env:
        raise RecipeError(f"{path} is not the manifest of env {env!r}")
    return man


def recorded_synth(man: dict) -> dict | None:
    """The meta of the synthetic scenes the manifest's value stage read, or None when it read none."""
    rec = ((man.get("stages") or {}).get("value") or {})
    if not isinstance(rec, dict):
        return None
    command = rec.get("command")
    used = isinstance(command, str) and any(a.split("=", 1)[0] == "--synth" for a in command.split())
    info = rec.get("synth")
    if info is None and not used:
        return None
    if not isinstance(info, dict) or not isinstance(info.get("meta"), dict):
        raise RecipeError("the value stage's command reads synthetic scenes (--synth), but the manifest records no "
                          "scene meta, so they cannot be rebuilt")
    return info["meta"]


def synth_args(man: dict) -> list[str]:
    """The ``envs.synth`` arguments (without ``--out``) that make the scenes the value stage read, written out."""
    meta = recorded_synth(man)
    if meta is None:
        raise RecipeError(f"the shipped {man.get('env')} value stage read no synthetic scenes")
    from envs import synth

    missing = [f for f in _SYNTH_FIELDS if f not in meta]
    if missing:
        raise RecipeError(f"the recorded scene meta lacks {missing}")
    if meta["ik_iters"] != synth.IK_ITERS or list(meta["modes"]) != list(synth.MODES):
        raise RecipeError(f"the recorded scenes were posed with {meta['ik_iters']} IK iterations and modes "
                          f"{meta['modes']}; envs.synth now uses {synth.IK_ITERS} and {list(synth.MODES)}")
    args = []
    for f, opt in _SYNTH_FIELDS.items():
        if opt:
            args += [opt, str(meta[f])]
    return args


def check_synth(man: dict, path: str | Path) -> None:
    """Refuse a scene file at ``path`` whose scene config is not the one the manifest's value stage read."""
    want = recorded_synth(man)
    if want is None:
        raise RecipeError(f"the shipped {man.get('env')} value stage read no synthetic scenes: drop --synth/SYNTH")
    from envs import synth

    try:
        _, have = synth.load(str(path))
    except synth.SynthError as e:
        raise RecipeError(str(e)) from None
    bad = [f for f in _SYNTH_FIELDS if have.get(f) != want.get(f)]
    if bad:
        raise RecipeError(f"the scene file {str(path)!r} was made with another scene config than the shipped one ("
                          + ", ".join(f"{f} {have.get(f)!r} != {want.get(f)!r}" for f in bad) + ")")


def train_args(man: dict, synth: str | Path | None = None) -> list[str]:
    """The ``jvf.pipeline`` arguments that trained the manifest's stages, without the run-local ones; with
    ``synth``, a scene file checked by ``check_synth``, which a value stage that read synthetic scenes needs."""
    from jvf import pipeline

    try:
        stages = {name: rec["command"] for name, rec in man["stages"].items()}
    except (KeyError, TypeError, AttributeError):
        raise RecipeError("the manifest records no stage commands") from None
    per_stage = {}
    for name, command in stages.items():
        try:
            argv = shlex.split(command)
        except (ValueError, AttributeError):
            raise RecipeError(f"stage {name}'s recorded command does not split into arguments: {command!r}") from None
        if argv[:3] != ["python", "-m", "jvf.pipeline"]:
            raise RecipeError(f"stage {name}'s command is not a jvf.pipeline command: {argv[:3]}")
        per_stage[name] = tuple(_strip(_full_names(argv[3:], pipeline.parser()), _DROP_TRAIN))
    if len(set(per_stage.values())) != 1:
        raise RecipeError("the stages were trained with different arguments, so there is no single recipe: "
                          + "; ".join(f"{k}: {shlex.join(v)}" for k, v in per_stage.items()))
    args = list(next(iter(per_stage.values())))
    try:  # the check: these arguments rebuild the stored configs exactly
        scenes = ["--synth", "-"] if recorded_synth(man) is not None else []  # a placeholder: the path is run-local
        ns = pipeline.parser().parse_args(["--env", man["env"], "--data", "-", "--out", "-", *args, *scenes])
        cfg = pipeline.config_from_args(ns)
    except (SystemExit, ValueError) as e:  # PipelineError is a ValueError
        why = f" ({e})" if isinstance(e, ValueError) else ""
        raise RecipeError(f"the recorded arguments no longer train{why}: {shlex.join(args)}") from None
    bad = pipeline.config_mismatch(man.get("configs", {}), cfg)
    if bad:
        raise RecipeError(f"the recorded arguments would train other configs than the manifest's (fields: {bad})")
    if synth is not None:
        check_synth(man, synth)
        return args + ["--synth", str(synth)]
    if recorded_synth(man) is not None:
        raise RecipeError(f"the shipped value stage read synthetic scenes: make them with `python -m envs.synth "
                          f"{shlex.join(synth_args(man))} --out FILE` (`make synth-scenes ENV={man['env']} "
                          f"RECIPE=shipped`) and pass --synth FILE (SYNTH=FILE)")
    return args


def data_args(man: dict) -> list[str]:
    """The ``jvf.data generate`` arguments that made the manifest's dataset, without the run-local ones."""
    from jvf import data

    argv = man.get("data_command")
    if not isinstance(argv, list) or argv[:4] != ["python", "-m", "jvf.data", "generate"]:
        raise RecipeError("the manifest records no jvf.data generate command")
    stored = man.get("data_config")
    if not isinstance(stored, dict) or stored.get("env") != man["env"]:
        raise RecipeError("the manifest records no data_config of its env")
    gen = next(a for a in data._parser()._actions if isinstance(a, argparse._SubParsersAction)).choices["generate"]
    recorded = _strip(_full_names([str(a) for a in argv[4:]], gen), _DROP_DATA)
    try:
        ns = data._parser().parse_args(["generate", "--env", man["env"], "--out", "-", *recorded])
    except SystemExit:
        raise RecipeError(f"the recorded data arguments no longer parse: {shlex.join(recorded)}") from None
    bad = [f for f in _DATA_FIELDS if f in stored and getattr(ns, f) is not None and getattr(ns, f) != stored[f]]
    if bad:
        raise RecipeError(f"the recorded data command differs from the dataset's config (fields: {bad})")
    args = []  # every field written out, so nothing is left to a default or to the Makefile's own flags
    for f in _DATA_FIELDS:
        if stored.get(f) is not None:
            args += ["--" + f.replace("_", "-"), str(stored[f])]
    return args


def check_data(man: dict, data_dir: str | Path) -> None:
    """Refuse a dataset in ``data_dir`` that was not made with the manifest's data config."""
    path = Path(data_dir) / "manifest.json"
    try:
        have = json.loads(path.read_text())["config"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise RecipeError(f"{path} is not a readable dataset manifest ({type(e).__name__}: {e})") from None
    want = man.get("data_config") or {}
    bad = [f for f in ("env", *_DATA_FIELDS) if f in want and have.get(f) != want[f]]
    if bad:
        raise RecipeError(f"the dataset in {data_dir} was made with another config than the shipped one (fields: "
                          + ", ".join(f"{f} {have.get(f)!r} != {want[f]!r}" for f in bad)
                          + "); remove it or pass another DATA_DIR")


def _shell_words(args: list[str]) -> list[str]:
    """The Makefile splits the printed line on spaces without removing quotes: refuse what would need them."""
    odd = [a for a in args if shlex.quote(a) != a]
    if odd:
        raise RecipeError(f"recipe arguments that a shell would need quoted: {odd}")
    return args


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m jvf.recipe", description=__doc__.split("\n")[0])
    ap.add_argument("env")
    ap.add_argument("--what", choices=("train", "data", "synth"), default="train")
    ap.add_argument("--checkpoints", default=str(CHECKPOINTS), help="the folder of shipped checkpoints")
    ap.add_argument("--check-data", default=None, metavar="DIR",
                    help="also refuse the dataset in DIR unless it was made with the shipped data config")
    ap.add_argument("--synth", default=None, metavar="FILE",
                    help="--what train: the scene file for a value stage that read synthetic scenes (checked)")
    args = ap.parse_args(argv)
    try:
        man = read_manifest(args.env, args.checkpoints)
        if args.synth is not None and args.what != "train":
            raise RecipeError("--synth is read by --what train only")
        out = _shell_words({"train": lambda: train_args(man, args.synth), "data": lambda: data_args(man),
                            "synth": lambda: synth_args(man)}[args.what]())
        if args.check_data:
            check_data(man, args.check_data)
    except RecipeError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(shlex.join(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
