"""Checkpoints: round trip, atomic layout, and loud failures on corrupt or mismatched files."""

import dataclasses
import json
import os

import jax.numpy as jnp
import ml_dtypes
import numpy as np
import optax
import pytest
import safetensors.numpy

from jvf import checkpoint as ck


@dataclasses.dataclass(frozen=True)
class Inner:
    size: int = 3
    name: str = "x"


@dataclasses.dataclass(frozen=True)
class Cfg:
    width: int = 4
    grid: tuple[int, int] = (2, 2)
    rate: float = 0.5
    flag: bool = True
    inner: Inner = Inner()


def _params(seed=0):
    rng = np.random.default_rng(seed)
    return {
        "embed": {"w": rng.standard_normal((3, 4)).astype(np.float32), "b": np.zeros(4, np.float32)},
        "blocks": [{"w": rng.standard_normal((4, 4)).astype(np.float32)} for _ in range(2)],
        "count": np.asarray(7, np.int32),
        "half": rng.standard_normal(5).astype(ml_dtypes.bfloat16),
    }


def _assert_tree_equal(a, b):
    if isinstance(a, dict):
        assert set(a) == set(b)
        for k in a:
            _assert_tree_equal(a[k], b[k])
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            _assert_tree_equal(x, y)
    else:
        a, b = np.asarray(a), np.asarray(b)
        assert a.dtype == b.dtype and a.shape == b.shape
        assert a.tobytes() == b.tobytes()


def test_round_trip_layout_and_meta(tmp_path):
    d = str(tmp_path / "ck")
    cfg = Cfg(width=8, grid=(3, 1), inner=Inner(size=5))
    params = _params()
    path = ck.save(d, 123, params, cfg, metrics={"loss": np.float32(0.25)}, extra={"note": "hi"})
    assert path == os.path.join(d, "step_000123")
    assert sorted(os.listdir(path)) == ["meta.json", "params.safetensors"]
    assert open(os.path.join(d, "latest")).read().strip() == "step_000123"
    loaded, cfg2, meta = ck.load(d, cfg_cls=Cfg, expected_cfg=cfg)
    _assert_tree_equal(params, loaded)
    assert cfg2 == cfg and isinstance(cfg2.grid, tuple) and isinstance(cfg2.inner, Inner)
    assert meta["step"] == 123 and meta["metrics"]["loss"] == 0.25 and meta["extra"]["note"] == "hi"
    # plain formats, no pickle: JSON meta, safetensors tensors with dotted names
    with open(os.path.join(path, "meta.json")) as f:
        raw_meta = json.load(f)
    assert raw_meta["config"]["type"] == "Cfg" and raw_meta["format_version"] == ck.FORMAT_VERSION
    with open(os.path.join(path, "params.safetensors"), "rb") as f:
        names = set(safetensors.numpy.load(f.read()))
    assert {"embed.w", "blocks.1.w", "count", "half"} <= names


def test_latest_pointer_and_step_selection(tmp_path):
    d = str(tmp_path)
    ck.save(d, 1, _params(1), Cfg())
    ck.save(d, 2, _params(2), Cfg())
    assert ck.list_steps(d) == [1, 2] and ck.latest_step(d) == 2
    p1, _, _ = ck.load(d, cfg_cls=Cfg, step=1)
    _assert_tree_equal(p1, _params(1))
    p2, _, _ = ck.load(d, cfg_cls=Cfg)
    _assert_tree_equal(p2, _params(2))
    ck.save(d, 2, _params(3), Cfg())  # re-saving a step replaces it
    _assert_tree_equal(ck.load(d, cfg_cls=Cfg)[0], _params(3))


def test_leftover_temp_entries_are_ignored(tmp_path):
    d = str(tmp_path)
    ck.save(d, 5, _params(), Cfg())
    os.makedirs(os.path.join(d, ".tmp-step_000009-abc"))  # a killed save of step 9
    with open(os.path.join(d, ".tmp-step_000009-abc", "params.safetensors"), "wb") as f:
        f.write(b"garbage")
    with open(os.path.join(d, ".tmp-latest-xyz"), "w") as f:
        f.write("step_000009")
    assert ck.list_steps(d) == [5] and ck.latest_step(d) == 5
    _assert_tree_equal(ck.load(d, cfg_cls=Cfg)[0], _params())


