"""experiments.synth_scenes: posed scenes against the envs' predicate, and the real-success-state reader."""
from __future__ import annotations

import numpy as np
import pytest

from envs.tasks import ALL_SPECS, TASK_IDS
from experiments import synth_scenes as ss

N = 48


@pytest.fixture(scope="module")
def scenes():
    print("\n[jvf tests] compiling the synthetic-scene program (pose + render, 16 px)...", flush=True)
    return ss.generate("pick", "train", N, 0, image_size=16, camera="front", chunk=N, log=lambda *_: None)


def test_every_posed_scene_meets_its_own_instruction_and_not_the_near_misses(scenes):
    y, mode, own = scenes["success"], np.asarray(ss.MODES)[scenes["mode"]], scenes["own"]
    assert y.shape == (N, len(ALL_SPECS)) and y.dtype == bool
    assert len(set(mode.tolist())) >= 5  # the modes are drawn, not fixed
    task = ALL_SPECS[:, 0]
    for k in range(N):
        if own[k] >= 0:
            assert y[k, own[k]]
            assert y[k].sum() == 1  # nothing else holds: one block moved, the drawer stays shut
        else:
            assert not y[k].any()  # rest, and a grasp still on the table (a pick near miss)
    held = np.isin(mode, ("grasp", "pick", "carry"))
    a = ALL_SPECS[np.maximum(own, 0), 1]
    # a held block sits between the pads, a released one does not
    for k in np.nonzero(held & (own >= 0))[0]:
        assert np.linalg.norm(scenes["block_pos"][k, a[k]] - scenes["pad_mid"][k]) < 0.005
        assert scenes["block_pos"][k, a[k], 2] >= 0.07 - 1e-6
    for k in np.nonzero(mode == "stack")[0]:
        _, ka, kb = ALL_SPECS[own[k]]
        assert not y[k, np.nonzero((task == 3) & (ALL_SPECS[:, 1] == kb) & (ALL_SPECS[:, 2] == ka))[0][0]]
    for k in np.nonzero(mode == "grasp")[0]:  # the gripper holds some block at table height
        d = np.linalg.norm(scenes["block_pos"][k] - scenes["pad_mid"][k], axis=1)
        assert d.min() < 0.005 and scenes["grip"][k] < 0.75
        assert not y[k, task == TASK_IDS["pick"]].any()


def test_envs_synth_cli_writes_the_same_scenes_as_a_checked_file(scenes, tmp_path):
    from envs import synth
    from jvf import pipeline

    out = tmp_path / "s.npz"  # the fixture's program (same n, chunk, size and seed): nothing new compiles
    assert synth.main(["--env", "pick", "--scenes", str(N), "--chunk", str(N), "--image-size", "16",
                       "--out", str(out)]) == 0
    got, meta = synth.load(str(out))
    assert (meta["env"], meta["n"], meta["image_size"], meta["camera"]) == ("pick", N, 16, "front")
    assert sum(meta["mode_counts"].values()) == N and meta["command"].startswith("python -m envs.synth")
    for k in ("image", "success", "block_color", "bowl_color", "own"):
        np.testing.assert_array_equal(got[k], scenes[k])
    assert pipeline.load_synth(out, "pick", 16, "front")[0]["image"].shape == (N, 16, 16, 3)
    with pytest.raises(pipeline.PipelineError, match="image_size"):
        pipeline.load_synth(out, "pick", 64, "front")


def test_posed_scenes_render_the_scene_colours(scenes):
    img = scenes["image"]
    assert img.shape == (N, 16, 16, 3) and img.dtype == np.uint8
    assert len({im.tobytes() for im in img}) == N  # every layout is its own frame
    bc = scenes["block_color"]
    assert all(len(set(r.tolist())) == 3 for r in bc)


def test_real_success_states_are_the_own_instruction_successes(tmp_path):
    from synth_data import synthetic

    ds = synthetic(tmp_path / "d", T=10, E=3, shards=2, hw=8)
    r = ss.real_success_states(str(ds))
    # episode 0 of each shard succeeds at its own instruction from t = 6 (5 states to t = 10); nothing else does
    assert r["episodes"] == 6 and len(r["own"]) == 10
    assert sorted(set(r["ep"].tolist())) == [0, 3]
    assert r["success"][np.arange(10), r["own"]].all()
    assert r["frames"].shape == (10, 8, 8, 3)


def test_probe_helpers_key_positions_by_colour():
    pos = np.arange(2 * 2 * 3, dtype=np.float32).reshape(2, 2, 3)
    cols = np.array([[4, 1], [1, 7]])
    from jvf.evaluate import positions_by_color

    by = positions_by_color(pos, cols)
    assert set(by) == {1, 4, 7}
    present, xyz = by[1]
    assert present.all() and np.allclose(xyz, [pos[0, 1], pos[1, 0]])
    assert ss._pooled_pixels(np.full((3, 16, 16, 3), 255, np.uint8)).shape == (3, 4 * 4 * 3)


