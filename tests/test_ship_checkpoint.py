"""experiments.ship_checkpoint: a device run's checkpoint tarballs become checkpoints/<env>/ with full git revisions,
and a tarball that is incomplete, cut short or from an unknown revision is refused without touching what is there."""
from __future__ import annotations

import dataclasses
import io
import json
import subprocess
import tarfile
from pathlib import Path

import numpy as np
import pytest

from experiments import ship_checkpoint as sc
from jvf import checkpoint, pipeline

REPO = Path(__file__).resolve().parents[1]


def _head(short: bool) -> str:
    args = ["git", "-C", str(REPO), "rev-parse"] + (["--short"] if short else []) + ["HEAD"]
    return subprocess.run(args, capture_output=True, text=True, check=True).stdout.strip()


def _tar(path: Path, files: dict[str, bytes]) -> None:
    with tarfile.open(path, "w") as tf:
        for name, data in files.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tf.addfile(info, io.BytesIO(data))


def _manifest(rev: str, evaluation: bool = True) -> bytes:
    man = {"env": "pick", "data_git_revision": rev,
           "stages": {s: {"git_revision": rev, "command": "python -m jvf.pipeline --env pick"} for s in pipeline.STAGES}}
    if evaluation:
        man["evaluation"] = {"provenance": {"git_revision": rev}, "world_model": {}}
    return json.dumps(man).encode()


@dataclasses.dataclass(frozen=True)
class _Cfg:
    width: int = 4


def _stage_files(root: Path, stage: int) -> dict[str, bytes]:
    """A real (tiny) checkpoint of one stage, as the tar members under gpu_checkpoints/pick/."""
    d = root / "made" / pipeline.STAGES[stage]
    checkpoint.save(str(d), 10 * (stage + 1), {"w": np.full((64, 64), stage, np.float32)}, _Cfg())
    return {f"gpu_checkpoints/pick/{p.relative_to(root / 'made')}": p.read_bytes()
            for p in sorted(d.rglob("*")) if p.is_file()}


