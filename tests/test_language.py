"""jvf.language: all-MiniLM-L6-v2 in pure JAX against a sentence-transformers fixture (the oracle).

The fixture (tests/fixtures/minilm_reference.{npy,json}) is made by tests/fixtures/make_minilm_fixture.py in a
separate torch venv; see its docstring for the command.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from jvf import language as L

FIXTURES = Path(__file__).resolve().parent / "fixtures"


@pytest.fixture(scope="module")
def encoder() -> L.TextEncoder:
    return L.TextEncoder()


@pytest.fixture(scope="module")
def reference():
    emb = np.load(FIXTURES / "minilm_reference.npy", allow_pickle=False)
    meta = json.loads((FIXTURES / "minilm_reference.json").read_text(encoding="utf-8"))
    return meta["sentences"], emb, meta


def _fresh(encoder: L.TextEncoder) -> L.TextEncoder:
    """A second encoder sharing params and tokenizer but with an empty cache."""
    return L.TextEncoder(params=encoder.params, tokenizer=encoder.tokenizer)


@pytest.fixture(scope="module")
def ours(encoder, reference):
    sentences, _, _ = reference
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the over-long fixture sentences warn; tested separately
        return encoder.embed(sentences)


# --------------------------------------------------------------------------------------------------------------------
# Oracle: sentence-transformers
# --------------------------------------------------------------------------------------------------------------------
def test_fixture_is_what_the_tests_assume(reference):
    sentences, emb, meta = reference
    assert emb.dtype == np.float32 and emb.shape == (len(sentences), L.EMBED_DIM)
    assert len(sentences) >= 60
    assert "" in sentences and " " in sentences
    assert max(meta["n_tokens_untruncated"]) > L.MAX_SEQ_LEN  # truncation is exercised
    assert meta["max_seq_length"] == L.MAX_SEQ_LEN
    for key in ("sentence_transformers_version", "torch_version", "model_name", "command"):
        assert meta[key]


def test_matches_sentence_transformers(ours, reference):
    sentences, ref, _ = reference
    assert ours.shape == ref.shape and ours.dtype == np.float32
    cos = np.sum(ours * ref, axis=1) / (np.linalg.norm(ours, axis=1) * np.linalg.norm(ref, axis=1))
    worst = int(np.argmin(cos))
    assert cos.min() >= 0.9999, f"min cosine {cos.min():.7f} at sentence {worst}: {sentences[worst][:60]!r}"
    # Much tighter than the cosine bound: a float32 re-implementation of the same graph.
    err = np.abs(ours - ref).max(axis=1)
    assert err.max() < 1e-5, f"max |diff| {err.max():.2e} at sentence {int(np.argmax(err))}"


def test_token_ids_match_reference_lengths(encoder, reference):
    sentences, _, meta = reference
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ids = encoder.tokenize(sentences)
    want = [min(n, L.MAX_SEQ_LEN) for n in meta["n_tokens_untruncated"]]
    assert [len(x) for x in ids] == want
    assert all(x[0] == 101 and x[-1] == 102 for x in ids)  # [CLS] ... [SEP], also after truncation
    assert encoder.tokenize(["open the drawer"]) == [[101, 2330, 1996, 13065, 102]]


def test_unit_norm(ours):
    np.testing.assert_allclose(np.linalg.norm(ours, axis=1), 1.0, atol=1e-6)


def test_empty_string_embeds(encoder, ours, reference):
    sentences, _, _ = reference
    v = encoder.embed([""])
    assert v.shape == (1, L.EMBED_DIM) and np.all(np.isfinite(v))
    np.testing.assert_array_equal(v[0], ours[sentences.index("")])
    assert encoder.embed([]).shape == (0, L.EMBED_DIM)


def test_paraphrases_closer_than_unrelated(ours, reference):
    sentences, _, _ = reference
    e = {s: ours[i] for i, s in enumerate(sentences)}
    assert e["open the drawer"] @ e["pull the drawer open"] > e["open the drawer"] @ e["12345"] + 0.3


# --------------------------------------------------------------------------------------------------------------------
# Padding, batching, buckets
# --------------------------------------------------------------------------------------------------------------------
def test_padding_and_batch_invariance(encoder, reference):
    sentences, _, _ = reference
    short, long_ = "stack the yellow block on the red block", sentences[np.argmax([len(s) for s in sentences])]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        alone = _fresh(encoder).embed([short])[0]
        together = _fresh(encoder).embed([long_, short, "open the drawer"])
    np.testing.assert_allclose(together[1], alone, atol=1e-5)

    # Directly through encode_tokens: the same ids padded to 16 (B=1) and to 256 beside a full-length row (B=2).
    ids = encoder.tokenize([short])[0]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        long_ids = encoder.tokenize([long_])[0]
    assert len(long_ids) == L.MAX_SEQ_LEN
    a_tok = np.zeros((1, 16), np.int32)
    a_msk = np.zeros((1, 16), np.int32)
    a_tok[0, : len(ids)], a_msk[0, : len(ids)] = ids, 1
    b_tok = np.zeros((2, 256), np.int32)
    b_msk = np.zeros((2, 256), np.int32)
    b_tok[0], b_msk[0] = long_ids, 1
    b_tok[1, : len(ids)], b_msk[1, : len(ids)] = ids, 1
    b_tok[1, len(ids) :] = 1037  # junk ids under mask 0 must not matter either
    va = np.asarray(L.encode_tokens(encoder.params, jnp.asarray(a_tok), jnp.asarray(a_msk)))
    vb = np.asarray(L.encode_tokens(encoder.params, jnp.asarray(b_tok), jnp.asarray(b_msk)))
    np.testing.assert_allclose(vb[1], va[0], atol=1e-5)
    np.testing.assert_allclose(va[0], alone, atol=1e-5)


def test_fully_masked_row_is_zero_not_nan(encoder):
    tok = jnp.zeros((2, 16), jnp.int32)
    msk = jnp.zeros((2, 16), jnp.int32).at[0, :2].set(1)
    v = np.asarray(L.encode_tokens(encoder.params, tok, msk))
    assert np.all(np.isfinite(v))
    np.testing.assert_array_equal(v[1], 0.0)
    assert abs(np.linalg.norm(v[0]) - 1.0) < 1e-6


def test_buckets_bound_the_compiled_shapes(encoder, monkeypatch):
    shapes = []
    real = L.encode_tokens

    def spy(params, ids, mask):
        shapes.append(tuple(ids.shape))
        return real(params, ids, mask)

    monkeypatch.setattr(L, "encode_tokens", spy)
    texts = ["a", "open the drawer", "put the blue block in the green bowl", "pick up the red block please now"]
    _fresh(encoder).embed(texts)
    assert shapes == [(4, 16)]  # four lengths, one program
    shapes.clear()
    _fresh(encoder).embed(texts[:3])
    assert shapes == [(4, 16)]  # 3 rows pad to the batch bucket 4
    assert [L._bucket_length(n) for n in (2, 16, 17, 100, 256)] == [16, 16, 32, 128, 256]
    assert [L._bucket_batch(n) for n in (1, 2, 3, 5, 64)] == [1, 2, 4, 8, 64]


def test_encode_tokens_rejects_bad_shapes(encoder):
    with pytest.raises(ValueError, match=r"\[B, L\]"):
        L.encode_tokens(encoder.params, jnp.zeros((16,), jnp.int32), jnp.zeros((16,), jnp.int32))
    with pytest.raises(ValueError, match="position table"):
        L.encode_tokens(encoder.params, jnp.zeros((1, 600), jnp.int32), jnp.ones((1, 600), jnp.int32))


# --------------------------------------------------------------------------------------------------------------------
# Cache and determinism
# --------------------------------------------------------------------------------------------------------------------
def test_cache_returns_identical_arrays_without_recomputing(encoder, monkeypatch):
    enc = _fresh(encoder)
    first = enc.embed(["open the drawer", "close the drawer"])
    calls = []
    real = L.encode_tokens
    monkeypatch.setattr(L, "encode_tokens", lambda *a: calls.append(1) or real(*a))
    second = enc.embed(["close the drawer", "open the drawer", "open the drawer"])
    assert calls == []  # all hits
    np.testing.assert_array_equal(second[0], first[1])
    np.testing.assert_array_equal(second[1], first[0])
    np.testing.assert_array_equal(second[2], first[0])
    second[:] = 0.0  # the caller's array is a copy; the cache is untouched
    np.testing.assert_array_equal(enc.embed(["open the drawer"])[0], first[0])
    enc.embed(["open the drawer!"])  # a different exact string is a miss
    assert calls == [1]


def test_determinism(encoder, ours, reference):
    # Same inputs, same padded shapes -> bit-identical. (A different batch bucket may move the last ulp, which is
    # why the batch-invariance test uses a tolerance.)
    sentences, _, _ = reference
    subset = sentences[:8]
    np.testing.assert_array_equal(_fresh(encoder).embed(subset), _fresh(encoder).embed(subset))
    np.testing.assert_allclose(_fresh(encoder).embed(subset), ours[:8], atol=1e-6)
    tok = jnp.asarray(np.array([[101, 2330, 1996, 13065, 102] + [0] * 11], np.int32))
    msk = (tok > 0).astype(jnp.int32)
    a = np.asarray(L.encode_tokens(encoder.params, tok, msk))
    b = np.asarray(L.encode_tokens(encoder.params, tok, msk))
    np.testing.assert_array_equal(a, b)


# --------------------------------------------------------------------------------------------------------------------
# Instructions at the CLI boundary
# --------------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("bad", ["", "   ", "\n\t", "\x00\x07", " \r\n "])
def test_validate_rejects_empty(bad):
    with pytest.raises(L.InstructionError, match="empty"):
        L.validate_instruction(bad)


@pytest.mark.parametrize("bad", [None, 3, b"open the drawer", ["open the drawer"]])
def test_validate_rejects_non_str(bad):
    with pytest.raises(L.InstructionError, match="must be a str"):
        L.validate_instruction(bad)
    assert issubclass(L.InstructionError, ValueError)


def test_validate_cleans_without_changing_the_embedding(encoder):
    raw = "  open\x00 the\x07 drawer \n"
    clean = L.validate_instruction(raw)
    assert clean == "open the drawer"
    assert L.validate_instruction("open\tthe\ndrawer") == "open\tthe\ndrawer"  # inner whitespace is kept
    assert L.validate_instruction("打开抽屉 🤖") == "打开抽屉 🤖"
    v = _fresh(encoder).embed([raw, clean])
    np.testing.assert_allclose(v[0], v[1], atol=1e-6)


def test_overlong_instruction_warns_with_its_length(encoder, reference):
    sentences, _, meta = reference
    i = int(np.argmax(meta["n_tokens_untruncated"]))
    n = meta["n_tokens_untruncated"][i]
    with pytest.warns(UserWarning, match=rf"{n} tokens.*truncated to {L.MAX_SEQ_LEN}"):
        _fresh(encoder).embed([sentences[i]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a short instruction must not warn
        _fresh(encoder).embed(["open the drawer"])


def test_embed_rejects_bare_string_and_non_str(encoder):
    with pytest.raises(L.InstructionError, match="list of strings"):
        encoder.embed("open the drawer")
    with pytest.raises(L.InstructionError, match=r"texts\[1\]"):
        _fresh(encoder).embed(["open the drawer", 7])


# --------------------------------------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------------------------------------
def test_params_layout(encoder):
    p = encoder.params
    assert p["embeddings"]["word"].shape == (30522, 384)
    assert p["embeddings"]["position"].shape == (512, 384)
    assert p["layers"]["attn"]["q"]["w"].shape == (L.NUM_LAYERS, 384, 384)
    assert p["layers"]["ffn_in"]["w"].shape == (L.NUM_LAYERS, 384, 1536)
    assert p["layers"]["ffn_out"]["w"].shape == (L.NUM_LAYERS, 1536, 384)
    assert L.default_model_dir().name == "model"


def test_tokenizer_padding_and_truncation_reset():
    tok = L.load_tokenizer()
    assert tok.padding is None
    assert tok.truncation["max_length"] == L.MAX_SEQ_LEN
    assert len(tok.encode("open the drawer").ids) == 5  # not padded to the shipped 128


def test_bad_model_dir_is_a_clear_error(tmp_path):
    with pytest.raises(L.LanguageModelError, match="model.safetensors"):
        L.load_params(tmp_path)
