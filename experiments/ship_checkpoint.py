"""Install a checkpoint that a device run brought back (``experiments/gpu_run.sh``'s ``ckpt_a.tar`` and
``ckpt_b.tar.part-*``) as the shipped default ``checkpoints/<env>/``.

    python -m experiments.ship_checkpoint --env pick --tars OUT/ckpt_a.tar OUT/ckpt_b.tar.part-aa \
        --device-command "<the run command>" [--to checkpoints]

What it does, and nothing else:
- reads the tar members under ``gpu_checkpoints/<env>/`` (the parts of ``ckpt_b`` are concatenated in the order of
  their suffixes, as ``split`` named them); any other member (the data's manifest) is left out, and a member that is
  a link, absolute, climbs out of the folder or would be written outside it is refused;
- refuses a manifest that lacks any stage or the offline ``evaluation`` (``jvf.evaluate --update-manifest``), or is
  for another env, and a stage whose latest step is missing a file or has one cut short (``jvf.checkpoint.verify_files``);
- expands each git revision the manifest records (the device's ``JVF_GIT_REV``, often abbreviated) to its full
  40-digit form with ``git rev-parse`` in this checkout, and refuses one this checkout does not know;
- records ``shipping``: the device command, the revisions as recorded and as expanded, this command and its revision;
- replaces ``<to>/<env>/`` atomically: the new folder is written beside it, then the old one is renamed away and the
  new one into place, so an interruption leaves either the old or the new checkpoint, never a mixture (a ship killed
  between the two renames leaves only ``<env>.replaced``; the next ship puts it back before it starts).
"""
from __future__ import annotations

import argparse
import io
import json
import os
import posixpath
import re
import shlex
import shutil
import subprocess
import sys
import tarfile
from pathlib import Path

from jvf import checkpoint, pipeline
from jvf.logs import git_revision

FULL = re.compile(r"^[0-9a-f]{40}$")


class ShipError(ValueError):
    pass


def expand_revision(rev: str, repo: str = ".") -> str:
    """``rev`` (full or abbreviated) as the 40-digit commit id this checkout knows, else ShipError."""
    if FULL.match(rev or ""):
        return rev
    if not re.match(r"^[0-9a-f]{7,39}$", rev or ""):
        raise ShipError(f"git revision {rev!r} is not a commit id")
    out = subprocess.run(["git", "-C", repo, "rev-parse", "--verify", "--quiet", f"{rev}^{{commit}}"],
                         capture_output=True, text=True, check=False)
    full = out.stdout.strip()
    if out.returncode != 0 or not FULL.match(full):
        raise ShipError(f"git revision {rev!r} is not a commit of this checkout")
    return full


def group_parts(tars: list[str]) -> list[list[str]]:
    """The tar files as groups to concatenate: ``X.part-aa``, ``X.part-ab``, ... (any order given) form one group,
    sorted by suffix as ``split`` named them; any other file is a group of its own."""
    groups: dict[str, list[str]] = {}
    for t in tars:
        base = t.rsplit(".part-", 1)[0] if ".part-" in os.path.basename(t) else t
        groups.setdefault(base, []).append(t)
    return [sorted(g) for g in groups.values()]


def member_path(name: str, prefix: str) -> str | None:
    """The path under ``prefix`` of tar member ``name`` (one leading ``./`` allowed), None if it lies elsewhere;
    ShipError for an absolute name, a ``..`` part or an empty relative part (``prefix//etc/x``)."""
    if name.startswith("/") or ".." in name.split("/"):
        raise ShipError(f"refusing member {name!r} (absolute or climbs out of the folder)")
    name = name[2:] if name.startswith("./") else name
    if not name.startswith(prefix):
        return None
    rel = name[len(prefix):]
    if not rel or rel.startswith("/") or posixpath.normpath(rel) != rel:
        raise ShipError(f"refusing member {name!r} (not a plain path inside the folder)")
    return rel


