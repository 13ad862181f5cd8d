"""The value stage's objectives (``PipelineConfig.value_objective``: bce_rank, bce, rank, td), on the tiny config.

Training runs reuse the session's ``tiny_run`` encoder and world model (copied, never retrained) and train only the
value stage for a few steps; the pair sampler and the TD-of-V target are checked on hand-made cases.
"""
from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jvf import pipeline
from jvf import value as V

SHIPPED = Path(__file__).resolve().parents[1] / "checkpoints" / "drawer" / pipeline.MANIFEST


def _frozen_copy(src: Path, dst: Path) -> Path:
    """A checkpoint dir holding only the encoder and world-model stages of ``src``."""
    dst.mkdir(parents=True)
    for stage in ("encoder", "world_model"):
        shutil.copytree(src / stage, dst / stage)
    return dst


@pytest.mark.parametrize("objective", ["rank", "td", "bce_contrast"])
def test_objective_trains_the_value_stage(tiny_run, tmp_path, objective):
    ds, out, cfg, _ = tiny_run
    dst = _frozen_copy(out, tmp_path / "drawer")
    c = dataclasses.replace(cfg, value_objective=objective, value_train=dataclasses.replace(cfg.value_train, steps=4))
    man = pipeline.run("drawer", ds, dst, c, stages=["value"], progress=False, command="test")
    m = man["stages"]["value"]["metrics"]
    assert m["steps_done"] == 4 and all(np.isfinite(v) for v in m.values()), m
    want = {"rank": {"v_rank", "valid_pairs"}, "td": {"reward", "v_td", "q_td", "cql", "v_target_mean"},
            "bce_contrast": {"bce", "v_rank", "listwise"}}[objective]
    assert want <= set(m) and ("bce" in m) == (objective == "bce_contrast")
    assert man["configs"]["fields"]["value_objective"] == objective
    assert set(man["stages"]) == {"value"}
    params, _ = pipeline.load_stage(dst, "value", c.value)
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree_util.tree_leaves(params))


def test_palette_colour_augment_trains_the_value_stage_and_is_recorded(tiny_run, tmp_path):
    """color_augment_mode="palette" runs through the value stage's loss (the texts re-rendered in new colours inside
    the jitted step), its losses stay finite, the mode is recorded in the manifest, and an unknown mode is refused."""
    ds, out, cfg, _ = tiny_run
    dst = _frozen_copy(out, tmp_path / "drawer")
    c = dataclasses.replace(cfg, color_augment=1.0, color_augment_mode="palette",
                            value_train=dataclasses.replace(cfg.value_train, steps=3))
    man = pipeline.run("drawer", ds, dst, c, stages=["value"], progress=False, command="test")
    m = man["stages"]["value"]["metrics"]
    assert m["steps_done"] == 3 and all(np.isfinite(v) for v in m.values()), m
    assert man["configs"]["fields"]["color_augment_mode"] == "palette"
    assert man["configs"]["fields"]["color_augment"] == 1.0
    with pytest.raises(pipeline.PipelineError, match="unknown color_augment_mode 'rainbow'"):
        dataclasses.replace(cfg, color_augment_mode="rainbow")


