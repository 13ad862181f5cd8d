"""The language pathway with perfect vision: jvf's value ensemble on privileged object tokens (#6).

Own-instruction-first is 0.46 on pick (921 scenes, GPU) and 0.00 on stack (CPU). Is that the visual latents, or can
the value not read the instruction well enough? This experiment removes vision. Each "latent" is 7 object tokens
built from the simulator's object state, with nothing to learn about seeing:

    block i  [rgb(3), (xyz - centre) / 0.1 (3), 0, type one-hot (4)]        i = 0, 1, 2
    bowl j   [rgb(3), (xyz - centre) / 0.1 (3), 0, type one-hot (4)]        j = 0, 1
    gripper  [0, 0, 0, (pad midpoint - centre) / 0.1 (3), opening, type]
    drawer   [0, 0, 0, 0, 0, 0, slide / 0.2, type]                         -> z [7, 11]

The states are synthetic but labelled by the envs' own predicate, ``envs.tasks.success_all``, on an
``ObjectState``: every one of the scene's 16 instructions is relabelled exactly as ``jvf.data`` does. Each state is
drawn in one of six modes, with the train palette and the train layout cells of ``envs.core``: rest (nothing
achieved), drawer open, block a held up (pick a), block a released in bowl b (place a b), block a released on block b
(stack a b), and block a held over bowl or block b (a pick success and a near miss for place and stack). The mode's
instruction is the state's "own" instruction, as the episode's is in ``jvf.evaluate.value_metrics``.

The value is ``jvf.value`` (attention trunk, the ``small`` config's widths, 3 members) trained with BCE over all 16
instructions of each state, phrased with random *train* phrasings, plus optionally the listwise instruction loss
(``--listwise``, as ``bce_contrast``). It is scored on fresh states with *held-out paraphrases* (and, as a reference,
train phrasings), with the metrics of ``jvf.evaluate``: success AUC, own-instruction-first in success states, and
what wins where the own instruction does not (for stack: how often the reversed instruction, b on a).

What reads the instruction (``--poolings``):
  mean        MiniLM's sentence embedding, what jvf uses (384-D; ``--text-table`` or the live model)
  mean_order  the live model's token states pooled by the mean and by relative position (768-D, see
              ``experiments.text_geometry``)
  spec        a one-hot of (task, colour a, colour b): perfect text understanding, the ceiling of this architecture

Usage:
    python -m experiments.oracle_value --text-table .jvf_text/minilm_table.npz --poolings mean,mean_order,spec \\
        --out experiments/results/oracle_value.json
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from envs import language as env_lang
from envs.scene import BLOCK_HALF, BOWL_RADIUS, NUM_BLOCKS, NUM_BOWLS
from envs.splits import COLOR_NAMES, COLOR_RGB, TRAIN_COLORS
from envs.tasks import ALL_SPECS, NUM_INSTRUCTIONS, TASK_NAMES

MODES = ("rest", "drawer", "pick", "place", "stack", "carry")
NUM_TOKENS, TOKEN_DIM = NUM_BLOCKS + NUM_BOWLS + 2, 11
CENTRE = np.array([0.38, 0.0, 0.05], np.float32)
POOLINGS = ("mean", "mean_order", "spec")
_BLOCK_CELLS = np.array([[x, y] for x in (0.33, 0.41) for y in (0.22, 0.14, 0.06)], np.float32)  # envs.core, train
_BOWL_CELLS = np.array([[0.33, -0.11], [0.43, -0.21]], np.float32)


def _spec_row(task: int, a: int, b: int) -> int:
    return int(np.nonzero((ALL_SPECS[:, 0] == task) & (ALL_SPECS[:, 1] == a) & (ALL_SPECS[:, 2] == b))[0][0])


def sample_states(rng: np.random.Generator, n: int, colors=TRAIN_COLORS) -> dict:
    """n synthetic scenes with object states -> {"obj": dict of [n, ...] arrays (envs.tasks.ObjectState fields),
    "block_color" [n, 3], "bowl_color" [n, 2], "mode" [n], "own" [n] (the mode's spec row, -1 for rest)}."""
    colors = np.asarray(colors)
    block_pos = np.zeros((n, NUM_BLOCKS, 3), np.float32)
    bowl_pos = np.zeros((n, NUM_BOWLS, 3), np.float32)
    pad = np.zeros((n, 3), np.float32)
    grip = rng.uniform(0.0, 1.0, n).astype(np.float32)
    drawer = np.where(rng.random(n) < 0.15, rng.uniform(0.12, 0.2, n), rng.uniform(0.0, 0.1, n)).astype(np.float32)
    block_color = np.stack([rng.choice(colors, NUM_BLOCKS, replace=False) for _ in range(n)])
    bowl_color = np.stack([rng.choice(colors, NUM_BOWLS, replace=False) for _ in range(n)])
    mode = rng.integers(len(MODES), size=n)
    own = np.full(n, -1, np.int64)
    for k in range(n):
        cells = _BLOCK_CELLS[rng.permutation(len(_BLOCK_CELLS))[:NUM_BLOCKS]]
        block_pos[k, :, :2] = cells + rng.uniform(-0.012, 0.012, (NUM_BLOCKS, 2))
        block_pos[k, :, 2] = BLOCK_HALF
        bowl_pos[k, :, :2] = _BOWL_CELLS[rng.permutation(NUM_BOWLS)] + rng.uniform(-0.01, 0.01, (NUM_BOWLS, 2))
        # the gripper somewhere above the table, away from every block
        pad[k] = [rng.uniform(0.3, 0.5), rng.uniform(-0.25, 0.25), rng.uniform(0.12, 0.3)]
        a, b = rng.permutation(NUM_BLOCKS)[:2]
        j = int(rng.integers(NUM_BOWLS))
        m = MODES[mode[k]]
        if m == "drawer":
            drawer[k] = rng.uniform(0.12, 0.2)
            own[k] = _spec_row(0, 0, 0)
        elif m in ("pick", "carry"):
            if m == "pick":
                xy = block_pos[k, a, :2]
            else:  # held over bowl j or over block b
                xy = bowl_pos[k, j, :2] if rng.random() < 0.5 else block_pos[k, b, :2]
            block_pos[k, a] = [*(xy + rng.uniform(-0.01, 0.01, 2)), BLOCK_HALF + rng.uniform(0.06, 0.18)]
            pad[k] = block_pos[k, a] + rng.normal(0.0, 0.004, 3)
            grip[k] = rng.uniform(0.3, 0.6)
            own[k] = _spec_row(1, a, 0)
        elif m == "place":
            r = rng.uniform(0.0, BOWL_RADIUS - 0.02)
            th = rng.uniform(0, 2 * np.pi)
            block_pos[k, a] = [*(bowl_pos[k, j, :2] + r * np.array([np.cos(th), np.sin(th)])), BLOCK_HALF + 0.004]
            own[k] = _spec_row(2, a, j)
        elif m == "stack":
            block_pos[k, a] = [*(block_pos[k, b, :2] + rng.uniform(-0.012, 0.012, 2)), 3 * BLOCK_HALF]
            own[k] = _spec_row(3, a, b)
    obj = {"block_pos": block_pos, "block_vel": np.zeros_like(block_pos), "block_yaw": np.zeros((n, NUM_BLOCKS),
           np.float32), "bowl_pos": bowl_pos, "drawer": drawer, "grip": grip, "pad_mid": pad}
    return {"obj": obj, "block_color": block_color, "bowl_color": bowl_color, "mode": mode, "own": own}


def labels(states: dict) -> np.ndarray:
    """-> bool [n, 16]: envs.tasks.success_all on every state (the envs' predicate, not a re-implementation)."""
    import jax
    import jax.numpy as jnp

    from envs.tasks import ObjectState, success_all

    obj = ObjectState(**{k: jnp.asarray(v) for k, v in states["obj"].items()})
    return np.asarray(jax.jit(jax.vmap(success_all))(obj))


def tokens(states: dict) -> np.ndarray:
    """-> [n, 7, 11] f32 object tokens (module docstring)."""
    o = states["obj"]
    n = len(o["grip"])
    z = np.zeros((n, NUM_TOKENS, TOKEN_DIM), np.float32)
    z[:, :NUM_BLOCKS, :3] = COLOR_RGB[states["block_color"]]
    z[:, :NUM_BLOCKS, 3:6] = (o["block_pos"] - CENTRE) / 0.1
    z[:, :NUM_BLOCKS, 7] = 1.0
    s = slice(NUM_BLOCKS, NUM_BLOCKS + NUM_BOWLS)
    z[:, s, :3] = COLOR_RGB[states["bowl_color"]]
    z[:, s, 3:6] = (o["bowl_pos"] - CENTRE) / 0.1
    z[:, s, 8] = 1.0
    z[:, -2, 3:6] = (o["pad_mid"] - CENTRE) / 0.1
    z[:, -2, 6] = o["grip"]
    z[:, -2, 9] = 1.0
    z[:, -1, 6] = o["drawer"] / 0.2
    z[:, -1, 10] = 1.0
    return z


def instruction_colors(states: dict) -> np.ndarray:
    """-> int [n, 16, 2]: the (a, b) palette colours each scene instruction names (0 where unused)."""
    task, a, b = ALL_SPECS[:, 0], ALL_SPECS[:, 1], ALL_SPECS[:, 2]
    bc, wc = states["block_color"], states["bowl_color"]
    ca = np.where(task[None] >= 1, bc[:, a], 0)
    cb = np.where(task[None] == 2, wc[:, np.minimum(b, NUM_BOWLS - 1)], np.where(task[None] == 3, bc[:, b], 0))
    return np.stack([ca, cb], -1)


class Texts:
    """Every text the states can be phrased with, embedded once: ``index(colors, split, rng)`` -> [n, 16] rows of
    ``vecs``, each instruction phrased with a random phrasing of the language split."""

    def __init__(self, embed, colors=TRAIN_COLORS):
        self.texts, self._key, self.phrasing = [], {}, []  # phrasing: each text's index in its split's list
        C = len(COLOR_NAMES)
        self._rows = {}  # (split, task) -> int [P, C, C]: the text row of (phrasing, colour a, colour b), -1 if none
        for split in ("train", "heldout_paraphrase"):
            for task in TASK_NAMES:
                P = len(env_lang.phrasings(task, split))
                rows = self._rows[(split, task)] = np.full((P, C, C), -1, np.int64)
                for ph in range(P):
                    for ca in colors:
                        for cb in colors:
                            t = env_lang.render_text(task, ca, cb, phrasing=ph, split=split)
                            self._key[(split, task, ph, int(ca), int(cb))] = rows[ph, ca, cb] = len(self.texts)
                            self.texts.append(t)
                            self.phrasing.append(ph)
        self.vecs = np.asarray(embed(self.texts), np.float32)  # [T, text_dim]

    def index(self, cols: np.ndarray, split: str, rng: np.random.Generator) -> np.ndarray:
        out = np.zeros((len(cols), NUM_INSTRUCTIONS), np.int64)  # [n, 16]
        for j, spec in enumerate(ALL_SPECS):
            rows = self._rows[(split, TASK_NAMES[spec[0]])]  # [P, C, C]
            ph = rng.integers(len(rows), size=len(cols))  # [n]
            out[:, j] = rows[ph, cols[:, j, 0], cols[:, j, 1]]
        if (out < 0).any():
            raise ValueError("a colour outside the palette these texts were built for")
        return out


def spec_vectors(tx: Texts) -> np.ndarray:
    """[T, 24] unit vectors: task one-hot (4), colour a one-hot (10), colour b one-hot (10), from ``tx``'s keys."""
    v = np.zeros((len(tx.texts), 4 + 2 * len(COLOR_NAMES)), np.float32)
    for (split, task, ph, ca, cb), i in tx._key.items():
        tid = TASK_NAMES.index(task)
        v[i, tid] = 1.0
        if tid >= 1:
            v[i, 4 + ca] = 1.0
        if tid >= 2:
            v[i, 4 + len(COLOR_NAMES) + cb] = 1.0
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def embedder_for(pooling: str, text_table: str | None):
    """texts -> [B, text_dim] for ``pooling`` "mean" (the table when given, else the live model) or "mean_order"
    (the live model); "spec" needs no text model."""
    if pooling == "mean":
        from jvf import language

        return language.embedder(text_table)
    from experiments.text_geometry import order_pooled_embedder

    return order_pooled_embedder()


def train_value(z_tr, y_tr, cols_tr, vecs, tx: Texts, *, steps: int, batch: int, listwise: float, seed: int,
                width: int = 64, log=print, tag: str = "oracle_value", on_step=None, report_at=()):
    """Train one value ensemble on (z_tr [n, N, D], all 16 instructions of each state phrased with random train
    phrasings, labels y_tr [n, 16]). -> (params, vcfg).

    ``on_step(step, params, vcfg, loss)`` is called after each step listed in ``report_at`` (1-based), with the
    params after that step's update and ``loss`` the batch loss that step computed (before its update): a learning
    curve within one run (the learning-rate schedule is the whole run's, so step k of a long run is not a run of k
    steps). The params are valid during the call only: the next train step donates their buffers."""
    import jax
    import jax.numpy as jnp

    from jvf import train as train_mod
    from jvf import value as value_mod

    vcfg = value_mod.ValueConfig(num_tokens=int(z_tr.shape[1]), token_dim=int(z_tr.shape[2]), text_dim=vecs.shape[1],
                                 horizon=1, td_horizon=1, width=width, heads=4, num_queries=2, head_hidden=2 * width,
                                 action_embed=4, ensemble_size=3)
    ocfg = train_mod.OptimConfig(lr=1e-3, warmup_steps=min(100, steps // 10), decay_steps=steps)
    opt = train_mod.make_optimizer(ocfg)
    table = jnp.asarray(vecs)  # [T, text_dim]

    def loss_fn(params, b, key):  # b: z [B, N, D], ti [B, 16] text rows, y [B, 16]
        c = table[b["ti"]]  # [B, 16, text_dim]
        bce, lw = value_mod.instruction_grid_losses(params, vcfg, {"z": b["z"], "c": c, "y": b["y"]})
        total, m = bce, {"bce": bce}
        if listwise > 0:
            total, m = total + listwise * lw, dict(m, listwise=lw)
        return total, m

    step = train_mod.make_train_step(loss_fn, opt, compute_dtype=jnp.float32)
    key = jax.random.key(seed)
    state = train_mod.init_train_state(key, value_mod.init(jax.random.fold_in(key, 1), vcfg), opt)
    rng = np.random.default_rng(seed)
    t0 = time.time()
    for i in range(steps):
        idx = rng.integers(len(z_tr), size=batch)
        b = {"z": jnp.asarray(z_tr[idx]), "ti": jnp.asarray(tx.index(cols_tr[idx], "train", rng)),
             "y": jnp.asarray(y_tr[idx].astype(np.float32))}
        state, met = step(state, b)
        if i == 0 or (i + 1) % max(steps // 5, 1) == 0:
            log(f"[{tag}]   step {i + 1}/{steps} loss {float(met['loss']):.4f} ({time.time() - t0:.0f} s)")
        if on_step is not None and i + 1 in report_at:
            on_step(i + 1, state.params, vcfg, float(met["loss"]))
    return state.params, vcfg


def _scorer(vcfg):
    """-> jitted (params, z [B, N, D], c [B, 16, text_dim]) -> [B, 16] ensemble-mean V logits, one per config."""
    import jax

    from jvf import value as value_mod

    if vcfg not in _SCORERS:
        _SCORERS[vcfg] = jax.jit(jax.vmap(lambda p, z, cs: jax.vmap(lambda c: value_mod.score(p, vcfg, z, c))(cs),
                                          in_axes=(None, 0, 0)))
    return _SCORERS[vcfg]


_SCORERS: dict = {}


def score_all(params, vcfg, z: np.ndarray, ti: np.ndarray, vecs: np.ndarray, chunk: int = 512) -> np.ndarray:
    """z [n, N, D], ti [n, 16] text rows of vecs -> [n, 16] ensemble-mean V logits (jvf.value.score)."""
    import jax.numpy as jnp

    table, score = jnp.asarray(vecs), _scorer(vcfg)
    return np.concatenate([np.asarray(score(params, jnp.asarray(z[i:i + chunk]), table[jnp.asarray(ti[i:i + chunk])]))
                           for i in range(0, len(z), chunk)])


def instruction_metrics(s: np.ndarray, y: np.ndarray, own: np.ndarray, ti: np.ndarray, tx: Texts, split: str) -> dict:
    """Scores s [n, 16], labels y [n, 16], own [n] (spec row, -1 for none), ti [n, 16] the text rows scored ->
    {"auc", "tasks": {task: own-first metrics over the states where the own instruction succeeds}}."""
    from jvf.evaluate import auc

    task = ALL_SPECS[:, 0]
    res = {"auc": auc(s, y)}
    has = own >= 0
    own_ok = np.zeros(len(own), bool)
    own_ok[has] = y[np.nonzero(has)[0], own[has]]
    per_task = {}
    for tid, name in enumerate(TASK_NAMES):
        sel = own_ok & (task[np.maximum(own, 0)] == tid)
        if not sel.any():
            continue
        top = s[sel].argmax(1)
        o = own[sel]
        miss = top != o
        yy = y[sel]  # [m, 16]
        ss = s[sel]
        own_s = ss[np.arange(len(o)), o]
        beats = own_s > np.where(yy, -np.inf, ss).max(1)  # above every instruction that fails there
        d = {"success_states": int(sel.sum()), "own_ranks_first": float((~miss).mean()),
             "top_is_a_success": float(yy[np.arange(len(top)), top].mean()),
             "own_beats_every_failing": float(beats.mean()),
             "auc_task": auc(s[:, task == tid], y[:, task == tid]),
             "misses_same_task_other_object": float((task[top[miss]] == tid).mean()) if miss.any() else None}
        if name in ("place", "stack"):  # by the phrasing of the own instruction (which may name b first)
            ph = np.asarray(tx.phrasing)[ti[np.nonzero(sel)[0], o]]
            d["own_ranks_first_by_phrasing"] = {
                env_lang.phrasings(name, split)[k]: round(float((~miss[ph == k]).mean()), 3)
                for k in sorted(set(ph.tolist()))}
        if name == "stack" and miss.any():  # the reversed instruction: (3, b, a)
            rev = np.array([_spec_row(3, ALL_SPECS[k, 2], ALL_SPECS[k, 1]) for k in o[miss]])
            d["misses_reversed"] = float((top[miss] == rev).mean())
        per_task[name] = d
    res["tasks"] = per_task
    return res


def train_and_score(z_tr, y_tr, cols_tr, z_te, y_te, cols_te, own_te, vecs, tx: Texts, *, steps: int, batch: int,
                    listwise: float, seed: int, width: int = 64, log=print) -> dict:
    """Train one value ensemble on (z_tr, all 16 instructions phrased with train phrasings) and score it on the
    test states under held-out and train phrasings. -> metrics by phrasing split."""
    t0 = time.time()
    params, vcfg = train_value(z_tr, y_tr, cols_tr, vecs, tx, steps=steps, batch=batch, listwise=listwise,
                               seed=seed, width=width, log=log)
    out = {}
    for split in ("heldout_paraphrase", "train"):
        ti = tx.index(cols_te, split, np.random.default_rng(seed + 7))
        out[split] = instruction_metrics(score_all(params, vcfg, z_te, ti, vecs), y_te, own_te, ti, tx, split)
    out["train_seconds"] = round(time.time() - t0, 1)
    return out


def run(poolings, *, text_table, n_train, n_test, steps, batch, listwise, seed, width=64, log=print) -> dict:
    rng = np.random.default_rng(seed)
    tr, te = sample_states(rng, n_train), sample_states(rng, n_test)
    y_tr, y_te = labels(tr), labels(te)
    # the generator's own instruction must succeed by the envs' predicate (a check that can fail)
    for st, y in ((tr, y_tr), (te, y_te)):
        has = st["own"] >= 0
        bad = ~y[np.nonzero(has)[0], st["own"][has]]
        if bad.any():
            raise RuntimeError(f"{int(bad.sum())} generated states fail their own instruction")
    z_tr, z_te = tokens(tr), tokens(te)
    cols_tr, cols_te = instruction_colors(tr), instruction_colors(te)
    res = {"states": {"train": n_train, "test": n_test, "positive_rate_train": float(y_tr.mean()),
                      "modes": list(MODES)}, "steps": steps, "batch": batch, "listwise_weight": listwise,
           "seed": seed, "width": width, "poolings": {}}
    for pooling in poolings:
        if pooling not in POOLINGS:
            raise ValueError(f"unknown pooling {pooling!r}; choose from {', '.join(POOLINGS)}")
        t0 = time.time()
        tx = Texts((lambda t: np.zeros((len(t), 1), np.float32)) if pooling == "spec"
                   else embedder_for(pooling, text_table))
        vecs = spec_vectors(tx) if pooling == "spec" else tx.vecs
        log(f"[oracle_value] {pooling}: {len(tx.texts)} texts, {vecs.shape[1]}-D ({time.time() - t0:.0f} s); "
            f"compiling and training the value ({steps} steps)")
        r = train_and_score(z_tr, y_tr, cols_tr, z_te, y_te, cols_te, te["own"], vecs, tx, steps=steps, batch=batch,
                            listwise=listwise, seed=seed, width=width, log=log)
        r["text_dim"] = int(vecs.shape[1])
        res["poolings"][pooling] = r
        h = r["heldout_paraphrase"]
        log(f"[oracle_value] {pooling}: held-out paraphrases AUC {h['auc']:.3f}; own first "
            + ", ".join(f"{k} {v['own_ranks_first']:.3f}" for k, v in h["tasks"].items()) + "; beats every failing "
            + ", ".join(f"{k} {v['own_beats_every_failing']:.3f}" for k, v in h["tasks"].items()))
    return res


def markdown(res: dict) -> str:
    from experiments.common import markdown_head

    lines = markdown_head("The value with perfect vision: privileged object tokens", res) + [
        f"{res['states']['train']} training and {res['states']['test']} test states, labelled by "
        f"envs.tasks.success_all; {res['steps']} steps of {res['batch']} states x 16 instructions; listwise "
        f"weight {res['listwise_weight']}; seed {res['seed']}.", "",
        "Own first: the state's own instruction scores highest of the 16 (jvf.evaluate's metric; another instruction "
        "that also succeeds there, e.g. an open drawer, counts as a miss). Beats failing: it scores above every "
        "instruction that fails in that state.", "",
        "| pooling | phrasings | AUC | own first: drawer / pick / place / stack | beats failing: pick / place / stack "
        "| stack misses that are the reverse |",
        "|---|---|---|---|---|---|"]
    for p, r in res["poolings"].items():
        for split in ("heldout_paraphrase", "train"):
            t = r[split]["tasks"]
            of = " / ".join(f"{t[k]['own_ranks_first']:.3f}" if k in t else "-" for k in TASK_NAMES)
            bf = " / ".join(f"{t[k]['own_beats_every_failing']:.3f}" if k in t else "-"
                            for k in ("pick", "place", "stack"))
            rev = t.get("stack", {}).get("misses_reversed")
            lines.append(f"| {p} ({r['text_dim']}-D) | {split} | {r[split]['auc']:.3f} | {of} | {bf} | "
                         f"{'-' if rev is None else f'{rev:.3f}'} |")
    for name in ("stack", "place"):
        per = {p: r["heldout_paraphrase"]["tasks"].get(name, {}).get("own_ranks_first_by_phrasing", {})
               for p, r in res["poolings"].items()}
        phr = list(next(iter(per.values()), {}))
        if not phr:
            continue
        lines += ["", f"{name}, held-out paraphrases: own first by the phrasing of the own instruction", "",
                  "| phrasing | " + " | ".join(per) + " |", "|---|" + "---|" * len(per)]
        lines += [f"| {t} | " + " | ".join(f"{per[p].get(t, float('nan')):.3f}" for p in per) + " |" for t in phr]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--poolings", default="mean,mean_order,spec")
    ap.add_argument("--text-table", default=None, help="MiniLM table for the mean pooling (else the live model)")
    ap.add_argument("--train-states", type=int, default=8192)
    ap.add_argument("--test-states", type=int, default=2048)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--listwise", type=float, default=1.0, help="weight of the listwise instruction loss (0: BCE)")
    ap.add_argument("--width", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    poolings = [p for p in args.poolings.split(",") if p]
    bad = [p for p in poolings if p not in POOLINGS]
    if bad or not poolings:
        ap.error(f"--poolings: unknown {bad}; choose from {', '.join(POOLINGS)}")
    if min(args.train_states, args.test_states, args.steps, args.batch) < 1:
        ap.error("--train-states, --test-states, --steps and --batch must be >= 1")
    if not args.out.endswith(".json"):
        ap.error("--out must end in .json (a .md table is written beside it)")
    from experiments.common import provenance, write_json_and_markdown

    res = run(poolings, text_table=args.text_table, n_train=args.train_states, n_test=args.test_states,
              steps=args.steps, batch=args.batch, listwise=args.listwise, seed=args.seed, width=args.width)
    command = "python -m experiments.oracle_value " + " ".join(sys.argv[1:] if argv is None else argv)
    res = {"provenance": dict(provenance(), command=command), **res}
    write_json_and_markdown(args.out, res, markdown(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
