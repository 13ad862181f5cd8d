"""The training pipeline, the offline metrics and the plan CLI end to end, on a synthetic dataset with tiny configs.

One session-scoped tiny training run feeds every test here (compiled once); the plan CLI test compiles the MPC
program once more (MJX step + renderer + planner) and checks the log it writes.
"""
from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from jvf import checkpoint, evaluate, language, pipeline


def test_every_stage_writes_a_checkpoint_and_the_manifest(tiny_run):
    ds, out, cfg, manifest = tiny_run
    for stage in pipeline.STAGES:
        assert checkpoint.latest_step(str(out / stage)) == getattr(cfg, {"encoder": "encoder_train",
                                                                          "world_model": "wm_train",
                                                                          "prior": "prior_train",
                                                                          "value": "value_train"}[stage]).steps
        m = manifest["stages"][stage]["metrics"]
        assert all(np.isfinite(v) for v in m.values())
        log = json.loads((out / stage / "train_log.json").read_text())
        assert log and log[-1]["step"] == m["steps_done"] and np.isfinite(log[-1]["loss"])
        assert (out / stage / "loss.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    on_disk = json.loads((out / pipeline.MANIFEST).read_text())
    assert on_disk["config"] == "tiny" and on_disk["env"] == "drawer"
    assert on_disk["train_episodes"] == [0, 7] and on_disk["heldout_episodes"] == [7, 8]
    assert set(on_disk["stages"]) == set(pipeline.STAGES)
    assert on_disk["data_digest"]


def test_finished_stages_are_skipped_and_weights_kept(tiny_run, tmp_path):
    ds, out, cfg, _ = tiny_run
    copy = tmp_path / "drawer"
    shutil.copytree(out, copy)
    before = {s: (copy / s / "latest").read_text() for s in pipeline.STAGES}
    p0, _ = pipeline.load_stage(copy, "value")
    pipeline.run("drawer", ds, copy, cfg, progress=False)
    assert {s: (copy / s / "latest").read_text() for s in pipeline.STAGES} == before
    p1, _ = pipeline.load_stage(copy, "value")
    assert all(np.array_equal(a, b) for a, b in zip(jax_leaves(p0), jax_leaves(p1)))


def jax_leaves(tree):
    import jax

    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


def test_pipeline_refuses_wrong_inputs(tiny_run, tmp_path):
    ds, out, cfg, _ = tiny_run
    with pytest.raises(pipeline.PipelineError, match="env 'drawer', not 'pick'"):
        pipeline.run("pick", ds, tmp_path / "x", cfg, progress=False)
    with pytest.raises(pipeline.PipelineError, match="16px but config 'default' expects 64px"):
        pipeline.run("drawer", ds, tmp_path / "y", pipeline.get_config("default"), progress=False)
    with pytest.raises(pipeline.PipelineError, match="unknown stage"):
        pipeline.run("drawer", ds, tmp_path / "z", cfg, stages=["encoder", "decoder"], progress=False)
    with pytest.raises(pipeline.PipelineError, match="other settings"):
        pipeline.run("drawer", ds, out, dataclasses.replace(cfg, seed=1), progress=False)
    with pytest.raises(pipeline.PipelineError, match="unknown config"):
        pipeline.get_config("huge")
    assert pipeline.main(["--env", "drawer", "--data", str(tmp_path / "none"), "--out", str(tmp_path / "o"),
                          "--config", "tiny"]) == 2
    assert pipeline.main(["--env", "drawer", "--data", str(ds), "--out", str(tmp_path / "k"), "--config", "tiny",
                          "--wm-rollout-steps", "0"]) == 2
    assert not (tmp_path / "k").exists()


def test_corrupt_stage_checkpoint_is_named(tiny_run, tmp_path):
    _, out, cfg, _ = tiny_run
    copy = tmp_path / "drawer"
    shutil.copytree(out, copy)
    step_dir = copy / "prior" / (copy / "prior" / "latest").read_text().strip()
    f = step_dir / checkpoint.PARAMS_FILE
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0xFF
    f.write_bytes(bytes(data))
    with pytest.raises(checkpoint.CheckpointError, match="params.safetensors"):
        pipeline.load_stage(copy, "prior")
    with pytest.raises(checkpoint.CheckpointError):
        pipeline.load_stage(copy, "world_model", expected_cfg=cfg.wm.__class__(grid=(4, 4), embed_dim=32, width=48,
                                                                               depth=1, heads=2))


def test_offline_metrics_run_on_heldout(tiny_run):
    ds, out, cfg, _ = tiny_run
    res = evaluate.evaluate(str(out), str(ds), what=("wm", "probe", "value", "prior", "value_train"))
    assert res["heldout_episodes"] == 1 and res["heldout_fraction"] == cfg.heldout_fraction
    assert res["same_data_as_training"] is True
    for enc_name in ("trained", "random"):
        probe = res["probe"][enc_name]
        assert set(probe) == {"ee_xyz", "gripper", "blocks_xyz_by_index", "drawer", "blocks_xyz_by_color"}
        assert all(v is None or np.isfinite(v) for v in probe.values())
    with pytest.raises(ValueError, match="heldout_fraction"):
        evaluate.evaluate(str(out), str(ds), what=("probe",), heldout_fraction=1.0)
    fit = res["value_train_episodes"]  # training episodes, real latents only
    assert fit["episodes"] >= 1 and fit["states"] > 0 and "auc_imagined" not in fit
    h1 = res["world_model"]["h1"]
    assert h1["model_l1"] > 0 and h1["copy_last_l1"] >= 0
    assert 0.0 <= res["prior"]["flow_steps"]["10"]["in_bounds"] <= 1.0
    assert res["value"]["states"] > 0


def test_statistics_against_hand_computed_cases():
    # AUC: 3 positives, 2 negatives; pairs won: (0.9 > 0.1, 0.9 > 0.4), (0.8 > both), (0.3 > 0.1) -> 5 of 6.
    assert evaluate.auc(np.array([0.9, 0.8, 0.3, 0.1, 0.4]), np.array([1, 1, 1, 0, 0])) == pytest.approx(5 / 6)
    assert evaluate.auc(np.array([1.0, 1.0]), np.array([1, 0])) == pytest.approx(0.5)  # a tie counts half
    assert np.isnan(evaluate.auc(np.array([1.0, 2.0]), np.array([1, 1])))
    assert evaluate.spearman(np.arange(5), np.arange(5) ** 3) == pytest.approx(1.0)
    assert evaluate.spearman(np.arange(5), -np.arange(5)) == pytest.approx(-1.0)
    lo, hi = evaluate.wilson(8, 8)
    assert lo == pytest.approx(0.6756, abs=1e-3) and hi == pytest.approx(1.0)
    assert all(0.0 <= b <= 1.0 for k in range(6) for b in evaluate.wilson(k, 5))  # 0/5 gave -2.8e-17 before
    assert evaluate.wilson(0, 5)[0] == 0.0 and evaluate.wilson(0, 5)[1] == pytest.approx(0.4345, abs=1e-3)
    x = np.random.default_rng(0).normal(size=(200, 5))
    y = x @ np.array([[1.0], [2.0], [0.0], [-1.0], [0.5]])
    assert evaluate.ridge_r2(x[:150], y[:150], x[150:], y[150:], lam=1e-6)[0] == pytest.approx(1.0, abs=1e-4)


def test_probe_lambda_is_cross_validated_over_episodes():
    """The probe's ridge lambda comes from folds of whole episodes: a clean linear target keeps a small lambda and
    R^2 ~ 1; a target that is constant per episode, with features that only fingerprint the episode (so a small
    lambda memorises layouts), gets the largest lambda and an R^2 near 0 instead of a strongly negative one."""
    rng = np.random.default_rng(0)
    M, F = 400, 600  # the memorising case has F > M (dual form); the clean case uses 20 features (primal)
    x = rng.normal(size=(M + 200, F))
    groups = np.repeat(np.arange(30), 20)  # 30 episodes of 20 frames
    clean = x[:, :3] @ np.array([[1.0], [2.0], [-1.0]])
    fp = rng.normal(size=(30, F)) * 3.0
    x_mem = x * 0.1 + fp[groups]  # each episode's frames share a fingerprint
    layout = rng.normal(size=(30, 1))[groups]  # the target: constant per episode, unrelated to the fingerprint
    fits = evaluate.ridge_r2_cv(x[:M, :20], {"clean": clean[:M]}, groups[:M], x[M:, :20], {"clean": clean[M:]})
    assert fits["clean"][1] <= 1e-1 and fits["clean"][0][0] > 0.95
    fits = evaluate.ridge_r2_cv(x_mem[:M], {"layout": layout[:M]}, groups[:M], x_mem[M:], {"layout": layout[M:]})
    fixed = evaluate.ridge_r2(x_mem[:M], layout[:M], x_mem[M:], layout[M:], lam=1e-3)[0]
    assert fits["layout"][1] == max(evaluate.RIDGE_LAMBDAS)
    assert fits["layout"][0][0] > fixed and fits["layout"][0][0] > -0.3
    # The primal (F <= M) and dual (F > M) forms agree: the same problem padded with all-zero feature columns.
    xs, xt, yn = x[:M, :50], x[M:, :50], clean[:M] + rng.normal(size=(M, 1))
    primal = evaluate.ridge_r2(xs, yn, xt, clean[M:], lam=0.1)
    dual = evaluate.ridge_r2(np.pad(xs, ((0, 0), (0, 400))), yn, np.pad(xt, ((0, 0), (0, 400))), clean[M:], lam=0.1)
    assert dual == pytest.approx(primal, abs=1e-8)


def test_blocks_by_color_keys_positions_by_what_the_frame_shows():
    """The colour-keyed probe target: the xyz of the block of colour c, wherever that block sits in the index order,
    and 'absent' for scenes without c. Features that encode block positions by colour give R^2 ~ 1 on it, while the
    by-index target (the colour -> index map is shuffled per episode) is not recoverable from the same features."""
    objects = np.array([[1, 1, 1, 2, 2, 2, 3, 3, 3, 0.5], [4, 4, 4, 5, 5, 5, 6, 6, 6, 0.0]], np.float64)
    colors = np.array([[7, 0, 2], [2, 7, 5]])
    got = evaluate.blocks_by_color(objects, colors)
    assert sorted(got) == [0, 2, 5, 7]
    np.testing.assert_array_equal(got[7][0], [True, True])
    np.testing.assert_array_equal(got[7][1], [[1, 1, 1], [5, 5, 5]])
    np.testing.assert_array_equal(got[2][1], [[3, 3, 3], [4, 4, 4]])
    np.testing.assert_array_equal(got[0][0], [True, False])
    np.testing.assert_array_equal(got[0][1], [[2, 2, 2], [0, 0, 0]])
    # Synthetic frames: 3 of 4 colours per episode in shuffled index order; the features hold each colour's xyz.
    rng = np.random.default_rng(0)
    E, T, n_col = 60, 10, 4
    ep = np.repeat(np.arange(E), T)
    col = np.stack([rng.permutation(n_col)[:3] for _ in range(E)])[ep]  # [M, 3]
    pos = rng.uniform(-1, 1, (len(ep), 3, 3))
    feats = np.zeros((len(ep), n_col * 3))
    for j in range(3):
        feats[np.arange(len(ep))[:, None], 3 * col[:, j:j + 1] + np.arange(3)] = pos[:, j]
    feats += 0.01 * rng.normal(size=feats.shape)
    obj = np.concatenate([pos.reshape(-1, 9), np.zeros((len(ep), 1))], 1)
    tr, te = ep < 45, ep >= 45
    by_col = evaluate.blocks_by_color(obj, col)
    for c in range(n_col):
        m = by_col[c][0]
        r2, _ = evaluate.ridge_r2_cv(feats[tr & m], {"xyz": by_col[c][1][tr & m]}, ep[tr & m], feats[te & m],
                                     {"xyz": by_col[c][1][te & m]})["xyz"]
        assert r2.min() > 0.99
    r2_idx, _ = evaluate.ridge_r2_cv(feats[tr], {"xyz": obj[tr, :9]}, ep[tr], feats[te], {"xyz": obj[te, :9]})["xyz"]
    assert r2_idx.mean() < 0.5


def test_colour_permutation_rows_say_the_new_colours():
    """PERM_TEXT_ROWS against the oracle: the scene's 16 texts rendered afresh from the permuted block colours."""
    from envs import language as lang
    from envs.tasks import ALL_SPECS, TASK_NAMES

    def texts(bcol, wcol):  # one phrasing per task, so that rows differ only by what they name
        return [lang.render_text(TASK_NAMES[t], bcol[a], wcol[b] if TASK_NAMES[t] == "place" else bcol[b], phrasing=3)
                for t, a, b in ALL_SPECS]

    perms, rows = pipeline.BLOCK_PERMS, pipeline.PERM_TEXT_ROWS
    assert perms.shape == (6, 3) and rows.shape == (6, 16)
    np.testing.assert_array_equal(perms[0], [0, 1, 2])
    np.testing.assert_array_equal(rows[0], np.arange(16))
    assert len({tuple(r) for r in rows}) == 6 and all(sorted(r) == list(range(16)) for r in rows)
    bcol, wcol = np.array([4, 0, 2]), np.array([5, 1])
    old = texts(bcol, wcol)
    for sig, row in zip(perms, rows):
        assert [old[r] for r in row] == texts(bcol[sig], wcol)


def test_frames_at_repaints_the_blocks_of_permuted_episodes():
    """color_augmented + frames_at on frames shaded like the renderer (clip(albedo * shade)): block pixels come back
    in the permuted colours under the same shade, other pixels and identity episodes untouched, texts permuted."""
    import jax
    import jax.numpy as jnp

    from envs.splits import COLOR_RGB

    rng = np.random.default_rng(0)
    E, T, hw = 6, 3, 8
    cols = np.stack([rng.permutation(6)[:3] for _ in range(E)]).astype(np.int32)  # [E, 3]
    seg = rng.integers(0, 4, size=(E, T, hw, hw)).astype(np.uint8)
    shade = rng.uniform(0.4, 1.3, size=(E, T, hw, hw))
    albedo = np.where((seg > 0)[..., None], COLOR_RGB[cols[np.arange(E)[:, None, None, None],
                                                           np.maximum(seg.astype(int) - 1, 0)]], 0.5)
    img = (np.clip(albedo * shade[..., None], 0, 1) * 255 + 0.5).astype(np.uint8)  # [E, T, hw, hw, 3]
    text = rng.normal(size=(E, 16, 4)).astype(np.float32)
    data = {"images": jnp.asarray(img), "block_seg": jnp.asarray(seg), "block_colors": jnp.asarray(cols),
            "text": jnp.asarray(text)}
    assert pipeline.frames_at(data, jnp.array([1]), jnp.array([2])).shape == (1, hw, hw, 3)
    with pytest.raises(pipeline.PipelineError, match="block masks"):
        pipeline.color_augmented({k: v for k, v in data.items() if k != "block_seg"}, jax.random.key(0), 1.0)
    aug = pipeline.color_augmented(data, jax.random.key(1), 1.0)
    perm = np.asarray(aug["color_perm"])
    assert (perm > 0).all()  # prob 1: every episode permuted (never the identity)
    np.testing.assert_array_equal(np.asarray(aug["text"]), text[np.arange(E)[:, None], pipeline.PERM_TEXT_ROWS[perm]])
    ep, t = np.repeat(np.arange(E), T), np.tile(np.arange(T), E)
    got = np.asarray(pipeline.frames_at(aug, jnp.asarray(ep), jnp.asarray(t)))  # [E T, hw, hw, 3]
    new_cols = np.take_along_axis(cols, pipeline.BLOCK_PERMS[perm], axis=1)  # [E, 3]
    new_albedo = np.where((seg > 0)[..., None], COLOR_RGB[new_cols[np.arange(E)[:, None, None, None],
                                                                   np.maximum(seg.astype(int) - 1, 0)]], 0.5)
    want = (np.clip(new_albedo * shade[..., None], 0, 1) * 255 + 0.5).astype(np.uint8).reshape(got.shape)
    err = np.abs(got.astype(int) - want.astype(int))
    assert err.max() <= 6 and err.mean() < 0.5, (err.max(), err.mean())
    off = (seg == 0).reshape(-1, hw, hw)
    np.testing.assert_array_equal(got[off], img.reshape(got.shape)[off])
    assert (got != img.reshape(got.shape)).any()
    none = pipeline.color_augmented(data, jax.random.key(1), 0.0)
    assert (np.asarray(none["color_perm"]) == 0).all()
    np.testing.assert_array_equal(np.asarray(pipeline.frames_at(none, jnp.asarray(ep), jnp.asarray(t))),
                                  img.reshape(got.shape))


def test_palette_colour_augment_draws_new_colours_and_rerenders_the_texts():
    """palette_color_augmented against render_text and recolor_blocks' oracle: with p = 1 each episode's blocks take
    3 distinct palette colours, each text reads as the generator would have written it for them (in the phrasing it
    was recorded in; bowls and the drawer unchanged), and frames_at paints those colours; with p = 0 nothing moves."""
    import jax
    import jax.numpy as jnp

    from envs import language as lang
    from envs.splits import COLOR_RGB
    from envs.tasks import ALL_SPECS, TASK_NAMES

    vocab: dict[str, np.ndarray] = {}

    def embed(texts):  # a fake, injective text embedding (no MiniLM needed)
        return np.stack([vocab.setdefault(t, np.random.default_rng(len(vocab)).normal(size=8).astype(np.float32))
                         for t in texts])

    rng = np.random.default_rng(3)
    E, T, hw = 8, 2, 6
    bcol = np.stack([rng.permutation(6)[:3] for _ in range(E)]).astype(np.int32)
    wcol = np.stack([rng.permutation(6)[:2] for _ in range(E)]).astype(np.int32)
    ph = rng.integers(0, 20, size=(E, 16)).astype(np.int32)
    spec = pipeline.text_specs(bcol, wcol)

    def rendered(cols):  # [E][16] the texts of the scene with block colours cols, phrasings ph
        return [[lang.render_text(TASK_NAMES[t], cols[e, a], wcol[e, b] if TASK_NAMES[t] == "place" else cols[e, b],
                                  phrasing=int(ph[e, r])) for r, (t, a, b) in enumerate(ALL_SPECS)] for e in range(E)]

    seg = rng.integers(0, 4, size=(E, T, hw, hw)).astype(np.uint8)
    shade = rng.uniform(0.4, 1.3, size=(E, T, hw, hw))  # frames shaded like the renderer: clip(albedo * shade)
    albedo = np.where((seg > 0)[..., None], COLOR_RGB[bcol[np.arange(E)[:, None, None, None],
                                                           np.maximum(seg.astype(int) - 1, 0)]], 0.5)
    img = (np.clip(albedo * shade[..., None], 0, 1) * 255 + 0.5).astype(np.uint8)  # [E, T, hw, hw, 3]
    data = {"images": jnp.asarray(img), "block_seg": jnp.asarray(seg), "block_colors": jnp.asarray(bcol),
            "text": jnp.asarray(np.stack([embed(row) for row in rendered(bcol)])), "text_spec": jnp.asarray(spec),
            "text_table": jnp.asarray(pipeline.phrasing_table(embed)), "palette": jnp.arange(6, dtype=jnp.int32)}
    with pytest.raises(pipeline.PipelineError, match="train phrasing"):
        pipeline.palette_color_augmented(data, jax.random.key(0), 1.0)
    data["text_phrasing"] = jnp.asarray(ph)
    aug = pipeline.palette_color_augmented(data, jax.random.key(1), 1.0)
    new = np.asarray(aug["color_new"])
    assert new.shape == (E, 3) and all(len(set(r)) == 3 for r in new) and (new < 6).all()
    assert (new != bcol).any(1).sum() >= E - 1  # (an unchanged draw is possible, but not for most)
    by_vec = {v.tobytes(): t for t, v in vocab.items()}
    got = np.asarray(aug["text"])
    assert [[by_vec[got[e, r].tobytes()] for r in range(16)] for e in range(E)] == rendered(new)
    np.testing.assert_array_equal(np.asarray(aug["text_spec"]), pipeline.text_specs(new, wcol))
    ep, t = np.repeat(np.arange(E), T), np.tile(np.arange(T), E)
    got = np.asarray(pipeline.frames_at(aug, jnp.asarray(ep), jnp.asarray(t))).reshape(img.shape)
    new_albedo = np.where((seg > 0)[..., None], COLOR_RGB[new[np.arange(E)[:, None, None, None],
                                                              np.maximum(seg.astype(int) - 1, 0)]], 0.5)
    want = (np.clip(new_albedo * shade[..., None], 0, 1) * 255 + 0.5).astype(np.uint8)
    err = np.abs(got.astype(int) - want.astype(int))
    assert err.max() <= 6 and err.mean() < 0.5, (err.max(), err.mean())
    np.testing.assert_array_equal(got[seg == 0], img[seg == 0])
    none = pipeline.palette_color_augmented(data, jax.random.key(1), 0.0)
    np.testing.assert_array_equal(np.asarray(none["color_new"]), bcol)
    np.testing.assert_array_equal(np.asarray(none["text"]), np.asarray(data["text"]))
    with pytest.raises(pipeline.PipelineError, match="color_augment_mode"):
        dataclasses.replace(pipeline.get_config("tiny"), color_augment_mode="shuffle")


def _random_frames(seed: int, E: int, T: int, hw: int):
    """-> (uint8 [E, T, hw, hw, 3] random frames, the device-data dict frames_at reads: images, valid)."""
    import jax.numpy as jnp

    img = np.random.default_rng(seed).integers(0, 256, size=(E, T, hw, hw, 3)).astype(np.uint8)
    return img, {"images": jnp.asarray(img), "valid": jnp.full((E,), T - 1, jnp.int32)}


def test_shift_augment_translates_every_frame_of_an_episode_alike():
    """shift_augmented + frames_at against numpy's edge padding: each episode's frames move by its own (dy, dx)."""
    import jax
    import jax.numpy as jnp

    E, T, hw, s = 5, 3, 12, 3
    img, data = _random_frames(2, E, T, hw)
    aug = pipeline.shift_augmented(data, jax.random.key(4), s)
    sh = np.asarray(aug["shift"])
    assert sh.shape == (E, 2) and np.abs(sh).max() <= s and (sh != 0).any()
    ep, t = np.repeat(np.arange(E), T), np.tile(np.arange(T), E)
    got = np.asarray(pipeline.frames_at(aug, jnp.asarray(ep), jnp.asarray(t))).reshape(img.shape)
    for e in range(E):
        dy, dx = sh[e]
        padded = np.pad(img[e], ((0, 0), (s, s), (s, s), (0, 0)), mode="edge")
        want = padded[:, s - dy: s - dy + hw, s - dx: s - dx + hw]
        np.testing.assert_array_equal(got[e], want)
    with pytest.raises(pipeline.PipelineError, match="shift_augment"):
        dataclasses.replace(pipeline.get_config("tiny"), shift_augment=-1)


def test_light_augment_scales_every_frame_of_an_episode_alike():
    """light_augmented + frames_at against numpy: each episode's frames are multiplied by its own gain (brightness
    times a small per-channel tint, within the stated bounds), rounded and clipped; 2-d (ep, t) index arrays work."""
    import jax
    import jax.numpy as jnp

    E, T, hw, a = 6, 4, 8, 0.4
    img, data = _random_frames(3, E, T, hw)
    aug = pipeline.light_augmented(data, jax.random.key(5), a)
    g = np.asarray(aug["light_gain"])
    assert g.shape == (E, 3)
    lo, hi = (1 - a) * (1 - a / 4), (1 + a) * (1 + a / 4)
    assert (g >= lo - 1e-6).all() and (g <= hi + 1e-6).all() and g.std() > 0.05
    ratio = g / g.mean(1, keepdims=True)  # the tint: channels of one episode differ by at most (1+a/4)/(1-a/4)
    assert ratio.max() / ratio.min() <= (1 + a / 4) / (1 - a / 4) * (1 + 1e-6)
    ep, t = np.repeat(np.arange(E), T).reshape(E, T), np.tile(np.arange(T), E).reshape(E, T)
    got = np.asarray(pipeline.frames_at(aug, jnp.asarray(ep), jnp.asarray(t)))  # [E, T, hw, hw, 3]
    want = np.clip(np.round(img.astype(np.float32) * g[:, None, None, None, :]), 0, 255).astype(np.uint8)
    np.testing.assert_array_equal(got, want)
    off = pipeline.frames_at(data, jnp.asarray(ep), jnp.asarray(t))
    np.testing.assert_array_equal(np.asarray(off), img)
    for bad in (-0.1, 1.0):
        with pytest.raises(pipeline.PipelineError, match="light_augment"):
            dataclasses.replace(pipeline.get_config("tiny"), light_augment=bad)


def test_paraphrase_augment_rephrases_the_same_instruction():
    """text_specs against the texts a dataset records, and paraphrase_augmented against render_text: with p = 1
    every text becomes the embedding of its own spec in some train phrasing; with p = 0 nothing changes."""
    import jax
    import jax.numpy as jnp

    from envs import language as lang
    from envs.tasks import ALL_SPECS, TASK_NAMES

    vocab: dict[str, np.ndarray] = {}

    def embed(texts):  # a fake, injective text embedding (no MiniLM needed)
        return np.stack([vocab.setdefault(t, np.random.default_rng(len(vocab)).normal(size=8).astype(np.float32)) for t in texts])

    bcol, wcol = np.array([[4, 0, 2], [1, 3, 5]]), np.array([[5, 1], [0, 2]])
    spec = pipeline.text_specs(bcol, wcol)  # [2, 16, 3]
    for e in range(2):
        for r, (task, a, b) in enumerate(ALL_SPECS):
            name = TASK_NAMES[task]
            want_b = wcol[e, b] if name == "place" else bcol[e, b]
            assert lang.render_text(name, *spec[e, r, 1:], phrasing=5) == \
                lang.render_text(name, bcol[e, a], want_b, phrasing=5)
    table = pipeline.phrasing_table(embed)  # [4, C, C, P, 8]
    P = table.shape[3]
    assert P == max(len(lang.phrasings(t, "train")) for t in TASK_NAMES)
    held_out = {lang.render_text(t, 0, 1, phrasing=k, split="heldout_paraphrase") for t in TASK_NAMES
                for k in range(len(lang.phrasings(t, "heldout_paraphrase")))}
    rec = [[lang.render_text(TASK_NAMES[t], *spec[e, r, 1:], phrasing=0) for r, (t, _, _) in enumerate(ALL_SPECS)]
           for e in range(2)]
    data = {"text": jnp.asarray(np.stack([embed(row) for row in rec])), "text_spec": jnp.asarray(spec),
            "text_table": jnp.asarray(table)}
    got = np.asarray(pipeline.paraphrase_augmented(data, jax.random.key(0), 1.0)["text"])
    by_vec = {v.tobytes(): t for t, v in vocab.items()}
    changed = 0
    for e in range(2):
        for r, (t, _, _) in enumerate(ALL_SPECS):
            text = by_vec[got[e, r].tobytes()]
            options = {lang.render_text(TASK_NAMES[t], *spec[e, r, 1:], phrasing=k) for k in range(P)}
            assert text in options and text not in held_out
            changed += text != rec[e][r]
    assert changed > 16
    np.testing.assert_array_equal(np.asarray(pipeline.paraphrase_augmented(data, jax.random.key(0), 0.0)["text"]),
                                  np.asarray(data["text"]))
    with pytest.raises(pipeline.PipelineError, match="phrasing table"):
        pipeline.paraphrase_augmented({"text": data["text"]}, jax.random.key(0), 1.0)


def test_text_table_round_trip(tmp_path):
    texts = ["open the drawer", "pick up the red block"]
    enc = language.default_encoder()
    path = tmp_path / "t.npz"
    vecs = enc.embed(texts)
    np.savez_compressed(path, format=np.asarray(language.TEXT_TABLE_FORMAT), texts=np.asarray(texts),
                        embeddings=vecs.astype(np.float16))
    tab = language.TextTable(path)
    assert np.abs(tab.embed(texts[::-1]) - vecs[::-1]).max() < 1e-3
    with pytest.raises(language.InstructionError, match="not in the text table"):
        tab.embed(["stack the blue block on the green block"])
    (tmp_path / "bad.npz").write_bytes(b"junk")
    with pytest.raises(language.LanguageModelError, match="unreadable"):
        language.TextTable(tmp_path / "bad.npz")


def test_time_budget_counts_training_not_the_compiling_first_step():
    """The budget's clock starts after the first (compiling) step: a slow first step does not eat it, slow training
    steps do, and the metrics report the first step's time."""
    import time
    from types import SimpleNamespace

    import jax.numpy as jnp

    def make_step(first_s, rest_s):
        def step(state, batch):
            time.sleep(first_s if state.step == 0 else rest_s)
            return SimpleNamespace(step=state.step + 1), {"loss": jnp.float32(state.step)}
        return step

    start = SimpleNamespace(step=0)
    # a 1 s first step, then fast steps: all 30 steps run within a 0.5 s budget
    _, m, _ = pipeline._loop("t", make_step(1.0, 0.0), start, None, 30, log_every=10, progress=False, log=[],
                             max_seconds=0.5)
    assert m["steps_done"] == 30 and m["first_step_seconds"] >= 1.0, m
    # 0.1 s training steps: the budget stops the run at the first check past 0.5 s (checks every 10 steps)
    _, m, _ = pipeline._loop("t", make_step(0.0, 0.1), start, None, 30, log_every=10, progress=False, log=[],
                             max_seconds=0.5)
    assert m["steps_done"] == 10, m


def test_pause_after_saves_state_and_the_same_command_continues_bit_identically(tiny_run, tmp_path):
    """--pause-after: the running stage saves its full training state and stops (exit code 3 from the CLI); running
    again continues from it, and the finished encoder equals one trained without pauses."""
    from safetensors.numpy import load_file

    ds, _, _, _ = tiny_run
    cfg = pipeline.get_config("tiny", encoder_train=25)
    whole, paused = tmp_path / "whole", tmp_path / "paused"
    pipeline.run("drawer", ds, whole, cfg, stages=["encoder"], progress=False, command="test")
    # the deadline has passed at once; the check runs every 10 steps
    with pytest.raises(pipeline.Paused, match="paused at step 10/25"):
        pipeline.run("drawer", ds, paused, cfg, stages=["encoder"], progress=False, command="test", pause_after=0.0)
    assert checkpoint.latest_step(str(paused / "encoder" / pipeline.TRAIN_STATE)) == 10
    rc = pipeline.main(["--env", "drawer", "--data", str(ds), "--out", str(paused), "--config", "tiny",
                        "--stages", "encoder", "--encoder-steps", "25", "--pause-after", "0", "--no-progress"])
    assert rc == 3 and checkpoint.latest_step(str(paused / "encoder" / pipeline.TRAIN_STATE)) == 20
    assert not pipeline.stage_done(paused, "encoder")
    pipeline.run("drawer", ds, paused, cfg, stages=["encoder"], progress=False, command="test")
    assert checkpoint.latest_step(str(paused / "encoder")) == 25
    a = load_file(str(whole / "encoder" / "step_000025" / "params.safetensors"))
    b = load_file(str(paused / "encoder" / "step_000025" / "params.safetensors"))
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