def test_colour_augment_experiment_trains_each_share_and_refuses_maskless_data(tiny_run, tmp_path, capsys):
    """experiments.color_augment: one value stage per share, the share recorded in each manifest and the JSON rows,
    every variant scored on the same held-out episodes; a dataset without block masks is refused, by the pipeline
    and by the script, with a message naming them."""
    from experiments import color_augment
    from jvf import data as data_mod

    ds, out, cfg, _ = tiny_run
    res_path = tmp_path / "res.json"
    argv = ["--ckpt", str(out), "--data", str(ds), "--out", str(res_path), "--work", str(tmp_path / "work"),
            "--augment", "0,1", "--value-steps", "3", "--heldout-fraction", "0.5", "--no-progress"]
    assert color_augment.main(argv) == 0
    res = json.loads(res_path.read_text())
    assert [r["color_augment"] for r in res["rows"]] == [0.0, 1.0]
    assert res["heldout_episodes"] == 4 and res["train_episodes"] == 4 and res["same_data_as_ckpt"] is True
    for r in res["rows"]:
        man = json.loads((Path(r["checkpoint_dir"]) / pipeline.MANIFEST).read_text())
        assert man["configs"]["fields"]["color_augment"] == r["color_augment"]
        assert r["train_steps"] == 3 and np.isfinite(r["train_final_metrics"]["loss"])
        assert 0.0 <= r["metrics"]["auc_real"] <= 1.0
        # Own-first with one template per task is scored on the same success states as own-first itself.
        assert (r["own_first_fixed_phrasing"] is None) == (r["metrics"].get("own_ranks_first") is None)
        for k in ("own_first_fixed_phrasing", "own_first_training_episodes"):
            assert k in r and (r[k] is None or 0.0 <= r[k] <= 1.0), (k, r[k])
    assert (tmp_path / "res.md").read_text().count("\n| ") == 3  # header + 2 rows
    # The same dataset with its block masks removed, as written before they existed.
    old = tmp_path / "old"
    shutil.copytree(ds, old)
    m = json.loads((old / "manifest.json").read_text())
    for sh in m["shards"]:
        del sh["sha256"]["block_seg.npy"]
        (old / sh["name"] / "block_seg.npy").unlink()
    (old / "manifest.json").write_text(json.dumps(m))
    assert data_mod.Dataset(old).optional_fields == ()
    acfg = dataclasses.replace(cfg, color_augment=1.0)
    with pytest.raises(pipeline.PipelineError, match="no block masks"):
        pipeline.run("drawer", old, _frozen_copy(out, tmp_path / "d2"), acfg, stages=["value"], progress=False)
    capsys.readouterr()
    assert color_augment.main(["--ckpt", str(out), "--data", str(old), "--out", str(tmp_path / "x.json")]) == 2
    assert "has no block masks" in capsys.readouterr().err
    assert color_augment.main(argv[:8] + ["--augment", "0,2"]) == 2
    assert "--augment must be" in capsys.readouterr().err
    assert color_augment.main(argv + ["--eval-data", str(ds)]) == 2  # refused before any training
    assert "--eval-data must be another dataset" in capsys.readouterr().err
    assert color_augment.main(argv[:8] + ["--synth-weights", "0,1"]) == 2
    assert "needs --synth FILE" in capsys.readouterr().err
    # Crossed with the synthetic-scene term: weight 0 is the plain share-0 run above (reused), weight 1 a new stage.
    from test_pipeline_synth import fake_scenes

    scenes = fake_scenes(tmp_path / "s.npz", n=20)
    argv_s = argv[:8] + ["--augment", "0", "--synth", str(scenes), "--synth-weights", "0,1"] + argv[10:]
    assert color_augment.main(argv_s) == 0
    rows = json.loads(res_path.read_text())["rows"]
    assert [(r["synth_weight"], (r["synth"] or {}).get("scenes")) for r in rows] == [(0.0, None), (1.0, 20)]
    assert rows[1]["checkpoint_dir"].endswith("aug_0_synth1") and "synth_bce" in rows[1]["train_final_metrics"]
    assert "| 20 (1) |" in (tmp_path / "res.md").read_text()


def test_cli_flag_round_trips_and_another_objective_is_refused(tiny_run, tmp_path, capsys):
    ds, out, _, _ = tiny_run
    dst = _frozen_copy(out, tmp_path / "drawer")
    argv = ["--env", "drawer", "--data", str(ds), "--out", str(dst), "--config", "tiny", "--stages", "value",
            "--no-progress"]
    assert pipeline.main(argv + ["--value-objective", "bce"]) == 0
    man = json.loads((dst / pipeline.MANIFEST).read_text())
    assert man["configs"]["fields"]["value_objective"] == "bce"
    assert "--value-objective bce" in man["stages"]["value"]["command"]
    m = man["stages"]["value"]["metrics"]
    assert {"bce", "pos_rate"} <= set(m) and "v_rank" not in m and np.isfinite(m["loss"])
    capsys.readouterr()
    assert pipeline.main(argv + ["--value-objective", "rank"]) == 2
    assert "differs in value_objective" in capsys.readouterr().err
    assert pipeline.main(argv + ["--value-objective", "mse"]) == 2
    assert "unknown value objective 'mse'; choose one of bce_rank, bce_contrast, bce, rank, td" in capsys.readouterr().err


