"""Camera experiments without a simulator: the block-pixel counts of experiments.camera_visibility against a
hand-made mask, and the pairing checks of experiments.camera_ab (datasets must hold the same episodes)."""
from __future__ import annotations

import json

import pytest
from synth_data import synthetic

from experiments import camera_ab, camera_visibility
from jvf import data as data_mod


def _set_config(root, **kw):
    path = root / "manifest.json"
    m = json.loads(path.read_text())
    m["config"].update(kw)
    path.write_text(json.dumps(m))


def test_visibility_counts_the_hand_made_masks(tmp_path):
    # synthetic(): block k + 1 covers a fixed 2 x 2 patch of every frame; episode 0 of each of the 2 shards succeeds
    # under its own (pick) instruction at t = 6..10 -> 2 x 5 success states, each showing 4 px of the moved block.
    root = synthetic(tmp_path / "d", T=10, E=3, shards=2, hw=8)
    v = camera_visibility.visibility(data_mod.Dataset(root))
    assert v["camera"] == "front" and v["episodes"] == 6
    assert v["block_px_first_frame"] == {"n": 18, "mean": 4.0, "median": 4.0, "min": 4, "frac_at_most_2": 0.0,
                                         "frac_zero": 0.0}
    assert v["moved_block_px_in_success"]["n"] == 10 and v["moved_block_px_in_success"]["median"] == 4.0


def test_camera_ab_checks_cameras_and_pairing(tmp_path):
    front = synthetic(tmp_path / "front", T=6, E=2, shards=1, hw=8)
    near = synthetic(tmp_path / "near", T=6, E=2, shards=1, hw=8)
    _set_config(near, camera="near")
    got = camera_ab.open_paired({"front": str(front), "near": str(near)}, "pick", "--train")
    assert [ds.config["camera"] for ds in got.values()] == ["front", "near"]
    with pytest.raises(camera_ab.ABError, match="rendered with camera 'front', not 'near'"):
        camera_ab.open_paired({"near": str(front)}, "pick", "--eval")
    with pytest.raises(camera_ab.ABError, match="is a 'pick' dataset, not 'drawer'"):
        camera_ab.open_paired({"front": str(front)}, "drawer", "--eval")
    for kw, field in (({"shard_episodes": 1}, "shard_episodes"), ({"seed": 7}, "seed")):
        _set_config(near, **kw)  # shard i's episodes draw their keys from fold_in(seed, i)
        with pytest.raises(camera_ab.ABError, match=f"the same episodes, but near's differs in {field}"):
            camera_ab.open_paired({"front": str(front), "near": str(near)}, "pick", "--train")
        _set_config(near, seed=1, shard_episodes=2)
    with pytest.raises(camera_ab.ABError, match="camera=dataset_dir pairs"):
        camera_ab._pairs(["front"], "--train")
    assert camera_ab.main(["--env", "pick", "--train", f"front={front}", "--eval", f"near={near}", "--work",
                           str(tmp_path / "w"), "--out", str(tmp_path / "r.json")]) == 2
    # scoring on the training episodes themselves is refused
    assert camera_ab.main(["--env", "pick", "--train", f"front={front}", "--eval", f"front={front}", "--work",
                           str(tmp_path / "w"), "--out", str(tmp_path / "r.json")]) == 2
    assert not (tmp_path / "r.json").exists() and not (tmp_path / "w").exists()


def test_frames_of_another_camera_are_refused_by_evaluation_and_by_training_on_a_copied_encoder(tiny_run, tmp_path):
    """A checkpoint trained on one camera's frames is never scored on, or extended with stages trained on, another
    camera's frames (the encoder would see a view it never learnt)."""
    from experiments.value_objectives import prepare
    from jvf import evaluate, pipeline

    _, ckpt, cfg, manifest = tiny_run
    near = synthetic(tmp_path / "near", T=10, E=4, shards=2, hw=16, env="drawer")
    _set_config(near, camera="near")
    with pytest.raises(pipeline.PipelineError, match="trained on frames of camera 'front', but .* is rendered with "
                                                     "camera 'near'"):
        evaluate.evaluate(str(ckpt), str(near), what=("value",))
    prepare(ckpt, tmp_path / "v", manifest)  # what experiments.color_augment / value_objectives do
    with pytest.raises(pipeline.PipelineError, match="the stages in .*: trained on frames of camera 'front'"):
        pipeline.run("drawer", near, tmp_path / "v", cfg, stages=("value",), progress=False)
    assert not (tmp_path / "v" / "value").exists()
