"""Install a checkpoint that a device run brought back (``experiments/gpu_run.sh``'s ``ckpt_a.tar`` and
``ckpt_b.tar.part-*``) as the shipped default ``checkpoints/<env>/``.

    python -m experiments.ship_checkpoint --env pick --tars OUT/ckpt_a.tar OUT/ckpt_b.tar.part-aa \
        --device-command "<the run command>" [--to checkpoints]

What it does, and nothing else:
- reads the tar members under ``gpu_checkpoints/<env>/`` (the parts of ``ckpt_b`` are concatenated in the given
  order, as ``split`` cut them); any other member (the data's manifest) is left out, and a member that is a link,
  absolute or climbs out of the folder is refused;
- refuses a manifest that lacks any stage or the offline ``evaluation`` (``jvf.evaluate --update-manifest``), or is
  for another env, and a stage whose latest step is missing a file or has one cut short (``jvf.checkpoint.verify_files``);
- expands each git revision the manifest records (the device's ``JVF_GIT_REV``, often abbreviated) to its full
  40-digit form with ``git rev-parse`` in this checkout, and refuses one this checkout does not know;
- records ``shipping``: the device command, the revisions as recorded and as expanded, this command and its revision;
- replaces ``<to>/<env>/`` atomically: the new folder is written beside it, then the old one is renamed away and the
  new one into place, so an interruption leaves either the old or the new checkpoint, never a mixture.
"""
from __future__ import annotations

import argparse
import io
import json
import os
import re
import shutil
import subprocess
import sys
import tarfile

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


def read_members(tars: list[str], env: str) -> dict[str, bytes]:
    """{path under ``gpu_checkpoints/<env>/``: bytes} from the tar files (consecutive ``.part-*`` files joined)."""
    groups: list[list[str]] = []
    for t in tars:
        if ".part-" in os.path.basename(t) and groups and ".part-" in os.path.basename(groups[-1][0]):
            groups[-1].append(t)
        else:
            groups.append([t])
    prefix = f"gpu_checkpoints/{env}/"
    files: dict[str, bytes] = {}
    for group in groups:
        blob = b"".join(open(p, "rb").read() for p in group)
        try:
            with tarfile.open(fileobj=io.BytesIO(blob)) as tf:
                for m in tf.getmembers():
                    name = m.name.lstrip("./")
                    if m.isdir() or not name.startswith(prefix):
                        continue
                    rel = name[len(prefix):]
                    if not m.isfile() or m.name.startswith("/") or ".." in rel.split("/"):
                        raise ShipError(f"{group[0]}: refusing member {m.name!r} (not a plain file inside the folder)")
                    files[rel] = tf.extractfile(m).read()
        except tarfile.TarError as e:
            raise ShipError(f"{group[0]}: not a readable tar ({e}); a part missing or cut short?") from None
    return files


def ship(tars: list[str], env: str, to: str, device_command: str, repo: str = ".") -> dict:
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
                       "command": "python -m experiments.ship_checkpoint " + " ".join(sys.argv[1:]),
                       "git_revision": git_revision()}
    files[pipeline.MANIFEST] = (json.dumps(man, indent=1) + "\n").encode()

    dest = os.path.join(to, env)
    new, old = dest + ".shipping", dest + ".replaced"
    shutil.rmtree(new, ignore_errors=True)
    for rel, data in sorted(files.items()):
        path = os.path.join(new, rel)
        os.makedirs(os.path.dirname(path), exist_ok=True)
        with open(path, "wb") as f:
            f.write(data)
    try:  # every stage's latest step is there, with each file at its recorded size and digest (a part missing?)
        for stage in pipeline.STAGES:
            checkpoint.verify_files(os.path.join(new, stage))
    except checkpoint.CheckpointError as e:
        shutil.rmtree(new, ignore_errors=True)
        raise ShipError(f"incomplete checkpoint in {tars}: {e}") from None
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
        ship(a.tars, a.env, a.to, a.device_command)
    except (ShipError, OSError, json.JSONDecodeError, KeyError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
