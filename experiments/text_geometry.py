"""Issue 6: does the instruction embedding carry the colour words the value must ground?

    python -m experiments.text_geometry --text-table .jvf_text/minilm_table.npz \
        --out experiments/results/text_geometry_minilm.json

The value reads an instruction only through its MiniLM embedding c (mean-pooled, unit norm). On pick it ranks the
right task first but the wrong colour, and on stack it never ranks a succeeding instruction first. This script asks
whether c itself separates what the value must separate, with no vision involved. For each task it reports:

* cosine similarities between instructions of the same phrasing that differ only in colours: one colour changed
  (``a`` or ``b``), and for place/stack the two colours swapped ("the red block on the blue block" against "the blue
  block on the red block"); against those of the same colours in two different phrasings;
* colour retrieval across phrasings: for every held-out-paraphrase text, whether its nearest train-phrasing text
  (cosine) names the same colours, and separately the same (a, b) in the same order;
* a linear probe (ridge, one-vs-rest over the colour names) fitted on the train phrasings' embeddings and scored on
  the held-out paraphrases: is colour ``a`` (and ``b``) linearly decodable from c?

Writes the JSON and a markdown table beside it.
"""
from __future__ import annotations

import argparse
import sys

import numpy as np

from envs import language as env_lang
from envs.splits import COLOR_NAMES
from experiments.common import provenance, write_json_and_markdown

COLOR_TASKS = ("pick", "place", "stack")


def _texts(task: str, split: str) -> list[tuple[int, int, int, str]]:
    """(phrasing, a, b, text) for every phrasing of ``split`` and every ordered colour pair a != b."""
    n = len(COLOR_NAMES)
    pairs = [(a, a) for a in range(n)] if task == "pick" else [(a, b) for a in range(n) for b in range(n) if a != b]
    return [(ph, a, b, env_lang.render_text(task, a, b, phrasing=ph, split=split))
            for ph in range(len(env_lang.phrasings(task, split))) for a, b in pairs]


def _ridge_accuracy(x_tr: np.ndarray, y_tr: np.ndarray, x_te: np.ndarray, y_te: np.ndarray, lam: float = 1e-2):
    """One-vs-rest ridge on centred features: x [M, F], y [M] ints -> accuracy of argmax on the test rows."""
    mu = x_tr.mean(0)
    xt, xe = x_tr - mu, x_te - mu
    onehot = np.eye(len(COLOR_NAMES))[y_tr]                                  # [M, C]
    w = np.linalg.solve(xt.T @ xt + lam * len(xt) * np.eye(xt.shape[1]), xt.T @ (onehot - onehot.mean(0)))
    return float(np.mean(np.argmax(xe @ w, axis=1) == y_te))


def order_pooled_embedder():
    """texts -> [B, 768] unit vectors: MiniLM's token states (live model) pooled twice, by the mean (the sentence
    embedding jvf uses) and by the mean weighted with each token's relative position minus 1/2, each part unit norm.
    Swapping two words flips their share of the second part, so it keeps the word order that mean pooling drops."""
    import jax
    import jax.numpy as jnp

    from jvf import language

    enc = language.default_encoder()

    def one(ids, mask):                                                     # [L], [L] -> [768]
        h = language.token_states(enc.params, ids, mask)                    # [L, 384]
        m = mask.astype(jnp.float32)                                        # [L]
        n = jnp.maximum(m.sum(), 1.0)
        r = jnp.arange(ids.shape[0]) / jnp.maximum(n - 1.0, 1.0) - 0.5      # relative position - 1/2 on real tokens
        mean = (h * m[:, None]).sum(0) / n                                  # [384]
        order = (h * (m * r)[:, None]).sum(0) / n                           # [384]
        unit = lambda v: v / jnp.maximum(jnp.linalg.norm(v), 1e-12)       # noqa: E731
        return jnp.concatenate([unit(mean), unit(order)]) / jnp.sqrt(2.0)

    fn = jax.jit(jax.vmap(one))

    def embed(texts):
        ids = enc.tokenize(list(texts))
        L = max(len(t) for t in ids)
        tok = np.full((len(ids), L), language.PAD_ID, np.int32)            # [B, L]
        mask = np.zeros((len(ids), L), np.int32)                            # [B, L]
        for i, t in enumerate(ids):
            tok[i, :len(t)], mask[i, :len(t)] = t, 1
        return np.concatenate([np.asarray(fn(jnp.asarray(tok[i:i + 256]), jnp.asarray(mask[i:i + 256])))
                               for i in range(0, len(ids), 256)]).astype(np.float32)

    return embed