def test_unknown_objective_is_a_clear_error(tiny_run):
    cfg = tiny_run[2]
    with pytest.raises(pipeline.PipelineError, match="unknown value objective 'BCE'; choose one of bce_rank, bce"):
        dataclasses.replace(cfg, value_objective="BCE")


def test_manifests_from_before_the_field_stay_valid(tiny_run, tmp_path):
    ds, out, cfg, _ = tiny_run
    copy = tmp_path / "drawer"
    shutil.copytree(out, copy)
    man = json.loads((copy / pipeline.MANIFEST).read_text())
    for field in pipeline.FIELDS_ADDED_LATER:
        del man["configs"]["fields"][field]
    (copy / pipeline.MANIFEST).write_text(json.dumps(man))
    assert pipeline.config_mismatch(man["configs"], cfg) == []
    assert pipeline.config_mismatch(man["configs"], dataclasses.replace(cfg, value_objective="td")) == \
        ["value_objective"]
    before = (copy / "value" / "latest").read_text()
    pipeline.run("drawer", ds, copy, cfg, progress=False)  # accepted; every stage is done, nothing retrains
    assert (copy / "value" / "latest").read_text() == before
    shipped = json.loads(SHIPPED.read_text())
    assert pipeline.config_mismatch(shipped["configs"], pipeline.get_config("small")) == []


def test_rank_pair_indices_hand_made():
    E, T1, J = 3, 5, 3
    success = np.zeros((E, T1, J), bool)
    success[0, 3:, 0] = True  # episode 0: instruction 0 from t = 3 (t = 4 lies past valid_steps = 3)
    success[0, :, 2] = True  # ... instruction 2 holds throughout: no failing step to pair with
    success[1, 2, 1] = True  # episode 1: instruction 1 only at t = 2
    success[2, 1] = True  # episode 2: every instruction at t = 1: no failing instruction there
    valid = np.array([3, 4, 4])
    n = 4000
    pairs = jax.jit(pipeline.rank_pair_indices, static_argnums=3)
    ix = jax.device_get(pairs(jax.random.key(0), jnp.asarray(success), jnp.asarray(valid), n))
    positives = {(0, 3, 0), (0, 0, 2), (0, 1, 2), (0, 2, 2), (0, 3, 2), (1, 2, 1), (2, 1, 0), (2, 1, 1), (2, 1, 2)}
    drawn = list(zip(ix["ep"].tolist(), ix["t_pos"].tolist(), ix["j_pos"].tolist()))
    assert set(drawn) == positives  # only successes within valid steps, all of them
    counts = np.array([drawn.count(p) for p in sorted(positives)])
    assert np.all(np.abs(counts / n - 1 / len(positives)) < 0.03)  # uniform over successes
    for i, (e, t, j) in enumerate(drawn):
        # Same instruction, same episode, a step inside valid steps where it fails.
        has_fail = bool((~success[e, : valid[e] + 1, j]).any())
        assert ix["w_state"][i] == float(has_fail)
        if has_fail:
            assert ix["t_neg"][i] <= valid[e] and not success[e, ix["t_neg"][i], j]
        # Same state, an instruction that fails there.
        has_other = bool((~success[e, t]).any())
        assert ix["w_instr"][i] == float(has_other)
        if has_other:
            assert not success[e, t, ix["j_neg"][i]]
    assert {int(x) for x in ix["t_neg"][(ix["ep"] == 1)]} == {0, 1, 3, 4}
    none = jax.device_get(pairs(jax.random.key(1), jnp.zeros((E, T1, J), bool), jnp.asarray(valid), n))
    assert not none["w_state"].any() and not none["w_instr"].any()