def read_members(tars: list[str], env: str) -> dict[str, bytes]:
    """{path under ``gpu_checkpoints/<env>/``: bytes} from the tar files (``.part-*`` files of one tar joined)."""
    prefix = f"gpu_checkpoints/{env}/"
    files: dict[str, bytes] = {}
    for group in group_parts(tars):
        blob = b"".join(Path(p).read_bytes() for p in group)
        try:
            with tarfile.open(fileobj=io.BytesIO(blob)) as tf:
                for m in tf.getmembers():
                    if m.isdir():
                        continue
                    try:
                        rel = member_path(m.name, prefix)
                    except ShipError as e:
                        raise ShipError(f"{group[0]}: {e}") from None
                    if rel is None:
                        continue
                    if not m.isfile():
                        raise ShipError(f"{group[0]}: refusing member {m.name!r} (a link or device, not a plain file)")
                    files[rel] = tf.extractfile(m).read()
        except tarfile.TarError as e:
            raise ShipError(f"{group[0]}: not a readable tar ({e}); a part missing or cut short?") from None
    return files


def _restore_interrupted(dest: str, old: str) -> None:
    """A ship killed between its two renames leaves ``<env>.replaced`` and no ``<env>``: put the old one back."""
    if not os.path.exists(dest) and os.path.isdir(old):
        os.replace(old, dest)
        print(f"[jvf] restored {dest} from {old} (an earlier ship was interrupted)")


def ship(tars: list[str], env: str, to: str, device_command: str, repo: str = ".", argv: list[str] | None = None) -> dict:
    dest = os.path.join(to, env)
    new, old = dest + ".shipping", dest + ".replaced"
    _restore_interrupted(dest, old)
    files = read_members(tars, env)
    if pipeline.MANIFEST not in files:
        raise ShipError(f"no gpu_checkpoints/{env}/{pipeline.MANIFEST} in {tars}")
    man = json.loads(files[pipeline.MANIFEST])
    if man.get("env") != env:
        raise ShipError(f"the manifest is for env {man.get('env')!r}, not {env!r}")
    missing = [s for s in pipeline.STAGES if s not in man.get("stages", {})]
    if missing or "evaluation" not in man:
        raise ShipError(f"the manifest lacks {missing + ([] if 'evaluation' in man else ['evaluation'])}: "
                        "a shipped checkpoint carries every stage and its offline evaluation")
    recorded, places = {}, [("data_git_revision", man)]
    places += [("git_revision", man["stages"][s]) for s in pipeline.STAGES]
    places += [("git_revision", man["evaluation"]["provenance"])]
    for key, rec in places:
        rev = rec[key]
        rec[key] = recorded.setdefault(rev, expand_revision(rev, repo))
    man["shipping"] = {"device_command": device_command, "revisions_expanded": recorded,
                       "command": shlex.join(["python", "-m", "experiments.ship_checkpoint", *(argv or [])]),
                       "git_revision": git_revision()}
    files[pipeline.MANIFEST] = (json.dumps(man, indent=1) + "\n").encode()

    shutil.rmtree(new, ignore_errors=True)
    try:  # any failure (a part missing, a full disk, Ctrl-C) removes the half-written folder and leaves <env>/ alone
        root = os.path.realpath(new)
        for rel, data in sorted(files.items()):
            path = os.path.join(new, rel)
            os.makedirs(os.path.dirname(path), exist_ok=True)
            if os.path.commonpath([root, os.path.realpath(path)]) != root:
                raise ShipError(f"refusing member {rel!r}: it would be written outside {new}")
            with open(path, "wb") as f:
                f.write(data)
        for stage in pipeline.STAGES:  # every stage's latest step is there, each file at its recorded size and digest
            try:
                checkpoint.verify_files(os.path.join(new, stage))
            except checkpoint.CheckpointError as e:
                raise ShipError(f"incomplete checkpoint in {tars}: {e}") from None
    except BaseException:
        shutil.rmtree(new, ignore_errors=True)
        raise
    shutil.rmtree(old, ignore_errors=True)
    if os.path.exists(dest):
        os.replace(dest, old)
    os.replace(new, dest)
    shutil.rmtree(old, ignore_errors=True)
    print(f"[jvf] shipped {len(files)} files to {dest}; revisions {recorded}")
    return man


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--env", required=True)
    ap.add_argument("--tars", nargs="+", required=True, help="ckpt_a.tar ckpt_b.tar.part-aa [part-ab ...]")
    ap.add_argument("--device-command", required=True, help="the device command that trained and evaluated it")
    ap.add_argument("--to", default="checkpoints")
    a = ap.parse_args(argv)
    try:
        ship(a.tars, a.env, a.to, a.device_command, argv=list(argv if argv is not None else sys.argv[1:]))
    except (ShipError, OSError, json.JSONDecodeError, KeyError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
