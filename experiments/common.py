"""Helpers shared by experiment and benchmark scripts: provenance for result files."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from jvf.logs import provenance  # noqa: F401  (re-exported: experiments import it from here)


def markdown_head(title: str, res: dict) -> list[str]:
    """The first lines of a result's markdown: its title, then the command that made it (``res["provenance"]``)."""
    return [f"# {title}", "", f"`{res['provenance']['command']}`", ""]


def scored_on(res: dict) -> str:
    """What a result was scored on: "held-out episodes" of its ``data``, or all episodes of its ``eval_data``."""
    return "held-out episodes" if res["eval_data"] == res["data"] else f"all episodes of `{res['eval_data']}`"


def closed_loop_results(folder, pattern: str, name_re, planner_of) -> list:
    """``experiments.closed_loop`` JSONs in ``folder`` (a Path) whose names (glob ``pattern``) match ``name_re``.

    planner_of(match) names the planner whose result each file must hold. -> [(match, whole document, that planner's
    result)], sorted by file name. Raises ValueError naming a file that is not such a result."""
    out = []
    for path in sorted(folder.glob(pattern)):
        m = name_re.match(path.name)
        if not m:
            continue
        planner = planner_of(m)
        try:
            doc = json.loads(path.read_text())
            res = doc["results"][planner]
            int(res["successes"]), int(res["episodes"])
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise ValueError(f"{path}: not a closed_loop result of planner {planner!r} ({e})") from None
        out.append((m, doc, res))
    return out


def folder_table_main(argv, prog: str, doc: str, load, table) -> int:
    """The CLI of a table script: ``prog FOLDER`` prints ``table(load(Path(FOLDER)))``; a ValueError from either
    (no result files, a file that is not one) is printed as an error. -> the exit code (0, or 2)."""
    ap = argparse.ArgumentParser(prog=prog, description=doc.split("\n")[0])
    ap.add_argument("folder")
    folder = Path(ap.parse_args(argv).folder)
    try:
        print(table(load(folder)))
        return 0
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


def write_json(path: str, payload: dict) -> None:
    """Write JSON atomically (temp file + rename), creating the folder."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(payload, f, indent=1)
    os.replace(tmp, path)
    print(f"[jvf] wrote {path}")


def write_json_and_markdown(path: str, payload: dict, markdown: str) -> None:
    """``write_json(path, payload)``, then the markdown table beside it (same name, ``.md``, atomic) and on stdout."""
    from pathlib import Path

    from jvf import checkpoint

    write_json(path, payload)
    md = str(Path(path).with_suffix(".md"))
    checkpoint.atomic_write(md, markdown.encode())
    print(f"[jvf] wrote {md}")
    print(markdown)


def link_agent_dir(ckpt, replaced: dict, dst, note: dict | None = None):
    """A checkpoint dir for ``--ckpt`` (``jvf.mpc.load_agent``): the stages of ``ckpt``, each a symlink, except those
    in ``replaced`` ({stage: dir}), linked to another dir; a manifest carrying the camera the encoder was trained on,
    where each stage came from and ``note``. -> dst (a Path)."""
    from pathlib import Path

    from jvf import checkpoint, pipeline

    ckpt, dst = Path(ckpt), Path(dst)
    unknown = sorted(set(replaced) - set(pipeline.STAGES))
    if unknown:
        raise ValueError(f"unknown stage(s) {unknown}; stages: {', '.join(pipeline.STAGES)}")
    dst.mkdir(parents=True, exist_ok=True)
    for stage in pipeline.STAGES:
        link = dst / stage
        if link.is_symlink():
            link.unlink()
        link.symlink_to(Path(replaced.get(stage, ckpt / stage)).resolve(), target_is_directory=True)
    src_manifest = pipeline._read_manifest(ckpt)
    man = {"copied_from": str(ckpt), **{f"{s}_from": str(d) for s, d in replaced.items()},
           "data_config": src_manifest.get("data_config") or {"camera": "front"}, **(note or {})}
    checkpoint.atomic_write(str(dst / pipeline.MANIFEST), json.dumps(man, indent=1).encode())
    return dst
