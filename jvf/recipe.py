"""The recipe of a shipped checkpoint: the data and training arguments its manifest recorded, ready to run again.

    python -m jvf.recipe pick --what train   # e.g. --config small_w256 --wm-residual --wm-rollout-steps 10 ...
    python -m jvf.recipe pick --what data    # e.g. --episodes 2048 --batch 256 --shard-episodes 256 --camera front
    make train-all ENV=pick RECIPE=shipped   # the Makefile's use: data and all four stages as shipped

The arguments come from ``checkpoints/<env>/manifest.json``: the stages' ``python -m jvf.pipeline`` command (the same
for every stage apart from ``--pause-after``) and ``data_command``. What only says where things live or how a run
reports (``--env``, ``--data``, ``--out``, ``--text-table``, ``--stages``, ``--no-progress``, ``--pause-after``,
``--ckpt-every``, ``--log-fraction``, ``--log-dir``, ``--force``) is left out; everything that changes what is trained
is kept, a ``--budget`` too. The printed training arguments are checked to rebuild exactly the manifest's stored
configs through ``jvf.pipeline``'s own parser, and the data arguments its ``data_config``, so a recipe that would
train something else is refused rather than printed.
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
               "--no-progress": False, "--pause-after": True, "--ckpt-every": True}
_DROP_DATA = {"--env": True, "--out": True, "--no-progress": False, "--log-fraction": True, "--log-dir": True,
              "--force": False}
_DATA_FIELDS = ("episodes", "split", "source", "expert_noise", "batch", "steps", "image_size", "camera", "seed",
                "shard_episodes")


class RecipeError(ValueError):
    pass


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


def train_args(man: dict) -> list[str]:
    """The ``jvf.pipeline`` arguments that trained the manifest's stages, without the run-local ones."""
    from jvf import pipeline

    try:
        commands = {re.sub(r" --pause-after \S+", "", rec["command"]) for rec in man["stages"].values()}
    except (KeyError, TypeError, AttributeError):
        raise RecipeError("the manifest records no stage commands") from None
    if len(commands) != 1:
        raise RecipeError(f"the stages were trained by {len(commands)} different commands; no single recipe")
    argv = shlex.split(commands.pop())
    if argv[:3] != ["python", "-m", "jvf.pipeline"]:
        raise RecipeError(f"the stage command is not a jvf.pipeline command: {argv[:3]}")
    args = _strip(argv[3:], _DROP_TRAIN)
    try:  # the check: these arguments rebuild the stored configs exactly
        ns = pipeline.parser().parse_args(["--env", man["env"], "--data", "-", "--out", "-", *args])
        cfg = pipeline.config_from_args(ns)
    except SystemExit:
        raise RecipeError(f"the recorded arguments no longer parse: {shlex.join(args)}") from None
    bad = pipeline.config_mismatch(man.get("configs", {}), cfg)
    if bad:
        raise RecipeError(f"the recorded arguments would train other configs than the manifest's (fields: {bad})")
    return args


def data_args(man: dict) -> list[str]:
    """The ``jvf.data generate`` arguments that made the manifest's dataset, without the run-local ones."""
    from jvf import data

    argv = man.get("data_command")
    if not isinstance(argv, list) or argv[:4] != ["python", "-m", "jvf.data", "generate"]:
        raise RecipeError("the manifest records no jvf.data generate command")
    args = _strip([str(a) for a in argv[4:]], _DROP_DATA)
    try:
        ns = data._parser().parse_args(["generate", "--env", man["env"], "--out", "-", *args])
    except SystemExit:
        raise RecipeError(f"the recorded data arguments no longer parse: {shlex.join(args)}") from None
    stored = man.get("data_config") or {}
    bad = [f for f in _DATA_FIELDS if f in stored and getattr(ns, f) is not None and getattr(ns, f) != stored[f]]
    if bad:
        raise RecipeError(f"the recorded data arguments differ from the dataset's config (fields: {bad})")
    return args


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m jvf.recipe", description=__doc__.split("\n")[0])
    ap.add_argument("env")
    ap.add_argument("--what", choices=("train", "data"), default="train")
    ap.add_argument("--checkpoints", default=str(CHECKPOINTS), help="the folder of shipped checkpoints")
    args = ap.parse_args(argv)
    try:
        man = read_manifest(args.env, args.checkpoints)
        out = train_args(man) if args.what == "train" else data_args(man)
    except RecipeError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(shlex.join(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
