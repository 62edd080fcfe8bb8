"""FAST tokenizer: parity with the reference encodings, the reference's silent failures, properties."""

import json

import hypothesis.extra.numpy as hnp
import numpy as np
import pytest
import scipy.fft
import tokenizers
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from pi05 import fast

from .helpers import needs_oracle, ref_decode, ref_encode, smooth_chunks


def test_dct_matrix_is_orthonormal_dct2():
    c = fast.dct_matrix(13)
    np.testing.assert_allclose(c @ c.T, np.eye(13), atol=1e-13)
    x = np.random.default_rng(0).normal(size=(13, 4))
    np.testing.assert_allclose(c @ x, scipy.fft.dct(x, axis=0, norm="ortho"), atol=1e-13)


@needs_oracle
def test_oracle_exact_ids_and_decode(oracle):
    tok, d, ids = oracle
    np.testing.assert_array_equal(tok.quantize(d["chunks"]), d["quantized"])
    assert tok.encode(d["chunks"]) == ids
    actions, valid = tok.decode(ids, time_horizon=50, action_dim=7)
    assert valid.all()
    np.testing.assert_allclose(actions, d["decoded"], atol=1e-6, rtol=0)
    # and the config's shape is used when the call does not give one
    np.testing.assert_allclose(tok.decode(ids)[0], d["decoded"], atol=1e-6, rtol=0)


@needs_oracle
def test_float32_input_is_quantised_in_float64(oracle):
    tok, d, _ = oracle
    x32 = d["chunks"]
    np.testing.assert_array_equal(tok.quantize(x32), tok.quantize(x32.astype(np.float64)))


def _chunk_from_coeffs(coeff, scale):
    return scipy.fft.idct(np.asarray(coeff, float) / scale, axis=0, norm="ortho")


@needs_oracle
@pytest.mark.parametrize("dc", [72, 110])
def test_coefficient_above_trained_max_is_flagged(oracle, dc):
    tok, _, _ = oracle
    assert tok.min_token + tok.max_value == 71  # largest coefficient the vocabulary can hold
    coeff = np.zeros((50, 7))
    coeff[0, 0], coeff[3, 2] = dc, -4
    chunk = _chunk_from_coeffs(coeff, tok.scale)[None]
    # reference: no error, but some byte-level symbols vanish on encode and the decode is far off
    # (zeros, or a lone UTF-8 lead byte that decodes to U+FFFD, a huge coefficient)
    ref_ids = ref_encode(tok.bpe, chunk[0], tok.scale, tok.min_token)
    ref = ref_decode(tok.bpe, ref_ids, 50, 7, tok.scale, tok.min_token)
    assert np.abs(ref - chunk[0]).max() > 0.5
    assert not tok.representable_mask(chunk)[0]
    with pytest.raises(fast.FastEncodeError, match="cannot represent"):
        tok.encode(chunk)
    # opt-in saturation gives a valid chunk with the DC term clipped to the largest representable one
    acts, valid = tok.decode(tok.encode(chunk, on_unrepresentable="clip"))
    assert valid.all()
    assert tok.quantize(acts)[0, 0, 0] == 71 and tok.quantize(acts)[0, 3, 2] == -4


@needs_oracle
def test_coefficient_below_min_token_is_flagged(oracle):
    tok, d, _ = oracle
    chunk = d["chunks"][:1].astype(np.float64) - 2.5  # reference clamps these at min_token silently
    with pytest.raises(fast.FastEncodeError):
        tok.encode(chunk)


@needs_oracle
@pytest.mark.parametrize("corrupt", ["truncated", "doubled", "empty", "out_of_vocab", "negative", "bad_utf8"])
def test_invalid_sequences_are_flagged(oracle, corrupt):
    tok, _, ids = oracle
    seq = list(ids[3])
    lead_byte = tok.bpe.token_to_id("Â")  # byte 0xC2 alone: a UTF-8 lead byte with no continuation
    assert lead_byte is not None
    bad = {
        "truncated": seq[:-1],
        "doubled": seq + seq,
        "empty": [],
        "out_of_vocab": [*seq, 5000],  # the reference silently ignores this id
        "negative": [-1, *seq],
        "bad_utf8": [*seq[:-1], lead_byte, seq[-1]],
    }[corrupt]
    acts, valid = tok.decode([ids[0], bad], time_horizon=50, action_dim=7)
    assert valid.tolist() == [True, False]
    assert np.isfinite(acts).all() and not acts[1].any()
    with pytest.raises(fast.FastDecodeError, match="row 1"):
        tok.decode([ids[0], bad], time_horizon=50, action_dim=7, strict=True)


@needs_oracle
def test_reference_decodes_garbage_where_we_flag(oracle):
    tok, _, ids = oracle
    seq = ids[3]
    # the reference ignores out-of-vocabulary ids and returns a chunk as if nothing happened
    ref = ref_decode(tok.bpe, [*seq, 5000], 50, 7, tok.scale, tok.min_token)
    np.testing.assert_allclose(ref, ref_decode(tok.bpe, seq, 50, 7, tok.scale, tok.min_token))
    assert not tok.decode([[*seq, 5000]])[1][0]


