"""``python -m jvf.plan --env drawer``: closed-loop language-conditioned planning with the shipped checkpoints.

Status: the command-line boundary (argument validation, instruction checks, checkpoint discovery) is in place; the
planners and MPC loop (issue "Planners and MPC") and the shipped checkpoints under ``checkpoints/<env>/`` are not
yet. Until they land, the command validates its input and then stops with a clear message and exit code 2 — it
never pretends to plan.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

PLANNERS = ("cem", "cem-image", "select", "guided")
EXIT_USAGE, EXIT_MISSING = 2, 2
CHECKPOINT_ROOT = Path(__file__).resolve().parent.parent / "checkpoints"


class PlanError(Exception):
    """Bad input or a missing artefact; the message says what to do."""


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m jvf.plan", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="drawer", help="drawer | pick | place | stack")
    ap.add_argument("--instruction", default=None, help="any text (default: the episode's own instruction)")
    ap.add_argument("--planner", default="select", help="|".join(PLANNERS))
    ap.add_argument("--episodes", type=int, default=1)
    ap.add_argument("--split", default="train")
    ap.add_argument("--K", type=int, default=64)
    ap.add_argument("--H", type=int, default=10)
    ap.add_argument("--h", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--checkpoints", default=None, help="folder holding <env>/ (default: the shipped checkpoints/)")
    ap.add_argument("--log", default=None, help="MCAP log path (default: runs/plan-<env>-<seed>.mcap)")
    ap.add_argument("--video", default=None, help="export the camera stream (.gif or .mp4)")
    ap.add_argument("--device", default=None, help="cpu | gpu (default: JAX's default backend)")
    ap.add_argument("--force", action="store_true", help="overwrite an existing log")
    return ap


def validate(args) -> None:
    import envs
    from envs import splits

    if args.env not in envs.ENV_NAMES:
        raise PlanError(f"unknown env {args.env!r}; known envs: {', '.join(envs.ENV_NAMES)}")
    if args.planner not in PLANNERS:
        raise PlanError(f"unknown planner {args.planner!r}; known planners: {', '.join(PLANNERS)}")
    known_splits = tuple(splits.SPLITS) + ("heldout_paraphrase",)
    if args.split not in known_splits:
        raise PlanError(f"unknown split {args.split!r}; known splits: {', '.join(known_splits)}")
    for name, lo in (("episodes", 1), ("K", 1), ("H", 1), ("h", 1)):
        if getattr(args, name) < lo:
            raise PlanError(f"--{name} must be >= {lo}, got {getattr(args, name)}")
    if args.h > args.H:
        raise PlanError(f"--h ({args.h}) cannot exceed the chunk horizon --H ({args.H})")
    if args.instruction is not None:
        from jvf.language import InstructionError, validate_instruction

        try:
            args.instruction = validate_instruction(args.instruction)
        except InstructionError as e:
            raise PlanError(f"bad --instruction: {e}") from None
    if args.log is not None and os.path.exists(args.log) and not args.force:
        raise PlanError(f"log {args.log} already exists; pass --force to overwrite it")
    if args.device not in (None, "cpu", "gpu", "cuda"):
        raise PlanError(f"unknown --device {args.device!r}; use cpu or gpu")


def find_checkpoints(args) -> Path:
    root = Path(args.checkpoints) if args.checkpoints else CHECKPOINT_ROOT
    d = root / args.env
    if not (d / "manifest.json").is_file():
        raise PlanError(
            f"no checkpoints for env {args.env!r} in {d} (expected manifest.json with the world model, flow prior "
            "and value function). jvf does not ship trained checkpoints yet: the planners, MPC loop and "
            "`make train-all` are still being built (see the open issues).")
    return d


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    try:
        validate(args)
        find_checkpoints(args)
    except PlanError as e:
        print(f"jvf.plan: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    print("jvf.plan: error: the planners are not implemented yet", file=sys.stderr)
    return EXIT_MISSING


if __name__ == "__main__":
    sys.exit(main())
