"""Every shipped checkpoint directory (``checkpoints/<env>/``) is complete, loads against the config its manifest
names, and carries its provenance: the data and training commands, git revisions, per-stage metrics and the offline
evaluation. No jit: the params are read and their shapes checked against the config's init."""
from __future__ import annotations

import json
import re
import shlex
from pathlib import Path

import jax
import numpy as np
import pytest

from jvf import checkpoint, pipeline
from jvf import encoder, flow, value, world_model

INIT = {"encoder": encoder.init, "world_model": world_model.init, "prior": flow.init, "value": value.init}

ROOT = Path(__file__).resolve().parents[1] / "checkpoints"
SHIPPED = sorted(p.parent.name for p in ROOT.glob(f"*/{pipeline.MANIFEST}"))
REV = re.compile(r"^[0-9a-f]{40}$")


def test_drawer_is_shipped():
    assert "drawer" in SHIPPED, SHIPPED  # `python -m jvf.plan --env drawer` relies on it


@pytest.mark.parametrize("env", SHIPPED)
def test_shipped_manifest_and_stages(env):
    d = ROOT / env
    man = json.loads((d / pipeline.MANIFEST).read_text())
    assert man["env"] == env and man["format"] == "jvf.pipeline/1"
    # the stages' training command, read back through jvf.pipeline's own command line, trains exactly the stored
    # configs: the named config plus that command's overrides (e.g. --wm-residual, --value-steps)
    # (--pause-after only says when a bounded call saves and exits; the next call, which may pass another limit,
    # continues the stage bit-identically, so it is left out of the comparison)
    commands = {re.sub(r" --pause-after \S+", "", rec["command"]) for rec in man["stages"].values()}
    assert len(commands) == 1, commands
    argv = shlex.split(commands.pop())
    assert argv[:3] == ["python", "-m", "jvf.pipeline"] and "--config" in argv, argv
    assert argv[argv.index("--config") + 1] == man["config"]
    cfg = pipeline.config_from_args(pipeline.parser().parse_args(argv[3:]))
    assert pipeline.config_mismatch(man["configs"], cfg) == [], "manifest configs differ from its command's config"
    assert man["data_command"][:4] == ["python", "-m", "jvf.data", "generate"] and env in man["data_command"]
    assert REV.match(man["data_git_revision"]) and man["data_counts"]["episodes"] > 0
    for stage in pipeline.STAGES:
        rec = man["stages"][stage]
        assert REV.match(rec["git_revision"]) and rec["command"].startswith("python -m jvf.pipeline")
        assert f"--env {env}" in rec["command"]
        assert rec["metrics"]["steps_done"] > 0 and all(np.isfinite(v) for v in rec["metrics"].values()
                                                        if isinstance(v, (int, float)))
        expected = pipeline.STAGE_CFG[stage][1](cfg)
        like = jax.eval_shape(lambda k: INIT[stage](k, expected), jax.random.key(0))  # shapes only, no compute
        # raises CheckpointError naming any config field, tensor, shape or dtype that differs
        params, got, _ = checkpoint.load(str(d / stage), cfg_cls=pipeline.STAGE_CFG[stage][0], expected_cfg=expected,
                                         like=like)
        assert got == expected
        assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree_util.tree_leaves(params)), stage
    ev = man["evaluation"]
    assert ev["provenance"]["git_revision"] and {"world_model", "probe", "value", "prior"} <= set(ev)


BASELINES = sorted((p.parent.parent.name, p.parent.name) for stage in ("align", "policy")
                   for p in ROOT.glob(f"*/{stage}/latest"))


@pytest.mark.parametrize("env,stage", BASELINES)
def test_shipped_baseline_checkpoints(env, stage):
    """A shipped B2 aligner (align/) or B3 policy (policy/) loads, has the shapes its config's init gives, was
    trained by its module's command at a recorded revision on the data of the env's manifest, and says how it did."""
    from jvf import align, policy

    d = ROOT / env
    man = json.loads((d / pipeline.MANIFEST).read_text())
    mod, init = {"align": (align, align.init), "policy": (policy, flow.init)}[stage]
    params, cfg = mod.load(d)
    like = jax.eval_shape(lambda k: init(k, cfg), jax.random.key(0))
    assert jax.tree_util.tree_structure(params) == jax.tree_util.tree_structure(like)
    assert all(np.shape(a) == b.shape for a, b in zip(jax.tree_util.tree_leaves(params),
                                                       jax.tree_util.tree_leaves(like)))
    meta = checkpoint.read_meta(str(d / stage))
    prov = meta["extra"]["provenance"]
    assert prov["command"].startswith(f"python -m jvf.{stage} train --ckpt checkpoints/{env}")
    assert REV.match(prov["git_revision"]) and meta["extra"]["data_digest"] == man["data_digest"]
    assert meta["extra"]["train_episodes"] == man["train_episodes"]
    assert np.isfinite(meta["metrics"]["train"]["loss"]) and "heldout" in meta["metrics"]