def test_decode_needs_shape():
    tok = fast.fit(smooth_chunks(np.random.default_rng(0), 50, 8, 2), vocab_size=300)
    tok = fast.FastTokenizer(tok.bpe, scale=tok.scale, vocab_size=tok.vocab_size, min_token=tok.min_token)
    with pytest.raises(ValueError, match="time_horizon"):
        tok.decode([[1, 2]])


def test_fit_matches_reference_fit(fitted):
    """Our fit writes what the reference `UniversalActionProcessor.fit` recipe gives."""
    x = smooth_chunks(np.random.default_rng(1), 400, 10, 3)
    q = np.around(scipy.fft.dct(x, axis=1, norm="ortho") * 10).reshape(400, -1).astype(int)
    lo, hi = q.min(), q.max()
    ref = tokenizers.implementations.ByteLevelBPETokenizer()
    trainer = tokenizers.trainers.BpeTrainer(
        vocab_size=400,
        min_frequency=2,
        show_progress=False,
        special_tokens=[],
        initial_alphabet=[chr(i) for i in range(hi - lo + 1)],
        max_token_length=10000,
    )
    ref._tokenizer.train_from_iterator(("".join(map(chr, r - lo)) for r in q), trainer=trainer)
    assert fitted.min_token == lo
    assert json.loads(fitted.bpe.to_str())["model"] == json.loads(ref._tokenizer.to_str())["model"]
    assert [ref_encode(fitted.bpe, c, 10, lo) for c in x[:20]] == fitted.encode(x[:20])


def test_fit_rejects_too_small_vocab():
    with pytest.raises(ValueError, match="vocab_size"):
        fast.fit(smooth_chunks(np.random.default_rng(0), 10, 10, 2) * 50, vocab_size=64)


def test_save_load_roundtrip(fitted, tmp_path):
    fitted.save(tmp_path / "tok")
    cfg = json.loads((tmp_path / "tok" / "processor_config.json").read_text())
    assert {k: cfg[k] for k in ("scale", "vocab_size", "min_token", "time_horizon", "action_dim")} == {
        "scale": 10,
        "vocab_size": 400,
        "min_token": fitted.min_token,
        "time_horizon": 10,
        "action_dim": 3,
    }
    again = fast.load(tmp_path / "tok")
    x = smooth_chunks(np.random.default_rng(5), 30, 10, 3)
    x = x[fitted.representable_mask(x)]
    assert again.encode(x) == fitted.encode(x)
    again.save(tmp_path / "tok2")
    for name in ("tokenizer.json", "processor_config.json"):
        assert (tmp_path / "tok" / name).read_bytes() == (tmp_path / "tok2" / name).read_bytes()


def test_load_missing_files(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"processor_config\.json"):
        fast.load(tmp_path)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(hnp.arrays(np.float64, (3, 10, 3), elements=st.floats(-1, 1, allow_nan=False)))
def test_roundtrip_within_quantisation_bound(fitted, chunks):
    """Each coefficient is off by <= 0.5/scale; the orthonormal IDCT keeps L2 norms, so the chunk's
    L2 error is <= 0.5/scale * sqrt(T*D) (and so is every element's)."""
    ok = fitted.representable_mask(chunks)
    assume(ok.any())
    chunks = chunks[ok]
    acts, valid = fitted.decode(fitted.encode(chunks))
    assert valid.all()
    bound = 0.5 / fitted.scale * np.sqrt(10 * 3) + 1e-9
    assert (np.linalg.norm((acts - chunks).reshape(len(chunks), -1), axis=1) <= bound).all()
    # and the coefficients themselves come back exactly
    np.testing.assert_array_equal(fitted.quantize(acts), fitted.quantize(chunks))


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.lists(st.integers(-3, 410), max_size=40), min_size=1, max_size=4))
def test_random_sequences_flagged_or_exact(fitted, id_lists):
    acts, valid = fitted.decode(id_lists)
    assert np.isfinite(acts).all()
    for ids, a, ok in zip(id_lists, acts, valid, strict=True):
        in_vocab = all(0 <= i < fitted.num_ids for i in ids)
        text = fitted.bpe.decode(ids) if in_vocab else None
        expected = (
            in_vocab
            and "\ufffd" not in text
            and len(text) == 30
            and all(ord(c) <= fitted.max_value and fitted.representable[ord(c)] for c in text)
        )
        assert ok == expected
        if ok:  # valid rows agree with the library's own decoder
            coeff = (np.array([ord(c) for c in text]) + fitted.min_token).reshape(10, 3) / fitted.scale
            np.testing.assert_allclose(a, scipy.fft.idct(coeff, axis=0, norm="ortho"), atol=1e-12)
        else:
            assert not a.any()


def test_token_map_openpi_convention():
    m = fast.FastTokenMap(vocab_size=257152, fast_vocab_size=2048)
    assert m.to_lm([0, 1, 2047]).tolist() == [257023, 257022, 254976]
    assert m.lm_range == (254976, 257024)
    back, ok = m.from_lm([257023, 254976, 257024, 5])
    assert back.tolist()[:2] == [0, 2047] and ok.tolist() == [True, True, False, False]
    with pytest.raises(ValueError, match="fast_vocab_size"):
        fast.FastTokenMap(vocab_size=1024, fast_vocab_size=1000, num_skip=128)
    with pytest.raises(ValueError, match="FAST ids"):
        fast.FastTokenMap(vocab_size=1024, fast_vocab_size=256, num_skip=0).to_lm([256])