def test_v_td_target_and_loss_by_hand():
    cfg = V.ValueConfig(num_tokens=4, token_dim=8, text_dim=16, horizon=3, width=16, heads=2, num_queries=2,
                        head_hidden=16, action_embed=4, ensemble_size=3, td_horizon=2, gamma=0.9,
                        td_pessimism=0.5)
    k_p, k_z, k_c, k_h = jax.random.split(jax.random.key(0), 4)
    params = V.init(k_p, cfg)
    B, Tp = 2, 3
    batch = {"z": jax.random.normal(k_z, (B, 4, 8)), "c": jax.random.normal(k_c, (B, 16)),
             "z_hat": jax.random.normal(k_h, (B, Tp, 4, 8))}
    K = Tp - cfg.td_horizon + 1
    # One program: the components and the gradient of v_td.
    fwd_bwd = jax.jit(jax.value_and_grad(lambda p, b: (lambda o: (o["v_td"], o))(V.v_td_components(p, cfg, b)),
                                         has_aux=True))
    (_, out), grads = jax.device_get(fwd_bwd(params, batch))
    assert out["target"].shape == (B, K) and out["v"].shape == (3, B, K)
    # Reference: every member's V and r logits on x_0 = z, x_i = z_hat[i - 1], one example at a time.
    xs = jnp.concatenate([batch["z"][:, None], batch["z_hat"]], 1)  # [B, T'+1, N, D]
    heads = jax.jit(jax.vmap(jax.vmap(lambda x, c: (V.value(params, cfg, x, c), V.reward(params, cfg, x, c)),
                                      (0, None)), (0, 0)))
    v, r = (np.moveaxis(np.asarray(a), -1, 0) for a in heads(xs, batch["c"]))  # [E, B, T'+1]
    sig = lambda x: 1 / (1 + np.exp(-x))  # noqa: E731
    ce = []
    for b in range(B):
        for k in range(K):
            g = (1 - 0.9) * (sig(r[:, b, k + 1]) + 0.9 * sig(r[:, b, k + 2])) + 0.81 * sig(v[:, b, k + 2])  # [E]
            tgt = np.clip(g.mean() - 0.5 * g.std(), 0.0, 1.0)
            np.testing.assert_allclose(out["target"][b, k], tgt, rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(out["v"][:, b, k], v[:, b, k], rtol=1e-5, atol=1e-6)
            ce.append(-(tgt * np.log(sig(v[:, b, k])) + (1 - tgt) * np.log(1 - sig(v[:, b, k]))))
    np.testing.assert_allclose(out["v_td"], np.mean(ce), rtol=1e-5)
    # The target is gradient-stopped: the r head (seen only inside the target) gets no gradient, and the gradient
    # equals that of the same cross-entropy with the target fed in as a constant (V's own bootstrap term included).
    assert all(not np.abs(np.asarray(x)).sum() for x in jax.tree_util.tree_leaves(grads["reward"]))
    assert any(np.abs(np.asarray(x)).sum() for x in jax.tree_util.tree_leaves(grads["value"]))
    tgt_c = jnp.asarray(out["target"])  # [B, K]

    def ce_const(p):
        vb = jax.vmap(jax.vmap(lambda x, c: V.value(p, cfg, x, c), (0, None)), (0, 0))(xs[:, :K], batch["c"])
        lv = jnp.moveaxis(vb, -1, 0)  # [E, B, K]
        return jnp.mean(-(tgt_c * jax.nn.log_sigmoid(lv) + (1 - tgt_c) * jax.nn.log_sigmoid(-lv)))

    g_ref = jax.device_get(jax.jit(jax.grad(ce_const))(params))
    for a, b in zip(jax.tree_util.tree_leaves(grads), jax.tree_util.tree_leaves(g_ref)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-7)


def test_manifests_from_before_the_td_margin_read_as_they_were_trained():
    """A manifest written before a field existed reads as the value it implies: bce_rank for the objective; for td,
    the unbounded CQL penalty (no margin), so a td run from before the hinge is never reused as a hinged one."""
    from jvf import checkpoint

    for objective, want in (("bce_rank", []), ("td", ["td_cql_margin"])):
        cfg = dataclasses.replace(pipeline.get_config("tiny"), value_objective=objective)
        stored = checkpoint.config_to_json(cfg)
        stored["fields"].pop("td_cql_margin")
        if objective == "bce_rank":
            stored["fields"].pop("value_objective")
        assert pipeline.config_mismatch(stored, cfg) == want


def test_value_scaling_full_size_reproduces_the_pipeline_value_stage(tiny_run, tmp_path, capsys):
    from experiments import value_scaling

    ds, out, _, _ = tiny_run
    from jvf import data as data_mod

    n_train = len(pipeline.split_episodes(len(data_mod.Dataset(ds)), pipeline.get_config("tiny").heldout_fraction)[0])
    res_path = tmp_path / "scaling.json"
    argv = ["--ckpt", str(out), "--data", str(ds), "--out", str(res_path)]
    assert value_scaling.main(argv + ["--sizes", str(n_train)]) == 0  # one size: every row costs a training run
    res = json.loads(res_path.read_text())
    assert [r["n"] for r in res["rows"]] == [n_train]
    assert res["full_size_reproduces_shipped"] is True  # same data, config and key as the pipeline's value stage
    for r in res["rows"]:  # (the one synthetic held-out episode may lack positives: its AUC can be NaN)
        assert set(value_scaling.KEYS) <= set(r["heldout"]) and 0.0 <= r["train_episodes"]["auc_real"] <= 1.0
    assert (tmp_path / "scaling.md").read_text().count(f"| {n_train} episodes |") == 1
    capsys.readouterr()
    assert value_scaling.main(argv + ["--sizes", f"0,{n_train + 1}"]) == 2
    assert "outside 1.." in capsys.readouterr().err


def _distance_scene():
    """Two episodes, T + 1 = 4 steps, blocks fixed at (0,0,0), (1,0,0), (0,1,0). Episode 0 (pick block 0, row 1)
    succeeds at t = 3; its hand is equidistant at t = 0, near block 0 at t = 1 and near block 1 at t = 2. Episode 1
    is a drawer episode (row 0, names no block)."""
    blocks = np.broadcast_to(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32), (2, 4, 3, 3)).copy()
    ee = np.zeros((2, 4, 3), np.float32)
    ee[0, 0] = (0.5, 0.5, 0.0)  # 0.707 m from every block: no pair clears the margin
    ee[0, 1] = (0.1, 0.0, 0.0)  # blocks 0 / 1 / 2 at 0.1 / 0.9 / 1.005 m
    ee[0, 2] = (0.9, 0.0, 0.0)  # 0.9 / 0.1 / 1.345 m
    ee[0, 3] = (0.0, 0.0, 0.3)  # after the first success: never drawn
    return ee, blocks, np.array([3, 3]), np.array([3, -1]), np.array([1, 0])