def test_crash_mid_save_keeps_previous_checkpoint(tmp_path, monkeypatch):
    d = str(tmp_path)
    ck.save(d, 1, _params(1), Cfg())
    real_write = ck._write_file

    def dying_write(path, data):
        if path.endswith("meta.json"):
            raise KeyboardInterrupt("killed")
        real_write(path, data)

    monkeypatch.setattr(ck, "_write_file", dying_write)
    with pytest.raises(KeyboardInterrupt):
        ck.save(d, 2, _params(2), Cfg())
    monkeypatch.undo()
    assert ck.list_steps(d) == [1] and ck.latest_step(d) == 1
    assert not [e for e in os.listdir(d) if e.startswith(".tmp")]
    _assert_tree_equal(ck.load(d, cfg_cls=Cfg)[0], _params(1))


def test_completed_step_without_pointer_update_is_still_readable(tmp_path):
    """Killed after the step directory was renamed but before `latest` moved: both steps load."""
    d = str(tmp_path)
    ck.save(d, 1, _params(1), Cfg())
    ck.save(d, 2, _params(2), Cfg())
    ck.atomic_write(os.path.join(d, "latest"), b"step_000001\n")
    _assert_tree_equal(ck.load(d, cfg_cls=Cfg)[0], _params(1))
    _assert_tree_equal(ck.load(d, cfg_cls=Cfg, step=2)[0], _params(2))


