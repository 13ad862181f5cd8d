"""jvf.data: generate a tiny dataset through the one jitted program, read it back, resume, refuse, and load batches.

Sizes are tiny (2 shards x 2 episodes x 5 steps, 16x16 frames) so the suite compiles the generation program once
(the persistent compilation cache of conftest.py makes reruns cheap). Loader behaviour that needs successes
(value pairs, positives) is tested on a synthetic dataset written through the same shard writer.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from jvf import data
from jvf.data import DataError, Dataset, GenerateConfig

CFG = GenerateConfig(env="drawer", episodes=4, shard_episodes=2, batch=2, steps=5, image_size=16, seed=3,
                     source="mix")


def _digest(root: Path) -> dict[str, str]:
    """sha256 of every file of every shard dir."""
    out = {}
    for d in sorted(root.glob("shard_*")):
        for f in sorted(d.iterdir()):
            out[f"{d.name}/{f.name}"] = hashlib.sha256(f.read_bytes()).hexdigest()
    return out


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "drawer-tiny"
    print("\n[jvf tests] compiling the data generation program (once per session)...", flush=True)
    manifest = data.generate(CFG, root, progress=False, command=["test"])
    return root, manifest, _digest(root)


def _copy(root: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "copy"
    shutil.copytree(root, dst)
    return dst


# ---- generation, storage, manifest ----------------------------------------------------------------------------


def test_shapes_dtypes_checksums(tiny):
    root, manifest, _ = tiny
    ds = Dataset(root, verify=True)
    assert len(ds) == 4 and len(ds.shards) == 2
    T, hw = CFG.num_steps, CFG.image_size
    for arrays in ds.shards:
        assert isinstance(arrays["images"], np.memmap)
        assert arrays["images"].shape == (2, T + 1, hw, hw, 3) and arrays["images"].dtype == np.uint8
        assert arrays["states"].shape == (2, T + 1, 7) and arrays["states"].dtype == np.float32
        assert arrays["actions"].shape == (2, T, 7) and arrays["actions"].dtype == np.float32
        assert arrays["success"].shape == (2, T + 1, 16) and arrays["success"].dtype == bool
        assert arrays["done"].shape == (2, T + 1) and arrays["diverged"].shape == (2, T + 1)
        assert arrays["specs"].shape == (2, 3) and arrays["specs"].dtype == np.int32
        assert arrays["reset_keys"].shape == (2, 2) and arrays["reset_keys"].dtype == np.uint32
        assert arrays["block_colors"].shape == (2, 3) and arrays["bowl_colors"].shape == (2, 2)
        assert np.isfinite(arrays["states"]).all() and np.isfinite(arrays["actions"]).all()
        # frames change as the arm moves; drawer specs only for the drawer env
        assert (np.asarray(arrays["images"][:, 0]) != np.asarray(arrays["images"][:, -1])).any()
        assert (np.asarray(arrays["specs"]) == 0).all()
        assert np.abs(np.diff(np.asarray(arrays["states"]), axis=1)).max() > 1e-3
    # episodes of different shards differ (keys fold in the shard index)
    assert not np.array_equal(ds.shards[0]["reset_keys"], ds.shards[1]["reset_keys"])
    assert [int(g) for a in ds.shards for g in a["episode_index"]] == [0, 1, 2, 3]
    for entry in manifest["shards"]:
        for fname, digest in entry["sha256"].items():
            assert hashlib.sha256((root / entry["name"] / fname).read_bytes()).hexdigest() == digest


def test_manifest_fields(tiny):
    root, manifest, _ = tiny
    on_disk = json.loads((root / "manifest.json").read_text())
    assert on_disk["format"] == data.FORMAT
    assert on_disk["config"] == CFG.to_json() and on_disk["config"]["steps"] == 5
    assert on_disk["seed"] == 3 and on_disk["split"] == "train" and on_disk["command"] == ["test"]
    assert "git_revision" in on_disk and on_disk["env_config"]["task"] == "drawer"
    assert on_disk["env_config"]["image_size"] == [16, 16] and len(on_disk["env_config"]["instructions"]) == 16
    c = on_disk["counts"]
    assert (c["episodes"], c["frames"], c["shards"], c["complete"]) == (4, 4 * 6, 2, True)
    assert [s["name"] for s in on_disk["shards"]] == ["shard_00000", "shard_00001"]
    assert set(on_disk["shards"][0]["sha256"]) == {f"{k}.npy" for k in data.FIELDS} | {"texts.json"}
    assert not list(root.glob(".tmp-*"))


def test_success_labels_match_resimulation(tiny, reset_step):
    """Reset from the stored key, replay the stored actions with env.step: states, success labels and frames agree."""
    import jax

    from envs.render import Renderer, RenderConfig

    env, _, _ = reset_step
    ds = Dataset(tiny[0])
    ep = ds.episode(1)
    s = env.reset(np.asarray(ep["reset_keys"]))
    np.testing.assert_allclose(np.asarray(s.obs), ep["states"][0], atol=1e-5)
    np.testing.assert_array_equal(np.asarray(env.success_all(s)), ep["success"][0])
    assert int(s.info["spec"][0]) == int(ep["specs"][0])
    np.testing.assert_array_equal(np.asarray(s.info["scene"]["block_color"]), ep["block_colors"])
    render = jax.jit(Renderer(env, RenderConfig(16, 16)).render)
    frame0 = np.asarray(render(s))
    assert np.mean(frame0 != ep["images"][0]) < 0.02
    for t in range(2):
        s = env.step(s, np.asarray(ep["actions"][t]))
        np.testing.assert_allclose(np.asarray(s.obs), ep["states"][t + 1], atol=2e-3)
        np.testing.assert_array_equal(np.asarray(env.success_all(s)), ep["success"][t + 1])
        assert bool(s.info["diverged"]) == bool(ep["diverged"][t + 1])
    assert np.mean(np.asarray(render(s)) != ep["images"][2]) < 0.05


def test_texts_rendered_from_spec_and_colours(tiny):
    from envs import language

    ds = Dataset(tiny[0], verify=False)
    for s, texts in enumerate(ds.texts):
        arrays = ds.shards[s]
        for e in range(2):
            j = int(arrays["instruction"][e])
            ph = texts["phrasing"][e][j]
            want = language.render_text("drawer", 0, 0, phrasing=ph)
            assert texts["instruction"][e] == want == texts["scene_instructions"][e][j]
            bc, wc = arrays["block_colors"][e], arrays["bowl_colors"][e]
            # ALL_SPECS row 7 is place (1, 1): block 1 in bowl 1; row 15 is stack (2, 1)
            assert texts["scene_instructions"][e][7] == language.render_text(
                "place", int(bc[1]), int(wc[1]), phrasing=texts["phrasing"][e][7])
            assert texts["scene_instructions"][e][15] == language.render_text(
                "stack", int(bc[2]), int(bc[1]), phrasing=texts["phrasing"][e][15])
            assert len(texts["scene_instructions"][e]) == 16


def test_checksum_detects_corruption(tiny, tmp_path):
    root = _copy(tiny[0], tmp_path)
    f = root / "shard_00001" / "states.npy"
    raw = bytearray(f.read_bytes())
    raw[-3] ^= 0xFF
    f.write_bytes(bytes(raw))
    with pytest.raises(DataError, match=r"shard_00001.*states\.npy.*SHA-256"):
        Dataset(root)
    Dataset(root, verify=False)  # opening without verification still works (shapes are intact)
    (root / "shard_00000" / "actions.npy").unlink()
    with pytest.raises(DataError, match=r"shard_00000.*actions\.npy.*missing"):
        Dataset(root, verify=False)


def test_resume_after_deleting_last_shard(tiny, tmp_path):
    root = _copy(tiny[0], tmp_path)
    first = root / "shard_00000" / "images.npy"
    mtime = first.stat().st_mtime_ns
    shutil.rmtree(root / "shard_00001")
    m = data.generate(CFG, root, progress=False, command=["test"])
    assert _digest(root) == tiny[2]  # bit-identical regeneration
    assert first.stat().st_mtime_ns == mtime  # the completed shard was skipped, not rewritten
    assert m["counts"]["complete"] and [s["sha256"] for s in m["shards"]] == [s["sha256"] for s in tiny[1]["shards"]]


def test_recovery_from_simulated_kill(tiny, tmp_path):
    """The leftovers of a run killed while writing shard 1: a manifest listing only shard 0, a half-written temp
    dir, a temp manifest, and a shard dir from an older attempt that was renamed into place but never listed."""
    root = _copy(tiny[0], tmp_path)
    manifest = json.loads((root / "manifest.json").read_text())
    manifest["shards"] = manifest["shards"][:1]
    manifest["counts"] = data._counts(manifest)
    (root / "manifest.json").write_text(json.dumps(manifest))
    shutil.copytree(root / "shard_00001", root / ".tmp-shard_00001-99999")
    (root / ".tmp-shard_00001-99999" / "images.npy").write_bytes(b"partial")
    (root / ".tmp-manifest.json.99999").write_text("{")
    (root / "shard_00001" / "actions.npy").write_bytes(b"junk from an older run")
    assert len(Dataset(root)) == 2  # the stale manifest is still a valid dataset: shard 0 only
    data.generate(CFG, root, progress=False, command=["test"])
    assert _digest(root) == tiny[2]
    assert not list(root.glob(".tmp-*"))
    assert len(Dataset(root)) == 4


def test_interrupted_shard_write_then_resume(tiny, tmp_path, monkeypatch):
    """Interrupt the real writer halfway through shard 1's files: shard 0 stays listed and valid, the half shard
    stays a temp dir that no reader sees, and re-running the same call completes it bit-identically."""
    root = _copy(tiny[0], tmp_path)
    shutil.rmtree(root / "shard_00001")
    real = data._write_npy

    def dying(path, arr):
        if path.name == "success.npy" and "shard_00001" in path.parent.name:
            raise KeyboardInterrupt("simulated kill")
        real(path, arr)

    monkeypatch.setattr(data, "_write_npy", dying)
    with pytest.raises(KeyboardInterrupt):
        data.generate(CFG, root, progress=False, command=["test"])
    assert [p.name.split("-")[1] for p in root.glob(".tmp-shard_*")] == ["shard_00001"]
    assert not (root / "shard_00001").exists()
    ds = Dataset(root)
    assert len(ds) == 2 and ds.manifest["counts"]["complete"] is False
    monkeypatch.setattr(data, "_write_npy", real)
    data.generate(CFG, root, progress=False, command=["test"])
    assert _digest(root) == tiny[2] and not list(root.glob(".tmp-*"))


def test_refuses_a_different_config_unless_forced(tiny, tmp_path):
    root = _copy(tiny[0], tmp_path)
    before = _digest(root)
    other = GenerateConfig(**{**CFG.to_json(), "seed": 4, "episodes": 2})
    with pytest.raises(DataError, match=r"different config.*episodes.*seed.*--force"):
        data.generate(other, root, progress=False)
    assert _digest(root) == before  # nothing touched
    (root / "notes.txt").write_text("mine")
    m = data.generate(other, root, progress=False, force=True)
    assert m["config"]["seed"] == 4 and m["counts"]["episodes"] == 2 and m["counts"]["shards"] == 1
    assert not (root / "shard_00001").exists() and (root / "notes.txt").read_text() == "mine"
    assert _digest(root)["shard_00000/reset_keys.npy"] != before["shard_00000/reset_keys.npy"]


def test_config_errors_name_the_field():
    for kw, field in [({"env": "nope"}, "env"), ({"split": "mars"}, "split"), ({"source": "dream"}, "source"),
                      ({"expert_noise": "loud"}, "expert_noise"), ({"batch": 0}, "batch"), ({"steps": 0}, "steps"),
                      ({"image_size": 4}, "image_size"), ({"episodes": -1}, "episodes"),
                      ({"camera": "wrist"}, "camera='wrist' is unknown; cameras: front, near")]:
        with pytest.raises(DataError, match=field):
            GenerateConfig(**kw)
    with pytest.raises(DataError, match="log_dir"):
        data.generate(CFG, "/nonexistent-never-created", log_fraction=0.5)


def test_cli_same_path_and_mcap_logs(tiny, tmp_path):
    """The CLI writes the same shard 0 as the API (same seed), and logs a sampled episode as MCAP."""
    from jvf import logs

    out, log_dir = tmp_path / "cli", tmp_path / "logs"
    rc = data.main(["generate", "--env", "drawer", "--episodes", "2", "--shard-episodes", "2", "--batch", "2",
                    "--steps", "5", "--image-size", "16", "--seed", "3", "--source", "mix", "--out", str(out),
                    "--log-fraction", "1.0", "--log-dir", str(log_dir), "--no-progress"])
    assert rc == 0
    got = _digest(out)
    assert got and all(got[k] == tiny[2][k] for k in got)
    m = json.loads((out / "manifest.json").read_text())
    assert m["command"][:3] == ["python", "-m", "jvf.data"] and "--seed" in m["command"]
    files = sorted(log_dir.glob("*.mcap"))
    assert [f.name for f in files] == ["data-drawer-train-000000.mcap", "data-drawer-train-000001.mcap"]
    log = logs.read_log(files[1])
    assert log.error is None and logs.validate_schemas(log) == []
    ep = Dataset(out).episode(1)
    np.testing.assert_allclose(log.states(), ep["states"], atol=1e-6)
    np.testing.assert_array_equal(log.images(), ep["images"])
    assert log.info["reset_key"] == [int(x) for x in ep["reset_keys"]]
    assert log.instruction["text"] == ep["text"]
    # a refused run exits with status 2 and a message, no traceback
    assert data.main(["generate", "--env", "drawer", "--episodes", "2", "--out", str(out), "--seed", "9",
                      "--no-progress"]) == 2


# ---- loaders ---------------------------------------------------------------------------------------------------


from synth_data import synthetic as _synthetic  # noqa: E402


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    return Dataset(_synthetic(tmp_path_factory.mktemp("synth") / "ds"))


def _origin(frames):
    """(episode, t) of synthetic frames [..., h, w, 3]."""
    v = frames[..., 0, 0, 0].astype(int)
    return v // 16, v % 16


def test_episode_meta(synth):
    assert synth.valid_steps.tolist() == [10, 10, 10, 10, 10, 3]
    assert synth.first_success.tolist() == [6, -1, -1, 6, -1, -1]


def test_windows_shapes_determinism_and_episode_bounds(synth):
    b = synth.windows(np.random.default_rng(0), 64, 4)
    assert b["frames"].shape == (64, 5, 8, 8, 3) and b["frames"].dtype == np.uint8
    assert b["s"].shape == (64, 5, 7) and b["a"].shape == (64, 4, 7)
    again = synth.windows(np.random.default_rng(0), 64, 4)
    other = synth.windows(np.random.default_rng(1), 64, 4)
    assert all(np.array_equal(b[k], again[k]) for k in b)
    assert not np.array_equal(b["t"], other["t"]) or not np.array_equal(b["episode"], other["episode"])
    ep, t = _origin(b["frames"])
    # every frame of a window comes from ONE episode, at consecutive steps, inside its valid steps
    assert (ep == ep[:, :1]).all() and (np.diff(t, axis=1) == 1).all()
    assert (ep[:, 0] == b["episode"]).all() and (t[:, 0] == b["t"]).all()
    assert (t[:, -1] <= synth.valid_steps[ep[:, 0]]).all()
    np.testing.assert_array_equal(b["s"][..., 0], ep)
    for i in range(64):
        s, e = synth.locate(int(b["episode"][i]))
        np.testing.assert_array_equal(b["a"][i], synth.shards[s]["actions"][e, b["t"][i]:b["t"][i] + 4])
    assert 5 not in set(b["episode"].tolist())  # the diverged episode is too short for L = 4 ... (valid 3)
    full = synth.windows(np.random.default_rng(2), 8, 10)
    assert set(full["episode"].tolist()) <= {0, 1, 2, 3, 4} and (full["t"] == 0).all()
    with pytest.raises(DataError, match="window length"):
        synth.windows(np.random.default_rng(0), 2, 11)


def test_chunks_pad_policies(synth):
    b = synth.chunks(np.random.default_rng(0), 128, 3)
    assert b["frames"].shape == (128, 8, 8, 3) and b["s"].shape == (128, 7) and b["u"].shape == (128, 3, 7)
    assert b["mask"].all() and (b["t"] + 3 <= synth.valid_steps[b["episode"]]).all()
    ep, t = _origin(b["frames"])
    assert (ep == b["episode"]).all() and (t == b["t"]).all()
    for i in range(128):
        s, e = synth.locate(int(b["episode"][i]))
        np.testing.assert_array_equal(b["u"][i], synth.shards[s]["actions"][e, b["t"][i]:b["t"][i] + 3])
    assert all(np.array_equal(b[k], synth.chunks(np.random.default_rng(0), 128, 3)[k]) for k in b)
    h = synth.chunks(np.random.default_rng(0), 256, 6, pad="hold")
    n_real = h["mask"].sum(1)
    assert (n_real == np.minimum(6, synth.valid_steps[h["episode"]] - h["t"])).all() and (n_real >= 1).all()
    assert (h["u"][~h["mask"]] == 0).all() and (~h["mask"]).any()
    with pytest.raises(DataError, match="pad"):
        synth.chunks(np.random.default_rng(0), 2, 3, pad="wrap")


def test_value_states_use_all_instructions(synth):
    from envs.tasks import ALL_SPECS

    b = synth.value_states(np.random.default_rng(0), 512)
    assert b["frames"].shape == (512, 8, 8, 3) and b["spec"].shape == (512, 3) and b["y"].shape == (512,)
    assert b["y"].dtype == np.float32 and len(b["text"]) == 512
    np.testing.assert_array_equal(b["spec"], ALL_SPECS[b["instruction"]])
    assert len(set(b["instruction"].tolist())) == 16  # all scene instructions, not just the episode's own
    for i in range(512):
        s, e = synth.locate(int(b["episode"][i]))
        assert b["y"][i] == synth.shards[s]["success"][e, b["t"][i], b["instruction"][i]]
        assert b["text"][i] == synth.texts[s]["scene_instructions"][e][b["instruction"][i]]
    assert (b["t"] <= synth.valid_steps[b["episode"]]).all()
    p = synth.value_states(np.random.default_rng(0), 400, positive_fraction=0.5)
    assert 0.35 < p["y"].mean() < 0.65
    # a positive under a MISMATCHED instruction exists (instruction 9 in episode 0) and negatives under the own one
    assert ((p["y"] == 1) & (p["instruction"] == 9)).any()
    assert ((p["y"] == 1) & (p["spec"] == synth.specs[p["episode"]]).all(1)).any()


def test_value_pairs_later_vs_earlier(synth):
    b = synth.value_pairs(np.random.default_rng(0), 300)
    assert b["frames_later"].shape == (300, 8, 8, 3) and b["spec"].shape == (300, 3)
    assert set(b["episode"].tolist()) == {0, 3}
    assert (b["t_earlier"] < b["t_later"]).all() and (b["t_later"] <= 6).all() and (b["t_earlier"] >= 0).all()
    pairs = set(zip(b["t_earlier"].tolist(), b["t_later"].tolist()))
    assert len(pairs) == 21  # every pair 0 <= t_e < t_l <= 6 is reachable
    ep_l, t_l = _origin(b["frames_later"])
    ep_e, t_e = _origin(b["frames_earlier"])
    assert (ep_l == b["episode"]).all() and (ep_e == b["episode"]).all()
    assert (t_l == b["t_later"]).all() and (t_e == b["t_earlier"]).all()
    np.testing.assert_array_equal(b["spec"], synth.specs[b["episode"]])
    c = synth.value_pairs(np.random.default_rng(0), 300)
    assert all(np.array_equal(b[k], c[k]) for k in b if k != "text") and b["text"] == c["text"]


def test_iterate_and_bench(synth):
    it1 = synth.iterate("windows", 4, seed=7, length=2)
    it2 = synth.iterate("windows", 4, seed=7, length=2)
    for _ in range(3):
        x, y = next(it1), next(it2)
        assert np.array_equal(x["frames"], y["frames"])
    with pytest.raises(DataError, match="kind"):
        next(synth.iterate("nope", 2))
    res = data.bench_loader(synth.root, batch=8, window=4, horizon=3, iters=2)
    for kind in ("windows", "chunks", "value_states", "value_pairs"):
        assert res[kind]["samples_per_s"] > 0 and res[kind]["batch"] == 8
    assert res["dataset"]["episodes"] == 6


def test_bench_cli_records_what_made_the_numbers(synth, tmp_path, capsys):
    out = tmp_path / "r" / "bench.json"
    assert data.main(["bench", str(synth.root), "--batch", "4", "--iters", "1", "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["provenance"]["command"] == f"python -m jvf.data bench {synth.root} --batch 4 --iters 1 --out {out}"
    assert {"git_revision", "device", "backend", "date_utc"} <= set(res["provenance"])
    assert res["windows"]["batch"] == 4 and json.loads(capsys.readouterr().out) == res


def test_dataset_errors(tmp_path):
    with pytest.raises(DataError, match="manifest.json.*does not exist"):
        Dataset(tmp_path)
    (tmp_path / "manifest.json").write_text(json.dumps({"format": "other"}))
    with pytest.raises(DataError, match="format"):
        Dataset(tmp_path)


class _Pending:
    """Stands in for a jax.Array still being computed: ready after ``polls`` calls of is_ready."""

    def __init__(self, polls):
        self.left = polls

    def is_ready(self):
        self.left -= 1
        return self.left < 0


def test_await_ready_raises_on_a_stall_and_waits_while_there_is_progress():
    frozen = lambda: 5.0  # noqa: E731  no CPU used while waiting: the deadlock's signature
    import jvf

    with pytest.raises(jvf.StalledError, match=r"re-plan 0.*no progress.*LAPACK.*--batch 1"):
        jvf.await_ready([_Pending(10**9)], "re-plan 0", hint="--batch 1", stall_s=0.02, poll_s=0.005, cpu_time=frozen)
    with pytest.raises(DataError, match=r"shard 0.*no progress.*--batch 1"):  # jvf.data's own error, for its CLI
        data.await_ready([_Pending(10**9)], "shard 0", stall_s=0.02, poll_s=0.005, cpu_time=frozen)
    clock = iter(np.arange(0.0, 1e6, 1.0))  # one CPU second per poll: busy, so never declared hung
    tree = [_Pending(20)]
    assert data.await_ready(tree, "busy", stall_s=0.01, poll_s=0.002, cpu_time=lambda: float(next(clock))) is tree
    assert data.await_ready({"a": np.zeros(2)}, "numpy leaves are ready") is not None


def test_await_ready_polls_soon_after_the_start_and_spreads_out_with_the_wait(monkeypatch):
    """The poll interval is 0.2 ms + 2% of the time waited, capped at poll_s: a result ready after t seconds is
    seen by about 1.02 t + 0.2 ms (a fixed 0.5 s poll rounded every MPC iteration up to the next half second)."""
    import itertools
    import time

    import jvf

    clock = [100.0]
    sleeps = []

    def fake_sleep(dt):
        sleeps.append(dt)
        clock[0] += dt

    monkeypatch.setattr(time, "sleep", fake_sleep)
    monkeypatch.setattr(time, "monotonic", lambda: clock[0])
    busy = itertools.count()  # one CPU second per poll: never declared hung
    jvf.await_ready([_Pending(400)], "wait", poll_s=0.5, cpu_time=lambda: float(next(busy)))
    assert len(sleeps) == 400 and sleeps[0] == pytest.approx(2e-4)
    waited = np.concatenate([[0.0], np.cumsum(sleeps)[:-1]])  # time waited before each sleep
    np.testing.assert_allclose(sleeps, np.minimum(0.5, 2e-4 + jvf.POLL_FRACTION * waited), rtol=1e-9)
    assert max(sleeps) == 0.5 and waited[-1] > 10.0  # capped at poll_s once the wait is long