def test_distance_pair_indices_hand_made():
    from envs.tasks import ALL_SPECS

    ee, blocks, valid, fs, instr = _distance_scene()
    n = 2000
    fn = jax.jit(pipeline.distance_pair_indices, static_argnums=(6, 7))
    ix = jax.device_get(fn(jax.random.key(0), jnp.asarray(ee), jnp.asarray(blocks), jnp.asarray(valid),
                           jnp.asarray(fs), jnp.asarray(instr), n, 0.05))

    def d(e, t, j):
        return float(np.linalg.norm(ee[e, t] - blocks[e, t, ALL_SPECS[j, 1]]))

    for i in range(n):  # instruction pairs
        e, t, jp, jn = (int(ix[k][i]) for k in ("ep", "t", "j_pos", "j_neg"))
        if e == 1:  # the drawer names no block
            assert ix["w_instr"][i] == 0
            continue
        assert t <= 2 and {jp, jn} <= {1, 2, 3} and jp != jn  # pick rows, blocks differ, before the success
        assert d(e, t, jp) <= d(e, t, jn)
        assert ix["w_instr"][i] == float(d(e, t, jn) - d(e, t, jp) >= 0.05)
    for i in range(n):  # time pairs (their episode is drawn on its own)
        e2, tp, tn, j = (int(ix[k][i]) for k in ("ep2", "t_pos", "t_neg", "j"))
        if e2 == 1:
            assert ix["w_time"][i] == 0
            continue
        assert max(tp, tn) <= 2 and j in (1, 2, 3) and d(e2, tp, j) <= d(e2, tn, j)
        assert ix["w_time"][i] == float(d(e2, tn, j) - d(e2, tp, j) >= 0.05)
    assert (ix["ep2"] == 1).any() and (ix["ep2"] == 0).any() and (ix["ep"] == 1).any()
    ep0 = ix["ep"] == 0
    assert not ix["w_instr"][ep0 & (ix["t"] == 0)].any()  # equidistant
    # at t = 1 the pick-block-0 row (1) beats both others; at t = 2 pick block 1 (row 2) does
    assert set(ix["j_pos"][ep0 & (ix["t"] == 1) & (ix["w_instr"] > 0)].tolist()) <= {1, 2}
    assert 1 in ix["j_pos"][ep0 & (ix["t"] == 1)].tolist() and 2 in ix["j_pos"][ep0 & (ix["t"] == 2)].tolist()
    assert ix["w_instr"][ep0].mean() > 0.3 and ix["w_time"][ix["ep2"] == 0].mean() > 0.3
    none = jax.device_get(fn(jax.random.key(1), jnp.asarray(ee), jnp.asarray(blocks), jnp.asarray(valid),
                             jnp.asarray(np.array([0, -1])), jnp.asarray(np.array([1, 0])), 64, 0.05))
    assert not none["w_instr"].any() and not none["w_time"].any()  # success at t = 0 leaves no step before it