def _device_out(tmp_path: Path, manifest: bytes, drop: str = "") -> list[str]:
    """ckpt_a.tar (manifest, encoder, world model, the data's manifest) and ckpt_b.tar cut in two parts; members
    whose name ends with ``drop`` (when given) are left out of ckpt_b."""
    a, b = tmp_path / "ckpt_a.tar", tmp_path / "ckpt_b.tar"
    _tar(a, {"gpu_checkpoints/pick/manifest.json": manifest, **_stage_files(tmp_path, 0), **_stage_files(tmp_path, 1),
             "tmp/data/pick/manifest.json": b"{}"})
    _tar(b, {k: v for k, v in {**_stage_files(tmp_path, 2), **_stage_files(tmp_path, 3)}.items()
             if not (drop and k.endswith(drop))})
    blob = b.read_bytes()
    b.unlink()
    parts = [tmp_path / "ckpt_b.tar.part-aa", tmp_path / "ckpt_b.tar.part-ab"]
    parts[0].write_bytes(blob[:len(blob) // 2])  # inside the value's params: the first part alone is cut short
    parts[1].write_bytes(blob[len(blob) // 2:])
    return [str(a)] + [str(p) for p in parts]


def test_ship_expands_revisions_joins_parts_and_replaces_the_folder(tmp_path):
    tars = _device_out(tmp_path, _manifest(_head(short=True)))
    to = tmp_path / "checkpoints"
    (to / "pick" / "stale").mkdir(parents=True)
    man = sc.ship(tars, "pick", str(to), "bash experiments/gpu_run.sh pick 8", repo=str(REPO))
    full = _head(short=False)
    got = json.loads((to / "pick" / "manifest.json").read_text())
    assert got == man
    assert got["data_git_revision"] == full and got["evaluation"]["provenance"]["git_revision"] == full
    assert {r["git_revision"] for r in got["stages"].values()} == {full}
    assert got["shipping"]["revisions_expanded"] == {_head(short=True): full}
    assert got["shipping"]["device_command"] == "bash experiments/gpu_run.sh pick 8"
    assert not (to / "pick" / "stale").exists() and not (to / "pick" / "tmp").exists()  # no stale file, no data
    for i, stage in enumerate(pipeline.STAGES):
        params, _, _ = checkpoint.load(str(to / "pick" / stage), cfg_cls=_Cfg, expected_cfg=_Cfg())
        assert checkpoint.latest_step(str(to / "pick" / stage)) == 10 * (i + 1)
        np.testing.assert_array_equal(params["w"], np.full((64, 64), i, np.float32))
    assert not (to / "pick.shipping").exists() and not (to / "pick.replaced").exists()


@pytest.mark.parametrize("case", ["no_evaluation", "unknown_revision", "cut_short", "file_missing", "other_env"])
def test_ship_refuses_and_leaves_the_shipped_folder_alone(tmp_path, case, capsys):
    rev = "0000000" if case == "unknown_revision" else _head(short=True)
    tars = _device_out(tmp_path, _manifest(rev, evaluation=case != "no_evaluation"),
                       drop="value/step_000040/params.safetensors" if case == "file_missing" else "")
    if case == "cut_short":
        tars = tars[:2]  # the last part is missing: ckpt_b is a truncated tar
    to = tmp_path / "checkpoints"
    (to / "pick").mkdir(parents=True)
    (to / "pick" / "manifest.json").write_text("old")
    env = "drawer" if case == "other_env" else "pick"
    if env == "drawer":
        (to / "drawer").mkdir()
    rc = sc.main(["--env", env, "--tars", *tars, "--device-command", "x", "--to", str(to)])
    assert rc == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ")
    want = {"no_evaluation": "evaluation", "unknown_revision": "'0000000' is not a commit",
            "cut_short": "not a readable tar", "file_missing": "incomplete checkpoint", "other_env": "no gpu_checkpoints/drawer"}[case]
    assert want in err, err
    assert (to / "pick" / "manifest.json").read_text() == "old"
    assert sorted(p.name for p in to.iterdir()) == sorted({"pick", env})  # no half-written folder left either


@pytest.mark.parametrize("name,why", [("gpu_checkpoints/pick/../../escape", "climbs out"),
                                      ("/gpu_checkpoints/pick/x", "absolute"),
                                      ("gpu_checkpoints/pick//etc/x", "not a plain path"),
                                      ("gpu_checkpoints/pick/a/./b", "not a plain path")])
def test_member_paths_that_leave_the_folder_are_refused(name, why):
    with pytest.raises(sc.ShipError, match=why):
        sc.member_path(name, "gpu_checkpoints/pick/")
    assert sc.member_path("./gpu_checkpoints/pick/value/meta.json", "gpu_checkpoints/pick/") == "value/meta.json"
    assert sc.member_path("tmp/data/pick/manifest.json", "gpu_checkpoints/pick/") is None


def test_a_link_member_or_another_envs_manifest_is_refused(tmp_path, capsys):
    tars = _device_out(tmp_path, _manifest(_head(short=True)))
    link = tmp_path / "link.tar"
    with tarfile.open(link, "w") as tf:
        info = tarfile.TarInfo("gpu_checkpoints/pick/value/evil")
        info.type, info.linkname = tarfile.SYMTYPE, "/etc/passwd"
        tf.addfile(info)
    to = tmp_path / "checkpoints"
    assert sc.main(["--env", "pick", "--tars", *tars, str(link), "--device-command", "x", "--to", str(to)]) == 2
    assert "a link or device" in capsys.readouterr().err
    other = json.loads(_manifest(_head(short=True)))
    other["env"] = "drawer"  # a drawer manifest packed under gpu_checkpoints/pick/
    tars = _device_out(tmp_path, json.dumps(other).encode())
    assert sc.main(["--env", "pick", "--tars", *tars, "--device-command", "x", "--to", str(to)]) == 2
    assert "is for env 'drawer', not 'pick'" in capsys.readouterr().err
    assert not to.exists() or list(to.iterdir()) == []


def test_parts_join_in_suffix_order_and_an_interrupted_ship_is_restored(tmp_path, monkeypatch):
    tars = _device_out(tmp_path, _manifest(_head(short=True)))
    assert sc.group_parts([tars[2], tars[0], tars[1]]) == [[tars[1], tars[2]], [tars[0]]]  # part-ab given first
    to = tmp_path / "checkpoints"
    (to / "pick.replaced").mkdir(parents=True)  # killed after `pick` was renamed away, before the new one moved in
    (to / "pick.replaced" / "manifest.json").write_text("old")
    argv = ["--env", "pick", "--tars", tars[2], tars[0], tars[1], "--device-command", "run 'a b'", "--to", str(to)]
    restored = []
    real = sc.read_members

    def spy(t, env):  # the old folder is back in place before the new one is read
        restored.append((to / "pick" / "manifest.json").read_text())
        return real(t, env)

    monkeypatch.setattr(sc, "read_members", spy)
    assert sc.main(argv) == 0
    assert restored == ["old"]
    got = json.loads((to / "pick" / "manifest.json").read_text())
    assert got["shipping"]["command"].endswith("--device-command 'run '\"'\"'a b'\"'\"'' --to " + str(to))
    assert sorted(p.name for p in to.iterdir()) == ["pick"]
