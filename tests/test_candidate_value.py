"""experiments.candidate_value's labels, padding, metrics and refusals on hand-built numbers (the MJX collection and the
fine-tuning are exercised by the experiment itself: compiling them here would cost CI minutes)."""
from __future__ import annotations

import numpy as np
import pytest

from experiments import approach_value as av
from experiments import candidate_value as cv


def test_a_succeeding_chunk_outranks_every_failing_one_and_near_ties_are_not_ranked():
    dist = np.array([[0.30, 0.05, 0.055, 0.20]])  # chunk 0 is far but succeeded (a lift held past the pads)
    own = np.array([[True, False, False, False]])
    d = cv.effective_distance(dist, own, 1.0)
    np.testing.assert_allclose(d, [[-0.70, 0.05, 0.055, 0.20]], rtol=1e-6)
    i, j = av.hand_pairs(4)
    w = av.pair_weights(d, 0.01)[0]
    won = {(a, b) for a, b, x in zip(i.tolist(), j.tolist(), w) if x}
    assert won == {(0, 1), (0, 2), (0, 3), (1, 3), (2, 3)}  # 1 vs 2 are 5 mm apart: within the 1 cm margin
    np.testing.assert_allclose(cv.effective_distance(dist, own, 0.0), dist, rtol=1e-6)  # no bonus: plain distance


def test_padding_repeats_the_last_state_to_whole_chunks():
    assert cv.pad_to(5, 4).tolist() == [0, 1, 2, 3, 4, 4, 4, 4]
    assert cv.pad_to(4, 4).tolist() == [0, 1, 2, 3]
    assert cv.pad_to(1, 3).tolist() == [0, 0, 0]


@pytest.mark.parametrize("text", ["", "a,b", "-1,3", " , "])
def test_bad_start_steps_are_refused(text):
    with pytest.raises(ValueError, match="--starts"):
        cv.parse_starts(text)


def test_start_steps_are_sorted_and_unique():
    assert cv.parse_starts("6, 0,3,6") == [0, 3, 6]


def _data(K=3):
    """Two states (round 1 and round 2, start 0) of K prior samples + the extra chunk."""
    return {"dist": np.array([[0.10, 0.20, 0.30, 0.05], [0.05, 0.15, 0.02, 0.01]]),
            "own_success": np.array([[False] * 4, [False, False, True, False]]),
            "other_success": np.zeros((2, K + 1), bool), "held": np.array([[False] * 4, [False, False, True, True]]),
            "round": np.array([1, 2]), "start": np.array([0, 0])}


def test_fidelity_reports_what_select_would_choose_against_a_random_and_the_best_sample():
    data, K = _data(), 3
    imag = np.array([[3.0, 2.0, 1.0, 9.0],  # state 0: ordered by progress (the extra chunk's 9 is never chosen)
                     [0.0, 2.0, 1.0, 0.0]])  # state 1: picks the 15 cm chunk over the succeeding one
    res = cv.fidelity(imag, data, K, bonus=1.0)
    r1, r2 = res["by_round"]["1"], res["by_round"]["2"]
    assert r1["rho_imagined_progress_eff"] == pytest.approx(1.0)
    assert r1["chosen_dist"] == pytest.approx(0.10) and r1["mean_of_K_dist"] == pytest.approx(0.20)
    assert r1["best_by_dist_dist"] == pytest.approx(0.10)
    # state 1 by d_eff: sample 2 (-0.98) < sample 0 (0.05) < sample 1 (0.15); imagined ranks 1 > 2 > 0 -> rho -0.5
    assert r2["rho_imagined_progress_eff"] == pytest.approx(-0.5)
    assert r2["chosen_dist"] == pytest.approx(0.15) and r2["chosen_own_success"] == 0.0
    assert r2["any_of_K_own_success"] == 1.0 and r2["mean_of_K_own_success"] == pytest.approx(1 / 3, abs=1e-4)  # summaries round to 4 places
    assert res["overall"]["states"] == 2 and res["by_start"]["0"]["states"] == 1  # by_start: round 1 only


@pytest.mark.parametrize("argv", [["--starts", "x"], ["--K", "1"], ["--rounds", "0"], ["--margin", "-0.1"],
                                  ["--instr-weight", "-1"], ["--instr-weight", "nan"]])
def test_bad_arguments_exit_2_before_loading_anything(argv, tmp_path, capsys):
    assert cv.main(["--ckpt", str(tmp_path / "none"), "--work", str(tmp_path / "w"), "--out",
                    str(tmp_path / "o.json"), *argv]) == 2
    assert "error:" in capsys.readouterr().err
    assert not (tmp_path / "o.json").exists()


def test_a_checkpoint_of_another_env_is_refused(tmp_path, capsys):
    assert cv.main(["--ckpt", "checkpoints/drawer", "--work", str(tmp_path / "w"), "--out",
                    str(tmp_path / "o.json")]) == 2
    assert "'drawer' checkpoint" in capsys.readouterr().err
    assert not (tmp_path / "o.json").exists() and not (tmp_path / "w").exists()


def test_block_pick_rows_name_each_blocks_pick_instruction():
    from envs import scene, tasks

    rows = cv.block_pick_rows()
    assert len(rows) == scene.NUM_BLOCKS
    assert [tuple(tasks.ALL_SPECS[r]) for r in rows] == [(tasks.TASK_IDS["pick"], b, 0) for b in range(len(rows))]


