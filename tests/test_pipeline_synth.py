"""Synthetic scenes in the value stage (jvf.pipeline --synth, envs.synth's scene files), on the tiny session run.

The scene files here are written by ``envs.synth.save`` with random frames and hand-set labels, so no simulator
program compiles; ``tests/test_synth_scenes.py`` checks the generator itself against the envs' predicate."""
from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import synth
from jvf import pipeline
from jvf import value as value_mod
from test_value_objectives import _frozen_copy  # encoder and world model only, no manifest


def fake_scenes(path, n=24, hw=16, env="drawer", camera="front", seed=0, split="train"):
    """A scene file of n random frames; scene k succeeds at instruction k % 17 (none when it is 16)."""
    rng = np.random.default_rng(seed)
    own = (np.arange(n) % 17).astype(np.int32)
    own[own == 16] = -1
    success = np.zeros((n, 16), bool)
    success[own >= 0, own[own >= 0]] = True
    scenes = {"image": rng.integers(0, 256, (n, hw, hw, 3), dtype=np.uint8), "success": success,
              "block_color": np.tile(np.arange(3, dtype=np.int32), (n, 1)),
              "bowl_color": np.tile(np.array([3, 4], np.int32), (n, 1)),
              "mode": np.zeros(n, np.int32), "own": own}
    synth.save(str(path), scenes, {"env": env, "image_size": hw, "camera": camera, "split": split, "n": n,
                                   "command": "test"})
    return path


def _embed(texts):  # a deterministic stand-in for MiniLM: one unit vector per text, from its bytes
    out = []
    for t in texts:
        v = np.random.default_rng(list(t.encode()) or [0]).normal(size=8)
        out.append(v / np.linalg.norm(v))
    return np.asarray(out, np.float32)


