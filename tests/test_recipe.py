"""jvf.recipe: the data and training arguments of each shipped checkpoint, read back from its manifest, and the
refusals (unknown env, unreadable manifest, stages trained by different commands, arguments that would train other
configs). No jit: only argument parsing and config comparison."""
from __future__ import annotations

import json
import os
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from jvf import data, pipeline, recipe

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = sorted(p.parent.name for p in (ROOT / "checkpoints").glob("*/manifest.json"))


@pytest.mark.parametrize("env", SHIPPED)
def test_every_shipped_recipe_rebuilds_its_configs_and_its_data_config(env):
    man = recipe.read_manifest(env)
    args = recipe.train_args(man)
    assert not {"--env", "--data", "--out", "--text-table", "--pause-after", "--no-progress"} & set(args), args
    ns = pipeline.parser().parse_args(["--env", env, "--data", "d", "--out", "o", *args])
    assert ns.config == man["config"]
    assert pipeline.config_mismatch(man["configs"], pipeline.config_from_args(ns)) == []
    dargs = recipe.data_args(man)
    dn = data._parser().parse_args(["generate", "--env", env, "--out", "o", *dargs])
    for f in recipe._DATA_FIELDS:  # written out in full: no field is left to a default
        assert f"--{f.replace('_', '-')}" in dargs and getattr(dn, f) == man["data_config"][f], f


def test_pick_recipe_is_the_width_256_pipeline():
    args = recipe.train_args(recipe.read_manifest("pick"))
    assert args[args.index("--config") + 1] == "small_w256" and "--wm-residual" in args


def test_strip_drops_run_local_options_in_both_spellings():
    argv = ["--config", "small", "--out=x", "--data", "d", "--no-progress", "--pause-after", "220", "--wm-residual",
            "--text-table=t.npz", "--value-steps", "6000"]
    assert recipe._strip(argv, recipe._DROP_TRAIN) == ["--config", "small", "--wm-residual", "--value-steps", "6000"]


def test_abbreviated_options_in_a_recorded_command_are_read_as_argparse_reads_them(tmp_path):
    man = json.loads(_copy(tmp_path).read_text())
    short = json.loads(json.dumps(man))
    for rec in short["stages"].values():  # argparse accepts unique prefixes, so a recorded command may hold them
        rec["command"] = (rec["command"].replace("--wm-residual", "--wm-resid").replace("--no-progress", "--no-prog")
                          + " --pause-a 99 --ckpt-ev=5")
    assert recipe.train_args(short) == recipe.train_args(man)  # expanded, then the run-local ones dropped
    amb = json.loads(json.dumps(man))
    for rec in amb["stages"].values():
        rec["command"] += " --wm 3"
    with pytest.raises(recipe.RecipeError, match="'--wm' is ambiguous"):
        recipe.train_args(amb)
    dat = json.loads(json.dumps(man))
    dat["data_command"] = [a.replace("--shard-episodes", "--shard-ep") for a in man["data_command"]] + ["--no-prog"]
    assert recipe.data_args(dat) == recipe.data_args(man)
    dat["data_command"] = man["data_command"] + ["--bogus"]
    with pytest.raises(recipe.RecipeError, match="'--bogus' is unknown"):
        recipe.data_args(dat)


def _scene_file(path, meta):
    """A scene file that envs.synth.load accepts (zeros; the recipe reads its meta only)."""
    import numpy as np

    from envs import synth

    n = meta["n"]
    synth.save(str(path), {"image": np.zeros((n, 4, 4, 3), np.uint8), "success": np.zeros((n, 16), bool),
                           "block_color": np.zeros((n, 3), np.int32), "bowl_color": np.zeros((n, 2), np.int32),
                           "mode": np.zeros((n,), np.int32), "own": np.zeros((n,), np.int32)}, meta)
    return path


