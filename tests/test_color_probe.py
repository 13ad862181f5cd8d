"""experiments.color_probe on hand-made arrays: which success states it takes, the two counting rules, and that its
probes learn a read-out that exists (token MLP) while scoring only among the scene's colours."""
from __future__ import annotations

import numpy as np

from envs.splits import COLOR_RGB
from envs.tasks import ALL_SPECS, TASK_IDS
from experiments import color_probe as cp

PICK = np.nonzero(ALL_SPECS[:, 0] == TASK_IDS["pick"])[0]  # rows of "pick up block i"


def _data(E=2, T=5):
    """Episode 0: pick of block 1 succeeding at t = 3..5 (valid to 4); episode 1: a drawer episode, never counted."""
    succ = np.zeros((E, T + 1, len(ALL_SPECS)), bool)
    own = next(j for j in PICK if ALL_SPECS[j, 1] == 1)
    succ[0, 3:, own] = True
    succ[1, :, np.nonzero(ALL_SPECS[:, 0] == TASK_IDS["drawer"])[0][0]] = True
    instr = np.array([own, np.nonzero(ALL_SPECS[:, 0] == TASK_IDS["drawer"])[0][0]])
    return {"success": succ, "valid": np.array([4, T]), "instruction": instr,
            "block_colors": np.array([[0, 3, 5], [1, 2, 4]])}


def test_success_states_takes_own_pick_successes_up_to_valid_and_marks_bowls():
    ss = cp.success_states(_data(), bowl_colors=np.array([[3, 1], [0, 0]]))
    assert ss["ep"].tolist() == [0, 0] and ss["t"].tolist() == [3, 4]  # t = 5 is past valid_steps
    assert ss["held"].tolist() == [3, 3]  # block 1 of episode 0 is colour 3
    assert ss["scene"].tolist() == [[0, 3, 5]] * 2 and ss["bowl"].tolist() == [True, True]
    assert not cp.success_states(_data(), bowl_colors=np.array([[1, 2], [0, 0]]))["bowl"].any()


def test_rules_count_block_masks_and_palette_pixels():
    hw = 8
    seg = np.zeros((1, 1, hw, hw), np.uint8)
    seg[0, 0, 0, :4], seg[0, 0, 1, :1], seg[0, 0, 2, :3] = 1, 2, 3  # blocks show 4, 1, 3 px
    ss = {"ep": np.array([0]), "t": np.array([0]), "scene": np.array([[2, 0, 4]]), "held": np.array([0])}
    assert cp.block_mask_rule({"block_seg": seg}, ss, 10).tolist() == [0]  # block 1 (colour 0) is hidden most
    frame = np.full((1, hw, hw, 3), 128, np.uint8)  # grey: unsaturated, counted for no colour

    def paint(rows, cols, c):
        frame[0, rows, cols] = (COLOR_RGB[c, :3] * 255).astype(np.uint8)

    paint(slice(0, 2), slice(0, 4), 2)  # 8 px of colour 2
    paint(slice(2, 3), slice(0, 2), 0)  # 2 px of colour 0
    paint(slice(4, 8), slice(0, 8), 4)  # 32 px of colour 4 (a "bowl")
    assert cp.colour_pixel_rule(frame, ss["scene"], COLOR_RGB[:, :3]).tolist() == [0]
    paint(slice(2, 4), slice(0, 8), 0)  # now colour 0 shows 16 px, so colour 2 (8 px) has the fewest
    assert cp.colour_pixel_rule(frame, ss["scene"], COLOR_RGB[:, :3]).tolist() == [2]


def _token_task(M, seed):
    """Tokens [M, 6, 10]: each token the one-hot of a scene colour other than the held one, in random token order,
    so the held colour is the scene colour no token shows."""
    rng = np.random.default_rng(seed)
    scene = np.stack([rng.choice(6, 3, replace=False) for _ in range(M)])  # [M, 3]
    held = scene[np.arange(M), rng.integers(0, 3, M)]
    tok = np.zeros((M, 6, 10), np.float32)
    for i in range(M):
        shown = [c for c in scene[i] if c != held[i]]
        for n, c in enumerate(rng.permutation(shown * 3)):
            tok[i, n, c] = 1.0
    return tok, {"ep": np.arange(M) // 4, "held": held, "scene": scene, "bowl": np.zeros(M, bool)}


def test_token_mlp_learns_a_location_invariant_read_out_and_scores_among_the_scene_colours():
    tok_tr, ss_tr = _token_task(400, 0)
    tok_te, ss_te = _token_task(200, 1)
    r = cp.token_mlp_probe(tok_tr, ss_tr, tok_te, ss_te, 10, steps=300, batch=64, width=32)
    assert np.isin(r["pred"], ss_te["scene"]).all() and (r["pred"][:, None] == ss_te["scene"]).any(1).all()
    assert cp.scored(r["pred"], ss_te)["accuracy"] >= 0.95 and r["train_accuracy"] >= 0.95
    lin = cp.linear_probe(tok_tr.reshape(400, -1).astype(np.float64), ss_tr,
                          tok_te.reshape(200, -1).astype(np.float64), ss_te, 10)
    assert (lin["pred"][:, None] == ss_te["scene"]).any(1).all() and 0.0 <= lin["cv_accuracy"] <= 1.0


def test_scored_splits_by_bowl_colour():
    ss = {"held": np.array([1, 2, 3, 4]), "bowl": np.array([True, True, False, False])}
    r = cp.scored(np.array([1, 0, 3, 3]), ss)
    assert r == {"accuracy": 0.5, "accuracy_bowl_same_colour": 0.5, "accuracy_no_bowl_same_colour": 0.5}
    assert cp.pixel_tokens(np.arange(2 * 4 * 4 * 3, dtype=np.uint8).reshape(2, 4, 4, 3), 2).shape == (2, 4, 12)


def test_value_choice_is_the_block_of_the_best_scoring_pick_instruction(tiny_run):
    import jax
    import jax.numpy as jnp

    from jvf import pipeline
    from jvf import value as value_mod

    _, ckpt, cfg, _ = tiny_run
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (5, 16, 16, 3), dtype=np.uint8)
    texts = rng.normal(size=(5, len(ALL_SPECS), 384)).astype(np.float32)
    scene = np.stack([rng.choice(6, 3, replace=False) for _ in range(5)])
    got = cp.value_choice(ckpt, frames, texts, scene)
    enc_params, ecfg = pipeline.load_stage(ckpt, "encoder", cfg.encoder)
    v_params, vcfg = pipeline.load_stage(ckpt, "value", cfg.value)
    z = pipeline.encode_frames(enc_params, ecfg, jnp.asarray(frames))  # [5, N, D]
    for i in range(5):
        v = [float(value_mod.score(v_params, vcfg, z[i], jnp.asarray(texts[i, j]))) for j in PICK]
        assert got[i] == scene[i, ALL_SPECS[PICK[int(np.argmax(v))], 1]]
    assert jax.default_backend() in ("cpu", "gpu")