def task_geometry(task: str, embed) -> dict:
    tr, te = _texts(task, "train"), _texts(task, "heldout_paraphrase")
    e_tr = embed([t for *_, t in tr])                                        # [M, 384], unit norm
    e_te = embed([t for *_, t in te])                                        # [M', 384]
    ph_, a_, b_ = (np.array([r[k] for r in tr]) for k in range(3))        # [M] each
    eq = lambda v, w: v[:, None] == w[None, :]                               # noqa: E731  [M, M]
    once = np.triu(np.ones((len(tr), len(tr)), bool), k=1)                  # [M, M] each unordered pair once
    pair = once & eq(ph_, ph_)                                               # ... of the same phrasing
    if task == "pick":
        masks = {"other_a": pair}
    else:  # a != b in every text, so these three are disjoint
        masks = {"other_a": pair & eq(b_, b_) & ~eq(a_, a_), "other_b": pair & eq(a_, a_) & ~eq(b_, b_),
                 "swapped": pair & eq(b_, a_) & eq(a_, b_)}
    masks["same_colours_other_phrasing"] = once & ~eq(ph_, ph_) & eq(a_, a_) & eq(b_, b_)
    gram = e_tr @ e_tr.T                                                     # [M, M] cosines
    sims = {k: gram[masks[k]] if k in masks else np.zeros(0) for k in
            ("other_a", "other_b", "swapped", "same_colours_other_phrasing")}
    n_ph = len(env_lang.phrasings(task, "train"))
    nn = np.argmax(e_te @ e_tr.T, axis=1)                                    # nearest train text per held-out text
    same_set = [{tr[j][1], tr[j][2]} == {a, b} for (_, a, b, _), j in zip(te, nn)]
    same_order = [(tr[j][1], tr[j][2]) == (a, b) for (_, a, b, _), j in zip(te, nn)]
    held_phrasings = env_lang.phrasings(task, "heldout_paraphrase")
    in_order_by_phrasing = {held_phrasings[ph]: float(np.mean([o for (p2, *_), o in zip(te, same_order) if p2 == ph]))
                            for ph in range(len(held_phrasings))}
    ya_tr, ya_te = np.array([a for _, a, _, _ in tr]), np.array([a for _, a, _, _ in te])
    out = {"train_texts": len(tr), "heldout_texts": len(te), "train_phrasings": n_ph,
           "cosine": {k: ({"mean": float(np.mean(v)), "min": float(np.min(v)), "max": float(np.max(v)), "n": len(v)}
                          if len(v) else None) for k, v in sims.items()},
           "nn_same_colours": float(np.mean(same_set)), "nn_same_colours_in_order": float(np.mean(same_order)),
           "nn_same_colours_in_order_by_heldout_phrasing": in_order_by_phrasing,
           "probe_a_accuracy": _ridge_accuracy(e_tr, ya_tr, e_te, ya_te)}
    if task != "pick":
        yb_tr, yb_te = np.array([b for _, _, b, _ in tr]), np.array([b for _, _, b, _ in te])
        out["probe_b_accuracy"] = _ridge_accuracy(e_tr, yb_tr, e_te, yb_te)
    return out


def markdown(res: dict) -> str:
    def c(r, k):
        v = r["cosine"][k]
        return f"{v['mean']:.3f}" if v else "-"

    lines = ["# Instruction embeddings: do they separate the colours the value must ground?", "",
             f"`{res['provenance']['command']}`", "",
             f"Git revision {res['provenance']['git_revision']}; embeddings from {res['embeddings']}; "
             f"{len(COLOR_NAMES)} colour names; every ordered colour pair.", "",
             "Mean cosine similarity of unit-norm MiniLM embeddings, same phrasing unless named; nearest train "
             "phrasing of each held-out paraphrase; ridge probe of the colour words, fitted on the train phrasings and "
             "scored on the held-out paraphrases (chance 0.1).", "",
             "| task | one colour changed (a) | one colour changed (b) | colours swapped | same colours, other "
             "phrasing | held-out text's nearest train text has the same colours / in order | probe a / b |",
             "|---|---|---|---|---|---|---|"]
    for task, r in res["tasks"].items():
        pb = f" / {r['probe_b_accuracy']:.3f}" if "probe_b_accuracy" in r else ""
        lines.append(f"| {task} | {c(r, 'other_a')} | {c(r, 'other_b')} | {c(r, 'swapped')} | "
                     f"{c(r, 'same_colours_other_phrasing')} | {r['nn_same_colours']:.3f} / "
                     f"{r['nn_same_colours_in_order']:.3f} | {r['probe_a_accuracy']:.3f}{pb} |")
    lines += ["", "Held-out text's nearest train text has the same colours in order, by held-out phrasing:", "",
              "| task | phrasing | in order |", "|---|---|---|"]
    for task, r in res["tasks"].items():
        if task != "pick":
            lines += [f"| {task} | {ph} | {v:.3f} |"
                      for ph, v in r["nn_same_colours_in_order_by_heldout_phrasing"].items()]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.text_geometry", description=__doc__.split("\n")[0])
    ap.add_argument("--text-table", default=None, help="npz from `python -m jvf.language table` (else live MiniLM)")
    ap.add_argument("--pooling", default="mean", choices=("mean", "mean_order"),
                    help="mean: jvf's sentence embedding (table or live); mean_order: the live model's token states "
                         "pooled by the mean and by relative position (768-D, see order_pooled_embedder)")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    from jvf.language import InstructionError, LanguageModelError, embedder

    if args.pooling == "mean_order" and args.text_table:
        ap.error("--pooling mean_order runs the live MiniLM; leave out --text-table")
    try:
        embed = embedder(args.text_table) if args.pooling == "mean" else order_pooled_embedder()
        tasks = {task: task_geometry(task, embed) for task in COLOR_TASKS}
    except (InstructionError, LanguageModelError) as e:
        print(f"error: {e}", file=sys.stderr, flush=True)
        return 2
    command = "python -m experiments.text_geometry " + " ".join(argv if argv is not None else sys.argv[1:])
    res = {"provenance": dict(provenance(), command=command),
           "embeddings": (f"text table {args.text_table}" if args.text_table else "live MiniLM") +
                         (", mean-pooled" if args.pooling == "mean" else
                          ", token states pooled by the mean and by relative position (768-D)"),
           "pooling": args.pooling,
           "colours": list(COLOR_NAMES), "tasks": tasks}
    write_json_and_markdown(args.out, res, markdown(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
