"""Helpers shared by experiment and benchmark scripts: provenance for result files."""

from __future__ import annotations

import json
import os

from jvf.logs import provenance  # noqa: F401  (re-exported: experiments import it from here)


def markdown_head(title: str, res: dict) -> list[str]:
    """The first lines of a result's markdown: its title, then the command that made it (``res["provenance"]``)."""
    return [f"# {title}", "", f"`{res['provenance']['command']}`", ""]


def scored_on(res: dict) -> str:
    """What a result was scored on: "held-out episodes" of its ``data``, or all episodes of its ``eval_data``."""
    return "held-out episodes" if res["eval_data"] == res["data"] else f"all episodes of `{res['eval_data']}`"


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