def test_nearer_block_accuracy_hand_made():
    from jvf import evaluate

    ee, blocks, valid, fs, instr = _distance_scene()
    held = {"states": np.concatenate([ee, np.zeros((2, 4, 4), np.float32)], -1),
            "objects": np.concatenate([blocks.reshape(2, 4, 9), np.zeros((2, 4, 1), np.float32)], -1),
            "first_success": fs, "instruction": instr}
    ep, t = np.array([0, 0, 0, 0, 1]), np.array([0, 1, 2, 3, 1])
    scores = np.zeros((5, 16))
    scores[1, 1] = 1.0  # t = 1: the pick-block-0 row first; rows 2 and 3 tie (0.9 vs 1.005 m: one pair)
    scores[2, 1] = 1.0  # t = 2: wrong, block 1 is the nearer one
    out = evaluate.nearer_block_accuracy(scores, held, ep, t, margin=0.05)
    # pairs: t = 1: (1 > 2), (1 > 3), (2 > 3); t = 2: (2 > 1), (2 > 3), (1 > 3); t = 0 equidistant, t = 3 after success
    assert out["pairs"] == 6 and out["states"] == 2
    assert out["accuracy"] == pytest.approx(3 / 6)  # right: t=1 (1>2), (1>3); t=2 (1>3). Ties (0 vs 0) count wrong
    assert evaluate.nearer_block_accuracy(scores[4:], held, ep[4:], t[4:])["accuracy"] is None  # drawer


def test_distance_pairs_train_the_value_stage_and_need_a_bce_objective(tiny_run, tmp_path):
    ds, out, cfg, _ = tiny_run
    dst = _frozen_copy(out, tmp_path / "drawer")
    c = dataclasses.replace(cfg, distance_weight=1.0, value_train=dataclasses.replace(cfg.value_train, steps=3))
    man = pipeline.run("drawer", ds, dst, c, stages=["value"], progress=False, command="test")
    m = man["stages"]["value"]["metrics"]
    assert m["steps_done"] == 3 and all(np.isfinite(v) for v in m.values()), m
    # the synthetic episodes' hands move with t while their blocks stay put: time pairs exist
    assert m["distance_rank"] > 0 and m["distance_pairs"] > 0
    assert man["configs"]["fields"]["distance_weight"] == 1.0
    with pytest.raises(pipeline.PipelineError, match="distance pairs"):
        pipeline.value_loss_fn(dataclasses.replace(c, value_objective="td"))
    with pytest.raises(pipeline.PipelineError, match="distance_weight must be >= 0 and distance_margin > 0"):
        dataclasses.replace(cfg, distance_weight=-1.0)
    with pytest.raises(pipeline.PipelineError, match="distance_margin > 0"):
        dataclasses.replace(cfg, distance_margin=0.0)
    args = pipeline.parser().parse_args(["--env", "pick", "--data", "d", "--out", "o", "--config", "tiny",
                                         "--distance-margin", "0.01"])
    with pytest.raises(pipeline.PipelineError, match="--distance-margin needs --distance-weight"):
        pipeline.config_from_args(args)