def test_truncated_file_raises_naming_the_file(tmp_path):
    d = str(tmp_path)
    path = ck.save(d, 3, _params(), Cfg())
    f = os.path.join(path, "params.safetensors")
    data = open(f, "rb").read()
    open(f, "wb").write(data[: len(data) // 2])
    with pytest.raises(ck.CheckpointError, match="params.safetensors.*truncated"):
        ck.load(d, cfg_cls=Cfg)


def test_verify_files_checks_every_file_without_a_config(tmp_path):
    d = str(tmp_path)
    path = ck.save(d, 3, _params(), Cfg(), opt_state={"mu": np.ones(3, np.float32)})
    meta = ck.verify_files(d)
    assert meta["step"] == 3 and set(meta["files"]) == {"params.safetensors", "opt_state.safetensors"}
    f = os.path.join(path, "opt_state.safetensors")
    data = bytearray(open(f, "rb").read())
    data[-1] ^= 0xFF  # the optimiser state, which load() of the params alone never reads
    open(f, "wb").write(bytes(data))
    with pytest.raises(ck.CheckpointError, match="opt_state.safetensors: sha256"):
        ck.verify_files(d)
    os.remove(f)
    with pytest.raises(ck.CheckpointError, match="opt_state.safetensors missing"):
        ck.verify_files(d)


def test_altered_bytes_raise(tmp_path):
    d = str(tmp_path)
    path = ck.save(d, 3, _params(), Cfg())
    f = os.path.join(path, "params.safetensors")
    data = bytearray(open(f, "rb").read())
    data[-3] ^= 0xFF
    open(f, "wb").write(bytes(data))
    with pytest.raises(ck.CheckpointError, match="sha256"):
        ck.load(d, cfg_cls=Cfg)


def test_corrupt_meta_raises(tmp_path):
    d = str(tmp_path)
    path = ck.save(d, 3, _params(), Cfg())
    open(os.path.join(path, "meta.json"), "w").write("{not json")
    with pytest.raises(ck.CheckpointError, match="meta.json"):
        ck.load(d, cfg_cls=Cfg)


def test_wrong_shape_and_missing_tensor_raise_naming_the_tensor(tmp_path):
    d = str(tmp_path)
    ck.save(d, 3, _params(), Cfg())
    like = _params()
    like["blocks"][1]["w"] = np.zeros((4, 5), np.float32)
    with pytest.raises(ck.CheckpointError, match=r"blocks\.1\.w.*shape"):
        ck.load(d, cfg_cls=Cfg, like=like)
    like = _params()
    like["embed"]["extra"] = np.zeros(2, np.float32)
    with pytest.raises(ck.CheckpointError, match=r"embed\.extra.*missing"):
        ck.load(d, cfg_cls=Cfg, like=like)
    like = _params()
    like["count"] = np.asarray(7, np.int64)
    with pytest.raises(ck.CheckpointError, match=r"count.*dtype"):
        ck.load(d, cfg_cls=Cfg, like=like)


def test_tensor_missing_from_file_raises(tmp_path):
    d = str(tmp_path)
    path = ck.save(d, 3, _params(), Cfg())
    meta_path = os.path.join(path, "meta.json")
    meta = json.load(open(meta_path))
    meta["params_structure"]["embed"]["gone"] = None  # the stored structure names a tensor the file lacks
    meta["meta_sha256"] = ck._meta_digest(meta)  # a consistent (re-checksummed) but wrong meta
    json.dump(meta, open(meta_path, "w"))
    with pytest.raises(ck.CheckpointError, match="embed.gone"):
        ck.load(d, cfg_cls=Cfg)


def test_edited_meta_fails_its_own_checksum(tmp_path):
    d = str(tmp_path)
    path = ck.save(d, 3, _params(), Cfg(width=8))
    meta_path = os.path.join(path, "meta.json")
    meta = json.load(open(meta_path))
    meta["config"]["fields"]["width"] = 9  # would load a config that does not match the weights
    json.dump(meta, open(meta_path, "w"))
    with pytest.raises(ck.CheckpointError, match="meta_sha256"):
        ck.load(d, cfg_cls=Cfg)


def test_version_1_meta_still_loads_and_malformed_fields_are_named(tmp_path):
    d = str(tmp_path)
    path = ck.save(d, 3, _params(), Cfg())
    meta_path = os.path.join(path, "meta.json")
    meta = json.load(open(meta_path))
    meta.pop("meta_sha256")
    meta["format_version"] = 1
    json.dump(meta, open(meta_path, "w"))
    params, _, _ = ck.load(d, cfg_cls=Cfg)
    meta["files"]["params.safetensors"]["sha2x6"] = meta["files"]["params.safetensors"].pop("sha256")
    json.dump(meta, open(meta_path, "w"))
    with pytest.raises(ck.CheckpointError, match="malformed checkpoint metadata"):
        ck.load(d, cfg_cls=Cfg)


def test_wrong_config_raises_naming_the_field(tmp_path):
    d = str(tmp_path)
    ck.save(d, 3, _params(), Cfg(width=8))
    with pytest.raises(ck.CheckpointError, match="width: checkpoint has 8, expected 4"):
        ck.load(d, cfg_cls=Cfg, expected_cfg=Cfg(width=4))
    with pytest.raises(ck.CheckpointError, match=r"inner\.size"):
        ck.load(d, cfg_cls=Cfg, expected_cfg=Cfg(width=8, inner=Inner(size=9)))

    @dataclasses.dataclass(frozen=True)
    class Other:
        width: int = 8

    with pytest.raises(ck.CheckpointError, match="config type is 'Cfg', expected 'Other'"):
        ck.load(d, cfg_cls=Other)

    @dataclasses.dataclass(frozen=True)
    class Cfg2:  # same type name, fewer fields
        width: int = 4

    Cfg2.__name__ = "Cfg"
    with pytest.raises(ck.CheckpointError, match="unknown field"):
        ck.load(d, cfg_cls=Cfg2)


def test_opt_state_round_trip_against_template(tmp_path):
    d = str(tmp_path)
    params = {"w": jnp.ones((3, 2)), "b": jnp.zeros(2)}
    opt = optax.chain(optax.clip_by_global_norm(1.0), optax.adamw(1e-3))
    state = opt.init(params)
    rng = np.random.default_rng(0)
    state = optax.tree_utils.tree_set(state, mu={"w": rng.standard_normal((3, 2)).astype(np.float32),
                                                 "b": np.ones(2, np.float32)})
    ck.save(d, 1, params, Cfg(), opt_state=state)
    loaded = ck.load_opt_state(d, opt.init(params))
    import jax

    for a, b in zip(jax.tree_util.tree_leaves(state), jax.tree_util.tree_leaves(loaded)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert jax.tree_util.tree_structure(loaded) == jax.tree_util.tree_structure(state)
    with pytest.raises(ck.CheckpointError, match="opt_state.safetensors"):
        ck.load_opt_state(d, optax.adam(1e-3).init({"w": jnp.ones((3, 3))}))


def test_module_uses_no_pickle():
    src = open(ck.__file__).read()
    assert "pickle" not in src.replace("pickle-free", "") and "allow_pickle" not in src


def test_config_fields_added_later_read_as_their_implied_value():
    """A ValueConfig stored before its ``trunk`` field existed loads as the trunk it was trained with (attention),
    alone or nested in a pipeline config; a missing field that is not declared as added later is still refused."""
    from jvf import pipeline
    from jvf import value as V

    stored = ck.config_to_json(V.ValueConfig(width=32, heads=2))
    del stored["fields"]["trunk"]
    assert ck.config_from_json(stored, V.ValueConfig) == V.ValueConfig(width=32, heads=2)
    cfg = pipeline.get_config("tiny")
    nested = ck.config_to_json(cfg)
    del nested["fields"]["value"]["fields"]["trunk"]
    assert pipeline.config_mismatch(nested, cfg) == []
    assert pipeline.config_mismatch(nested, pipeline.with_value_trunk(cfg, "film_max")) == ["value"]
    with pytest.raises(pipeline.PipelineError, match="trunk must be one of"):
        pipeline.with_value_trunk(cfg, "bogus")
    del stored["fields"]["width"]
    with pytest.raises(ck.CheckpointError, match="width"):
        ck.config_from_json(stored, V.ValueConfig)