def test_a_value_stage_that_read_synthetic_scenes_needs_a_scene_file_of_the_recorded_config(tmp_path):
    from envs import synth

    man = json.loads(_copy(tmp_path).read_text())
    assert recipe.recorded_synth(man) is None  # no shipped checkpoint read synthetic scenes
    with pytest.raises(recipe.RecipeError, match="read no synthetic scenes"):
        recipe.synth_args(man)
    meta = {"env": "pick", "split": "train", "image_size": 64, "camera": "front", "seed": 3, "n": 8, "chunk": 8,
            "ik_iters": synth.IK_ITERS, "modes": list(synth.MODES), "git_revision": "abc", "command": "old"}
    syn = json.loads(json.dumps(man))
    for rec in syn["stages"].values():
        rec["command"] += " --synth /gone/pick_synth.npz --synth-weight 1"
    syn["stages"]["value"]["synth"] = {"path": "/gone/pick_synth.npz", "sha256": "0" * 64, "scenes": 8, "meta": meta}
    syn["configs"]["fields"]["synth_weight"] = 1.0
    assert recipe.synth_args(syn) == ["--env", "pick", "--scenes", "8", "--split", "train", "--image-size", "64",
                                      "--camera", "front", "--seed", "3", "--chunk", "8"]
    with pytest.raises(recipe.RecipeError, match=r"envs\.synth --env pick --scenes 8 .* --out FILE.*SYNTH=FILE"):
        recipe.train_args(syn)  # the recorded path is run-local: never printed, a rebuilt file is asked for
    good = _scene_file(tmp_path / "good.npz", {**meta, "git_revision": "def", "command": "new"})
    args = recipe.train_args(syn, good)
    assert args[-2:] == ["--synth", str(good)] and "/gone/pick_synth.npz" not in args
    assert args[:-2] == recipe.train_args(man) + ["--synth-weight", "1"]
    other = _scene_file(tmp_path / "other.npz", {**meta, "seed": 4})
    with pytest.raises(recipe.RecipeError, match="seed 4 != 3"):
        recipe.train_args(syn, other)
    cut = tmp_path / "cut.npz"
    cut.write_bytes(good.read_bytes()[:200])
    with pytest.raises(recipe.RecipeError, match="corrupt or truncated"):
        recipe.train_args(syn, cut)
    with pytest.raises(recipe.RecipeError, match="drop --synth"):
        recipe.train_args(man, good)  # scenes the shipped checkpoint never read
    lost = json.loads(json.dumps(syn))
    del lost["stages"]["value"]["synth"]
    with pytest.raises(recipe.RecipeError, match="records no scene meta"):
        recipe.train_args(lost, good)
    (tmp_path / "pick" / "manifest.json").write_text(json.dumps(syn))
    cli = _main("pick", "--checkpoints", str(tmp_path), "--what", "synth")
    assert cli.returncode == 0 and shlex.split(cli.stdout) == recipe.synth_args(syn)
    cli = _main("pick", "--checkpoints", str(tmp_path), "--synth", str(good))
    assert cli.returncode == 0 and shlex.split(cli.stdout) == args
    assert _main("pick", "--checkpoints", str(tmp_path), "--what", "data", "--synth", str(good)).returncode == 2


def _copy(tmp_path, env="pick"):
    d = tmp_path / env
    d.mkdir(parents=True)
    shutil.copy(ROOT / "checkpoints" / env / "manifest.json", d / "manifest.json")
    return d / "manifest.json"


def _main(*argv):
    return subprocess.run([sys.executable, "-m", "jvf.recipe", *argv], capture_output=True, text=True, cwd=ROOT)


def test_cli_prints_the_recipe_and_refuses_bad_input(tmp_path):
    ok = _main("pick", "--what", "train")
    assert ok.returncode == 0 and shlex.split(ok.stdout) == recipe.train_args(recipe.read_manifest("pick"))
    bad = _main("nope")
    assert bad.returncode == 2 and "no shipped checkpoint for env 'nope'" in bad.stderr and bad.stdout == ""
    assert _main("../pick").returncode == 2
    p = _copy(tmp_path)
    p.write_text(p.read_text()[:100])  # cut short
    cut = _main("pick", "--checkpoints", str(tmp_path))
    assert cut.returncode == 2 and "not readable JSON" in cut.stderr