def test_instruction_pairs_put_the_block_nearer_the_pads_first():
    dist_all = np.array([[[0.05, 0.30, 0.055], [0.40, 0.10, 0.20]]])  # one state, two candidates, three blocks
    rows = np.array([[10, 11, 12]])  # text rows of "pick block 0 / 1 / 2"
    z = np.arange(2 * 4, dtype=np.float32).reshape(1, 2, 4, 1)  # [n, M, N, D]: each candidate's latent is distinct
    draw = cv.instr_pair_sampler(z, dist_all, rows, margin=0.01)
    b = draw(np.random.default_rng(0), 512)
    seen = set()
    for zi, p, q, w in zip(b["z_i"], b["pos"], b["neg"], b["w_i"]):
        k = int(zi[0, 0]) // 4  # which candidate was drawn
        d = dist_all[0, k]
        assert d[p - 10] <= d[q - 10] and p != q  # the winner is the nearer block
        assert w == float(abs(d[p - 10] - d[q - 10]) > 0.01)  # blocks 0 and 2 of candidate 0 are 5 mm apart
        seen.add((k, int(p), int(q), float(w)))
    assert (0, 10, 12, 0.0) in seen and (1, 11, 12, 1.0) in seen and len({s[0] for s in seen}) == 2


def test_nearer_block_first_counts_pairs_beyond_the_margin_with_ties_half():
    dist_all = np.array([[[0.05, 0.30, 0.20]]])
    right = np.array([[[3.0, 1.0, 2.0]]])  # scores in the order of nearness
    m = cv.nearer_block_first(right, dist_all, 0.01)
    assert m == {"accuracy": 1.0, "pairs": 3}
    assert cv.nearer_block_first(-right, dist_all, 0.01)["accuracy"] == 0.0
    assert cv.nearer_block_first(np.zeros_like(right), dist_all, 0.01)["accuracy"] == 0.5
    assert cv.nearer_block_first(right, dist_all, 0.5) == {"accuracy": None, "pairs": 0}


def test_finetune_learns_the_instruction_pairs_and_without_them_is_unchanged():
    """approach_value.finetune on a tiny value: with instruction-pair weight 0 the result is the run without pairs
    (the rng stream is untouched), and with weight 1 the pair loss falls."""
    import jax

    from experiments import oracle_value as ov
    from jvf import value as value_mod

    vcfg = value_mod.ValueConfig(num_tokens=4, token_dim=8, text_dim=8, width=16, heads=2, num_queries=2,
                                 head_hidden=16, action_embed=4, ensemble_size=3)
    params = jax.device_get(value_mod.init(jax.random.key(0), vcfg))
    rng = np.random.default_rng(0)
    tx = ov.Texts(lambda texts: rng.normal(size=(len(texts), 8)).astype(np.float32))
    colors = np.asarray(sorted(ov.TRAIN_COLORS))
    n, M, m = 6, 3, 8
    z_app = rng.normal(size=(n, M, 4, 8)).astype(np.float32)
    dist = rng.uniform(0.0, 0.3, size=(n, M)).astype(np.float32)
    cols = ov.instruction_colors({"block_color": colors[rng.integers(len(colors), size=(m + n, 3))],
                                  "bowl_color": colors[rng.integers(len(colors), size=(m + n, 2))]})
    rows16 = tx.index(cols[m:], "train", rng)  # [n, 16]
    block_rows = rows16[:, cv.block_pick_rows()]
    dist_all = rng.uniform(0.0, 0.3, size=(n, M, 3)).astype(np.float32)
    z_mode = rng.normal(size=(m, 4, 8)).astype(np.float32)
    draw = cv.instr_pair_sampler(z_app, dist_all, block_rows, 0.01)
    kw = dict(steps=40, batch=4, rank_weight=1.0, margin=0.01, lr=3e-3, seed=0, log=lambda s: None)
    args = (params, vcfg, z_app, dist, block_rows[:, 0], z_mode, cols[:m], tx)
    p_none, met_none = av.finetune(*args, **kw)
    p_zero, _ = av.finetune(*args, **kw, instr_pairs=draw, instr_weight=0.0)
    assert "instr" not in met_none
    for a, b in zip(jax.tree_util.tree_leaves(p_none), jax.tree_util.tree_leaves(p_zero)):
        np.testing.assert_array_equal(a, b)

    fixed = draw(np.random.default_rng(1), 256)
    table = np.asarray(tx.vecs)

    rank_loss = jax.jit(value_mod.v_rank_loss, static_argnums=1)  # one program, not op by op

    def pair_loss(p):
        return float(rank_loss(p, vcfg, {"z_pos": fixed["z_i"], "z_neg": fixed["z_i"],
                                         "c_pos": table[fixed["pos"]], "c_neg": table[fixed["neg"]],
                                         "mask": np.broadcast_to(fixed["w_i"][None], (3, 256))}))

    p_one, met_one = av.finetune(*args, **dict(kw, steps=150), instr_pairs=draw, instr_weight=1.0)
    assert np.isfinite(met_one["instr"])
    assert pair_loss(p_one) < pair_loss(params) - 0.05