def test_scene_files_round_trip_and_refuse_bad_input(tmp_path):
    p = fake_scenes(tmp_path / "s.npz", n=5)
    scenes, meta = synth.load(str(p))
    assert meta["format"] == synth.FORMAT and meta["env"] == "drawer" and scenes["image"].shape == (5, 16, 16, 3)
    assert "meta" not in scenes
    before = p.read_bytes()
    with pytest.raises(synth.SynthError, match="exists"):  # never replaced
        fake_scenes(p, n=3)
    assert p.read_bytes() == before
    with pytest.raises(synth.SynthError, match="no scene file"):
        synth.load(str(tmp_path / "missing.npz"))
    (tmp_path / "cut.npz").write_bytes(before[: len(before) // 2])
    with pytest.raises(synth.SynthError, match="corrupt or truncated"):
        synth.load(str(tmp_path / "cut.npz"))
    np.savez(tmp_path / "plain.npz", image=scenes["image"])
    with pytest.raises(synth.SynthError, match="no readable meta"):
        synth.load(str(tmp_path / "plain.npz"))
    bad = dict(scenes, success=scenes["success"][:, :4])
    synth.save(str(tmp_path / "shape.npz"), bad, {"env": "drawer"})
    with pytest.raises(synth.SynthError, match="'success'"):
        synth.load(str(tmp_path / "shape.npz"))
    synth.save(str(tmp_path / "u16.npz"), dict(scenes, image=scenes["image"].astype(np.uint16)), {"env": "drawer"})
    with pytest.raises(synth.SynthError, match="'image'"):  # frames are uint8, or they would be mis-scaled
        synth.load(str(tmp_path / "u16.npz"))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cut.npz", "plain.npz", "s.npz", "shape.npz", "u16.npz"]
    with pytest.raises(SystemExit):  # an unknown env is refused before anything compiles or is written
        synth.main(["--env", "nope", "--scenes", "4", "--out", str(tmp_path / "x.npz")])
    with pytest.raises(SystemExit):
        synth.main(["--env", "pick", "--scenes", "4", "--out", str(p)])  # exists
    assert not (tmp_path / "x.npz").exists() and p.read_bytes() == before


def test_synth_value_loss_is_bce_plus_listwise_over_the_scene_texts():
    """Two scenes of other colours and labels, two phrasings: the loss must equal the two terms computed by hand from
    render_text's embeddings of each drawn scene's 16 instructions in each drawn phrasing (the draws replayed from
    the same key)."""
    from envs import language as env_lang
    from envs.tasks import ALL_SPECS, TASK_NAMES

    vcfg = value_mod.ValueConfig(num_tokens=4, token_dim=8, text_dim=8, width=16, heads=2, num_queries=2,
                                 head_hidden=16, action_embed=4, ensemble_size=3)
    params = value_mod.init(jax.random.key(0), vcfg)
    table = pipeline.phrasing_table(_embed)[..., :2, :]  # [4, C, C, 2, 8]: train phrasings 0 and 1
    bc, wc = np.array([[5, 1, 2], [0, 4, 3]]), np.array([[3, 0], [1, 2]])
    y = np.zeros((2, 16), np.float32)
    y[0, 7], y[1, 12] = 1.0, 1.0
    z = jax.random.normal(jax.random.key(1), (2, 4, 8))
    syn = {"z": z, "spec": jnp.asarray(pipeline.text_specs(bc, wc)), "y": jnp.asarray(y)}
    n, key = 6, jax.random.key(2)
    # jitted (one program each) rather than op by op: eager dispatch compiles every primitive separately
    loss_fn = jax.jit(pipeline.synth_value_loss, static_argnums=(1, 5))
    loss, m = loss_fn(params, vcfg, syn, jnp.asarray(table), key, n)
    k_i, k_p = jax.random.split(key)  # the draws synth_value_loss makes
    idx = np.asarray(jax.random.randint(k_i, (n,), 0, 2))
    ph = np.asarray(jax.random.randint(k_p, (n, 16), 0, 2))
    assert len(set(idx.tolist())) == 2 and len(set(ph.ravel().tolist())) == 2  # both scenes, both phrasings drawn
    c = np.zeros((n, 16, 8), np.float32)
    for r in range(n):
        e = idx[r]
        for j, (task, a, b) in enumerate(ALL_SPECS):  # the scene's instruction j, as the envs phrase it
            name = TASK_NAMES[task]
            ca = 0 if name == "drawer" else int(bc[e, a])
            cb = int(wc[e, b]) if name == "place" else int(bc[e, b]) if name == "stack" else 0
            c[r, j] = _embed([env_lang.render_text(name, ca, cb, phrasing=int(ph[r, j]))])[0]
    zz, yy = z[idx], jnp.asarray(y[idx])
    want_bce = jax.jit(value_mod.bce_loss, static_argnums=1)(
        params, vcfg, {"z": jnp.repeat(zz, 16, 0), "c": jnp.asarray(c.reshape(-1, 8)), "y": yy.reshape(-1)})
    want_lw = jax.jit(value_mod.v_listwise_loss, static_argnums=1)(params, vcfg, {"z": zz, "c": jnp.asarray(c),
                                                                                   "y": yy})
    np.testing.assert_allclose(float(m["synth_bce"]), float(want_bce), rtol=1e-5)
    np.testing.assert_allclose(float(m["synth_listwise"]), float(want_lw), rtol=1e-5)
    np.testing.assert_allclose(float(loss), float(want_bce + want_lw), rtol=1e-5)
    g = jax.jit(jax.grad(lambda p: pipeline.synth_value_loss(p, vcfg, syn, jnp.asarray(table), key, n)[0]))(params)
    assert float(sum(jnp.abs(x).sum() for x in jax.tree_util.tree_leaves(g))) > 0


def test_a_paused_value_stage_resumes_only_with_its_scenes(tmp_path):
    state = tmp_path / "value" / pipeline.TRAIN_STATE
    info = {"sha256": "a" * 64}
    pipeline._check_synth_resume(state, tmp_path, info, 1.0)  # fresh: recorded
    assert json.loads((state / pipeline.SYNTH_SOURCE).read_text()) == {"sha256": "a" * 64, "weight": 1.0}
    from jvf import checkpoint

    vcfg = value_mod.ValueConfig(num_tokens=4, token_dim=8, text_dim=8)
    checkpoint.save(str(state), 5, {"w": np.zeros(2, np.float32)}, vcfg)  # as a pause leaves it
    pipeline._check_synth_resume(state, tmp_path, info, 1.0)  # the same scenes and weight: fine
    for other, w in ((None, 0.0), ({"sha256": "b" * 64}, 1.0), (info, 2.0)):
        with pytest.raises(pipeline.PipelineError, match="paused value stage"):
            pipeline._check_synth_resume(state, tmp_path, other, w)


def test_value_stage_trains_on_synthetic_scenes_and_records_them(tiny_run, tmp_path):
    ds, out, cfg, _ = tiny_run
    scenes = fake_scenes(tmp_path / "s.npz", n=40)
    dst = _frozen_copy(out, tmp_path / "k")
    cfg_s = pipeline.dataclasses.replace(cfg, synth_weight=1.0, synth_batch=4)
    man = pipeline.run("drawer", ds, dst, cfg_s, stages=["value"], progress=False, command="test", synth=scenes)
    rec = man["stages"]["value"]["synth"]
    assert rec["scenes"] == 40 and rec["sha256"] == synth.file_digest(str(scenes)) and rec["meta"]["env"] == "drawer"
    log = json.loads((dst / "value" / "train_log.json").read_text())
    row = log[-1] if isinstance(log, list) else log
    assert "synth_bce" in json.dumps(row)
    met = man["stages"]["value"]["metrics"]
    assert np.isfinite(met["loss"]) and 0 < met["synth_bce"] < 10 and met["synth_listwise"] > 0
    # the loss the stage minimised is the data's bce_rank plus the scenes' term, at weight 1
    np.testing.assert_allclose(met["loss"], met["bce"] + cfg.rank_weight * met["v_rank"] + met["synth_bce"]
                               + met["synth_listwise"], rtol=1e-5)
    assert not (dst / "value" / pipeline.TRAIN_STATE).exists()  # cleared with the finished stage
    assert "synth" not in pipeline._read_manifest(out)["stages"]["value"]


def test_synthetic_scenes_that_do_not_fit_are_refused_before_training(tiny_run, tmp_path):
    ds, out, cfg, _ = tiny_run
    cfg_s = pipeline.dataclasses.replace(cfg, synth_weight=1.0)
    cases = [(fake_scenes(tmp_path / "px.npz", hw=8), cfg_s, "image_size"),
             (fake_scenes(tmp_path / "env.npz", env="pick"), cfg_s, "'env'"),
             (fake_scenes(tmp_path / "cam.npz", camera="near"), cfg_s, "camera"),
             (fake_scenes(tmp_path / "split.npz", split="heldout_color"), cfg_s, "split"),
             (fake_scenes(tmp_path / "ok.npz"), cfg, "synth-weight"),  # given, but the config would not read them
             (None, cfg_s, "--synth FILE"),
             (fake_scenes(tmp_path / "td.npz"), pipeline.dataclasses.replace(cfg_s, value_objective="td"), "BCE")]
    for i, (path, c, msg) in enumerate(cases):
        dst = _frozen_copy(out, tmp_path / f"k{i}")
        with pytest.raises(pipeline.PipelineError, match=msg):
            pipeline.run("drawer", ds, dst, c, stages=["value"], progress=False, command="test", synth=path)
        assert not pipeline.stage_done(dst, "value") and not (dst / "value").exists()
    cut = tmp_path / "cut.npz"
    cut.write_bytes((tmp_path / "ok.npz").read_bytes()[:500])
    dst = _frozen_copy(out, tmp_path / "cli")
    argv = ["--env", "drawer", "--data", str(ds), "--out", str(dst), "--config", "tiny", "--stages", "value",
            "--no-progress"]
    assert pipeline.main(argv + ["--synth", str(cut)]) == 2  # corrupt: a clear error, exit 2, nothing written
    assert pipeline.main(argv + ["--synth", str(tmp_path / "ok.npz"), "--synth-weight", "0"]) == 2
    assert pipeline.main(argv + ["--synth-batch", "4"]) == 2  # needs --synth
    assert pipeline.main(argv + ["--synth-weight", "1"]) == 2  # so does the weight
    assert not (dst / pipeline.MANIFEST).exists() and not (dst / "value").exists()


def test_small_w256_is_small_with_256_wide_tokens_everywhere():
    s, w = pipeline.get_config("small"), pipeline.get_config("small_w256")
    assert w.encoder == pipeline.dataclasses.replace(s.encoder, width=256)
    assert (w.wm.embed_dim, w.flow.z_dim, w.value.token_dim) == (256, 256, 256)
    assert (w.wm.width, w.flow.width, w.value.width, w.jepa.pred_width) == (s.wm.width, s.flow.width, s.value.width,
                                                                          s.jepa.pred_width)
    assert w.encoder_train == s.encoder_train and w.value_train == s.value_train