def test_bad_arguments_exit_non_zero(tmp_path, capsys):
    with pytest.raises(SystemExit):
        ss.main(["probe", "--ckpt", str(tmp_path), "--out", str(tmp_path / "x.txt")])
    with pytest.raises(SystemExit):
        ss.main(["probe", "--ckpt", str(tmp_path), "--out", str(tmp_path / "x.json")])  # no encoder stage
    with pytest.raises(SystemExit):
        ss._ints("64,abc", "--fit-scenes")
    capsys.readouterr()
    for what, bad in (("value", ["--eval-steps", "10,x"]), ("value", ["--eval-steps", "3000"]),
                      ("value", ["--eval-steps", "0"]), ("value", ["--value-width", "30"]),
                      ("probe", ["--eval-steps", "5"]), ("probe", ["--value-width", "128"])):
        with pytest.raises(SystemExit) as e:
            ss.main([what, "--ckpt", str(tmp_path), "--steps", "3000", "--out", str(tmp_path / "x.json"), *bad])
        err = capsys.readouterr().err
        assert e.value.code == 2 and bad[0] in err and "no encoder stage" not in err  # refused for this flag
    assert not (tmp_path / "x.json").exists()


def test_another_camera_needs_an_encoder_that_saw_it_and_matching_eval_data(tmp_path, capsys):
    from synth_data import synthetic

    trained_near = {"data_config": {"camera": "near"}}
    assert ss.scene_camera({}, None, True) == "front"  # no stage trained: the default camera
    assert ss.scene_camera(trained_near, None, True) == "near"  # the checkpoint's camera
    assert ss.scene_camera(trained_near, "front", False) == "front"  # a fresh encoder may see any camera
    with pytest.raises(ValueError, match="never saw it"):
        ss.scene_camera(trained_near, "front", True)
    with pytest.raises(ValueError, match="unknown camera 'top'"):
        ss.scene_camera({}, "top", False)
    assert ss._camera_text({"camera": "near", "checkpoint_camera": "front"}) == \
        "camera near (--camera; the checkpoint's frames: front)"
    assert ss._camera_text({"camera": "front"}) == "camera front"  # tables written before the key existed
    ds = synthetic(tmp_path / "d", T=10, E=3, shards=1, hw=8)  # its manifest names no camera: front
    assert ss.data_camera(str(ds)) == "front"
    out = tmp_path / "c.json"
    for extra, want in ((["--camera", "near"], "never saw it"),
                        (["--camera", "near", "--encoder-config", "small", "--eval-data", str(ds)], "camera 'front'"),
                        (["--camera", "near", "--tokens", "pixels", "--eval-data", str(tmp_path / "none")],
                         "not a jvf dataset"),
                        (["--camera", "top", "--encoder-config", "small"], "unknown camera")):
        with pytest.raises(SystemExit) as e:
            ss.main(["value", "--ckpt", "checkpoints/pick", "--out", str(out), *extra])
        err = capsys.readouterr().err
        assert e.value.code == 2 and want in err, err
    assert not out.exists()


def test_pixel_tokens_are_the_raw_patches_in_row_major_order():
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, size=(2, 32, 32, 3), dtype=np.uint8)
    tok = ss.pixel_tokens(frames, 16)
    assert tok.shape == (2, 4, 16 * 16 * 3) and tok.min() >= -1.0 and tok.max() <= 1.0
    # token 1 is the top-right patch
    want = frames[1, :16, 16:32].astype(np.float32) / 127.5 - 1.0
    assert np.allclose(tok[1, 1], want.reshape(-1))


def test_fresh_encoder_trains_on_the_synthetic_frames_and_checks_the_frame_size(scenes, tmp_path):
    import jax

    from jvf import evaluate, pipeline

    params, ecfg, info = ss.fresh_encoder("tiny", scenes["image"], image_size=16, steps=3, seed=0,
                                          cache_dir=str(tmp_path), log=lambda *_: None)
    want = pipeline.get_config("tiny").encoder
    assert ecfg == want and info["patch"] == want.patch and info["trained_on_scenes"] == N
    assert info["train_metrics"]["steps_done"] == 3
    z = evaluate._encode_all(params, ecfg, scenes["image"][:8])  # [8, N_tok, D]
    assert z.shape == (8, want.num_tokens, want.dim) and np.isfinite(z).all() and z.std(0).mean() > 0
    back, cfg_back, info_back = ss.fresh_encoder("tiny", scenes["image"], image_size=16, steps=3, seed=0,
                                                 cache_dir=str(tmp_path), log=lambda *_: None)  # read, not retrained
    assert cfg_back == want and "cached" in info_back and info_back["train_metrics"]["steps_done"] == 3
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(back)))
    none, cfg_only, _ = ss.fresh_encoder("tiny", scenes["image"], image_size=16, steps=3, seed=0, train=False)
    assert none is None and cfg_only == want
    p_w, cfg_w, info_w = ss.fresh_encoder("tiny", scenes["image"][:16], image_size=16, steps=2, seed=0, width=16,
                                          log=lambda *_: None)
    assert cfg_w.dim == 16 and info_w["width"] == 16 and "width 16" in info_w["from"]
    assert evaluate._encode_all(p_w, cfg_w, scenes["image"][:2]).shape == (2, want.num_tokens, 16)
    with pytest.raises(SystemExit):
        ss.main(["value", "--ckpt", "checkpoints/pick", "--encoder-width", "128", "--out", str(tmp_path / "w.json")])
    assert not (tmp_path / "w.json").exists()
    with pytest.raises(ValueError, match="16px"):
        ss.fresh_encoder("small_p8", scenes["image"], image_size=16, steps=3, seed=0)
