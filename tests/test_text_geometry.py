"""experiments.text_geometry's metrics on embeddings whose structure is known."""
from __future__ import annotations

import zlib

import numpy as np

from envs.splits import COLOR_NAMES
from experiments import text_geometry


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _random_embed(texts):
    """No structure at all: one seeded random unit vector per text."""
    return _unit(np.stack([np.random.default_rng(zlib.crc32(t.encode())).normal(size=384) for t in texts]))


def _bag_of_words_embed(texts):
    """Order-free: the sum of a fixed random vector per word (like mean pooling without context)."""
    def word(w):
        return np.random.default_rng(zlib.crc32(w.encode())).normal(size=384)
    return _unit(np.stack([sum(word(w) for w in t.split()) for t in texts]))


def test_colour_words_are_found_in_a_bag_of_words_but_their_order_is_not():
    r = text_geometry.task_geometry("stack", _bag_of_words_embed)
    assert r["cosine"]["swapped"]["min"] > 0.999          # the same words in another order: the same vector
    assert r["probe_a_accuracy"] < 0.75                   # which colour is "a" is not decodable from the set alone
    assert r["nn_same_colours"] > 0.9                     # but the set of colours is
    assert 0.3 < r["nn_same_colours_in_order"] < 0.7      # and the order is a coin flip
    by_phrasing = r["nn_same_colours_in_order_by_heldout_phrasing"]
    assert len(by_phrasing) >= 6 and all(0.0 <= v <= 1.0 for v in by_phrasing.values())
    p = text_geometry.task_geometry("pick", _bag_of_words_embed)
    assert p["probe_a_accuracy"] == 1.0 and p["nn_same_colours_in_order"] == 1.0


def test_unstructured_embeddings_score_near_chance():
    r = text_geometry.task_geometry("pick", _random_embed)
    assert r["probe_a_accuracy"] < 0.35 and r["nn_same_colours"] < 0.35  # chance is 1/len(COLOR_NAMES)
    assert abs(r["cosine"]["other_a"]["mean"]) < 0.05
    assert r["heldout_texts"] == len(COLOR_NAMES) * (r["heldout_texts"] // len(COLOR_NAMES))


def test_order_pooling_keeps_the_sentence_embedding_and_separates_swapped_colours():
    """The first half of the order-pooled vector is jvf's sentence embedding (times 1/sqrt 2); the second half tells
    "the red block on the blue block" from its reverse, which mean pooling barely does."""
    from jvf import language

    texts = ["stack the red block on the blue block", "stack the blue block on the red block"]
    v = text_geometry.order_pooled_embedder()(texts)                        # [2, 768]
    mean = language.embed(texts)                                            # [2, 384]
    np.testing.assert_allclose(v[:, :384] * np.sqrt(2.0), mean, atol=2e-5)
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-5)
    assert float(mean[0] @ mean[1]) > 0.98
    assert float(v[0, 384:] @ v[1, 384:]) * 2.0 < 0.9
