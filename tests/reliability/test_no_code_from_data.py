"""Nothing executes from data: no loader uses pickle, allow_pickle=True, eval or exec anywhere in the source tree."""

from __future__ import annotations

import ast
import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[2]
PACKAGES = ("jvf", "envs", "experiments", "tests")
FORBIDDEN_MODULES = {"pickle", "cPickle", "dill", "cloudpickle", "marshal", "shelve", "joblib"}
FORBIDDEN_CALLS = {"eval", "exec", "__import__"}


def _sources():
    for pkg in PACKAGES:
        yield from (ROOT / pkg).rglob("*.py")


def _violations(path: pathlib.Path, root: pathlib.Path = ROOT) -> list[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [f"import {a.name}" for a in node.names if a.name.split(".")[0] in FORBIDDEN_MODULES]
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] in FORBIDDEN_MODULES:
            out.append(f"from {node.module} import ...")
        elif isinstance(node, ast.Call):
            f = node.func
            if isinstance(f, ast.Name) and f.id in FORBIDDEN_CALLS:
                out.append(f"{f.id}(...)")
            for kw in node.keywords:
                if kw.arg == "allow_pickle" and not (isinstance(kw.value, ast.Constant) and kw.value.value is False):
                    out.append("allow_pickle not literally False")
    return [f"{path.relative_to(root)}:{v}" for v in out]


def test_scanner_catches_violations(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("import pickle\nimport numpy as np\nnp.load('x', allow_pickle=True)\neval('1')\n")
    v = _violations(bad, tmp_path)
    assert len(v) == 3, v


def test_source_tree_is_clean():
    files = list(_sources())
    assert len(files) > 20
    bad = [v for f in files if f.name != pathlib.Path(__file__).name for v in _violations(f)]
    assert not bad, "code-from-data hazards:\n" + "\n".join(bad)
