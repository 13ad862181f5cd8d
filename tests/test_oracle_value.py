"""experiments.oracle_value: its synthetic states against the envs' predicate, its tokens and its text vectors."""
from __future__ import annotations

import json

import numpy as np
import pytest

from envs.scene import NUM_BLOCKS
from envs.splits import COLOR_RGB, TRAIN_COLORS
from envs.tasks import ALL_SPECS, TASK_IDS
from experiments import oracle_value as ov


@pytest.fixture(scope="module")
def states():
    st = ov.sample_states(np.random.default_rng(0), 300)
    return st, ov.labels(st)


def test_every_generated_state_meets_its_own_instruction_and_not_the_near_misses(states):
    st, y = states
    assert y.shape == (300, len(ALL_SPECS)) and y.dtype == bool
    has = st["own"] >= 0
    assert has.sum() > 200 and y[np.nonzero(has)[0], st["own"][has]].all()
    modes = np.asarray(ov.MODES)[st["mode"]]
    for name in ("place", "stack"):
        assert (modes == name).sum() > 20
    task = ALL_SPECS[:, 0]
    # stacked: the reversed instruction fails, and no block is picked (it was released)
    for k in np.nonzero(modes == "stack")[0]:
        _, a, b = ALL_SPECS[st["own"][k]]
        assert not y[k, ov._spec_row(3, b, a)] and not y[k, task == TASK_IDS["pick"]].any()
    # carried over a bowl or a block: a pick success, never a place or stack success
    carry = modes == "carry"
    assert y[carry][:, task == TASK_IDS["pick"]].any(1).all()
    assert not y[carry][:, task >= TASK_IDS["place"]].any()
    # at rest nothing but (maybe) the drawer succeeds
    assert not y[modes == "rest"][:, task >= TASK_IDS["pick"]].any()
    # colours are distinct within the blocks and within the bowls, from the train palette
    assert all(len(set(r)) == NUM_BLOCKS for r in st["block_color"])
    assert np.isin(st["block_color"], TRAIN_COLORS).all() and np.isin(st["bowl_color"], TRAIN_COLORS).all()


def test_tokens_carry_each_object_colour_and_position(states):
    st, _ = states
    z = ov.tokens(st)
    assert z.shape == (300, ov.NUM_TOKENS, ov.TOKEN_DIM) and z.dtype == np.float32
    np.testing.assert_allclose(z[:, :NUM_BLOCKS, :3], COLOR_RGB[st["block_color"]])
    np.testing.assert_allclose(z[:, :NUM_BLOCKS, 3:6] * 0.1 + ov.CENTRE, st["obj"]["block_pos"], atol=1e-6)
    assert (z[:, :, 7:].sum(-1) == 1).all()  # one type per token


def test_instruction_colours_follow_the_spec(states):
    st, _ = states
    cols = ov.instruction_colors(st)
    for j, (task, a, b) in enumerate(ALL_SPECS):
        if task == TASK_IDS["stack"]:
            assert (cols[:, j, 0] == st["block_color"][:, a]).all() and (cols[:, j, 1] == st["block_color"][:, b]).all()
        if task == TASK_IDS["place"]:
            assert (cols[:, j, 1] == st["bowl_color"][:, b]).all()


def test_spec_vectors_are_one_per_instruction_whatever_the_phrasing():
    tx = ov.Texts(lambda t: np.zeros((len(t), 1), np.float32))
    v = ov.spec_vectors(tx)
    key = tx._key
    red_blue = [v[i] for (split, task, ph, a, b), i in key.items() if task == "stack" and (a, b) == (0, 2)]
    blue_red = [v[i] for (split, task, ph, a, b), i in key.items() if task == "stack" and (a, b) == (2, 0)]
    assert len(red_blue) > 20 and all((r == red_blue[0]).all() for r in red_blue)
    assert float(red_blue[0] @ blue_red[0]) < 0.7
    rows = tx.index(ov.instruction_colors(ov.sample_states(np.random.default_rng(1), 5)), "heldout_paraphrase",
                    np.random.default_rng(2))
    assert rows.shape == (5, len(ALL_SPECS))
    held = {i for (split, *_), i in key.items() if split == "heldout_paraphrase"}
    assert set(rows.ravel()) <= held


def test_train_value_reports_the_listed_steps_of_its_run(states):
    import jax

    st, y = states
    tx = ov.Texts(lambda t: np.zeros((len(t), 1), np.float32))
    seen = []  # the params are copied out: the train step donates them on the next step
    params, vcfg = ov.train_value(ov.tokens(st), y, ov.instruction_colors(st), ov.spec_vectors(tx), tx, steps=6,
                                  batch=8, listwise=1.0, seed=0, width=16, log=lambda *_: None,
                                  on_step=lambda k, p, c, loss: seen.append((k, jax.tree.map(np.array, p), c, loss)), report_at=(2, 4))
    assert [k for k, *_ in seen] == [2, 4] and all(c == vcfg and np.isfinite(loss) for _, _, c, loss in seen)
    # the params handed over are those of that step (they go on changing), not the final ones
    diff = lambda a, b: max(float(abs(x - y).max()) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))  # noqa: E731
    assert diff(seen[0][1], seen[1][1]) > 0 and diff(seen[1][1], params) > 0


def test_a_short_run_learns_from_perfect_text_and_writes_its_table(tmp_path):
    out = tmp_path / "ov.json"
    rc = ov.main(["--poolings", "spec", "--train-states", "512", "--test-states", "256", "--steps", "80",
                  "--out", str(out)])
    assert rc == 0
    res = json.loads(out.read_text())
    r = res["poolings"]["spec"]["heldout_paraphrase"]
    assert r["auc"] > 0.7                                  # chance is 0.5
    assert r["tasks"]["drawer"]["own_ranks_first"] > 0.9  # the one instruction with no object to ground
    assert "| spec (24-D) | heldout_paraphrase |" in out.with_suffix(".md").read_text()
    assert res["provenance"]["command"].startswith("python -m experiments.oracle_value")


def test_bad_arguments_exit_non_zero(tmp_path):
    with pytest.raises(SystemExit) as e:
        ov.main(["--poolings", "max", "--out", str(tmp_path / "x.json")])
    assert e.value.code == 2
    with pytest.raises(SystemExit):
        ov.main(["--steps", "0", "--out", str(tmp_path / "x.json")])
    assert not (tmp_path / "x.json").exists()