def test_refuses_a_recipe_that_would_train_something_else(tmp_path):
    man = json.loads(_copy(tmp_path).read_text())
    two = json.loads(json.dumps(man))
    two["stages"]["value"]["command"] += " --value-steps 7"
    with pytest.raises(recipe.RecipeError, match="different arguments.*value: .*--value-steps 7"):
        recipe.train_args(two)
    local = json.loads(json.dumps(man))  # run-local options may differ between stages
    local["stages"]["prior"]["command"] += " --ckpt-every 7 --no-progress --pause-after=99"
    assert recipe.train_args(local) == recipe.train_args(man)
    renamed = json.loads(json.dumps(man))
    for rec in renamed["stages"].values():
        rec["command"] = rec["command"].replace("small_w256", "gone")
    with pytest.raises(recipe.RecipeError, match="no longer train .*unknown config 'gone'"):
        recipe.train_args(renamed)
    other = json.loads(json.dumps(man))
    other["configs"]["fields"]["color_augment"] = 0.0  # the stored config no longer matches the command
    with pytest.raises(recipe.RecipeError, match="color_augment"):
        recipe.train_args(other)
    dat = json.loads(json.dumps(man))
    dat["data_config"]["episodes"] = 7
    with pytest.raises(recipe.RecipeError, match="episodes"):
        recipe.data_args(dat)
    with pytest.raises(recipe.RecipeError, match="no jvf.data generate"):
        recipe.data_args({**man, "data_command": ["rm", "-rf", "/"]})
    with pytest.raises(recipe.RecipeError, match="not the manifest of env"):
        p = _copy(tmp_path / "x", "place")
        (tmp_path / "x" / "pick").mkdir()
        shutil.copy(p, tmp_path / "x" / "pick" / "manifest.json")
        recipe.read_manifest("pick", tmp_path / "x")


def test_make_train_all_with_the_shipped_recipe_reads_it_and_never_writes_over_the_shipped_checkpoint(tmp_path):
    def make(*args, dry=True):
        env = {k: v for k, v in os.environ.items() if k not in ("MAKEFLAGS", "MFLAGS", "MAKELEVEL")}  # under make test
        return subprocess.run(["make", "--no-print-directory", *(["-n"] if dry else []), "train-all", *args],
                              capture_output=True, text=True, cwd=ROOT, env=env)
    r = make("ENV=pick", "RECIPE=shipped")
    assert r.returncode == 0, r.stderr
    line = [s for s in r.stdout.splitlines() if "jvf.pipeline" in s][-1]
    assert "jvf.recipe pick --what train --check-data reproduced/pick_data) || exit 2;" in line
    assert "--data reproduced/pick_data --out reproduced/pick" in line and line.endswith("$jvf_recipe")
    syn = [s for s in make("ENV=pick", "RECIPE=shipped", "SYNTH=s.npz").stdout.splitlines() if "jvf.pipeline" in s][-1]
    assert "--check-data reproduced/pick_data --synth s.npz) || exit 2;" in syn and syn.count("--synth") == 1  # checked
    scenes = make("synth-scenes", "ENV=pick", "RECIPE=shipped").stdout  # (then -n train-all, a no-op extra target)
    assert "jvf.recipe pick --what synth" in scenes and "--out reproduced/pick_synth.npz $jvf_recipe" in scenes
    plain = [s for s in make("ENV=pick").stdout.splitlines() if "jvf.pipeline" in s][-1]
    assert "jvf.recipe" not in plain and "--out checkpoints/pick" in plain and "jvf_recipe" not in plain
    bad = make("ENV=pick", "RECIPE=best")
    assert bad.returncode != 0 and "the only recipe is RECIPE=shipped" in bad.stderr
    # run for real with TRAIN=echo: the recipe's arguments reach the training command, checked against the dataset
    man = recipe.read_manifest("pick")
    good, other = tmp_path / "good", tmp_path / "other"
    for d, cfg in ((good, man["data_config"]), (other, {**man["data_config"], "seed": 9})):
        d.mkdir()
        (d / "manifest.json").write_text(json.dumps({"config": cfg}))
    ran = make("ENV=pick", "RECIPE=shipped", "TRAIN=echo", f"DATA_DIR={good}", dry=False)
    assert ran.returncode == 0, ran.stderr
    echoed = [s.split() for s in ran.stdout.splitlines() if s.startswith("--stages")]  # make also prints the command
    assert echoed == [["--stages", "encoder,world_model,prior,value", *recipe.train_args(man)]], ran.stdout
    refused = make("ENV=pick", "RECIPE=shipped", "TRAIN=echo", f"DATA_DIR={other}", dry=False)
    assert refused.returncode != 0 and "seed 9 != 0" in refused.stderr
    assert not [s for s in refused.stdout.splitlines() if s.startswith("--stages")]  # make echoes; echo never ran
    unknown = make("ENV=nope", "RECIPE=shipped", "TRAIN=echo", f"DATA_DIR={good}", dry=False)
    assert unknown.returncode != 0 and "no shipped checkpoint for env 'nope'" in unknown.stderr
