"""Cold-path speed-ups of the FAST piece cache (pi05/_fast_pieces.py, _fast_bpe.py): each one against
plain `tokenizers`, and checks that fail where the speed-up is wrong."""

import numpy as np
import pytest

from pi05 import fast

from .helpers import smooth_chunks


@pytest.fixture(scope="module")
def long_fitted():
    return fast.fit(smooth_chunks(np.random.default_rng(2), 300, 40, 4), vocab_size=600, scale=10)


def _chunks(tok, seed, n=120):
    x = smooth_chunks(np.random.default_rng(seed), n, 40, 4)
    return x[tok.representable_mask(x)]


def _plain(tok):
    return fast.FastTokenizer(tok.bpe, scale=10, vocab_size=600, min_token=tok.min_token, cache=False)


def test_unseen_short_pieces_are_deduplicated_by_the_direct_table(long_fitted, monkeypatch):
    """A cold block meets each short piece many times: the direct table sends each distinct one to
    `tokenizers` once, and every copy gets its entry. Checked by counting what `_add` receives."""
    tok = long_fitted
    cache = tok.bpe_cache
    assert cache is not None and cache._direct.size  # the 7-bit codes of this vocabulary
    x = _chunks(tok, 5)
    want = _plain(tok).encode(x)
    sent: list[tuple[int, ...]] = []
    real_add = type(cache)._add

    def counting_add(self, flat, starts, lens):
        for s, n in zip(starts.tolist(), lens.tolist(), strict=True):
            sent.append(tuple(flat[s : s + n].tolist()))
        return real_add(self, flat, starts, lens)

    monkeypatch.setattr(type(cache), "_add", counting_add)
    cache.clear()
    assert tok.encode(x) == want
    assert len(sent) == len(set(sent))  # no piece encoded twice
    filled = cache._direct[cache._direct != -1]
    assert filled.size and (filled >= 0).all() and filled.max() < cache.num_entries  # no marker left
    assert tok.encode(x) == want  # warm


def test_direct_table_markers_are_undone_when_encoding_raises(long_fitted, monkeypatch):
    """If `tokenizers` fails on a new short piece, the direct table keeps no marker of it (a marker
    read as an entry would give another piece's ids later)."""
    tok = long_fitted
    cache = tok.bpe_cache
    assert cache is not None
    x = _chunks(tok, 6)
    want = _plain(tok).encode(x)
    real_add = type(cache)._add

    def failing_add(self, flat, starts, lens):
        raise RuntimeError("boom")

    cache.clear()
    monkeypatch.setattr(type(cache), "_add", failing_add)
    with pytest.raises(RuntimeError, match="boom"):
        tok.encode(x)
    assert (cache._direct == -1).all()
    monkeypatch.setattr(type(cache), "_add", real_add)
    assert tok.encode(x) == want


def test_word_cuts_from_pair_bits_equal_the_pair_table(long_fitted):
    """`_cuts` reads the word-cut table as the bits of one integer: on codes of every class (and
    every class pair), its word boundaries equal the table looked up per code pair."""
    cache = long_fitted.bpe_cache
    assert cache is not None
    class5, pair_cut = cache._class_tables()
    assert pair_cut.any() and not pair_cut.all()
    rng = np.random.default_rng(0)
    f = rng.integers(0, cache.max_code + 1, 5000).astype(np.int32)
    rs = np.array([0, 1700, 3100, 5000])
    word = cache._cuts(f, rs)[2]
    want = np.ones(f.size + 1, bool)
    want[1:-1] = pair_cut[class5[f[:-1]].astype(np.int64) * 5 + class5[f[1:]]]
    want[rs[:-1]] = True
    c = class5[f]
    assert len({(a, b) for a, b in zip(c[:-1].tolist(), c[1:].tolist(), strict=True)}) >= 10
    np.testing.assert_array_equal(word, want)


@pytest.mark.parametrize("threads", [1, 2, 3])
def test_words_reach_the_model_split_at_nul_only(long_fitted, monkeypatch, threads):
    """Unseen one-word pieces go to the model as NUL-joined strings (one per thread): replayed with
    the whole-tokenizer fallback disabled, so a wrong split or group boundary cannot hide behind
    it, each piece's ids equal `tokenizers` on the piece alone."""
    tok = long_fitted
    cache = tok.bpe_cache
    assert cache is not None
    calls = []
    real = type(cache)._encode_words

    def spy(self, codes, nbytes, flat, starts, lens):
        calls.append((codes.copy(), nbytes.copy(), flat.copy(), starts.copy(), lens.copy()))
        return real(self, codes, nbytes, flat, starts, lens)

    monkeypatch.setattr(type(cache), "_encode_words", spy)
    cache.clear()
    tok.encode(_chunks(tok, 8))
    monkeypatch.undo()
    assert calls and max(c[1].size for c in calls) > 20
    threads_before, cache.threads = cache.threads, threads
    monkeypatch.setattr(cache, "_encode_strings", lambda s: pytest.fail("fell back to whole strings"))
    try:
        for codes, nbytes, flat, starts, lens in calls:
            ids, n_ids = cache._encode_words(codes, nbytes, flat, starts, lens)
            want = [
                tok.bpe.encode(np.asarray(flat[s : s + n], "<u4").tobytes().decode("utf-32-le")).ids
                for s, n in zip(starts.tolist(), lens.tolist(), strict=True)
            ]
            assert n_ids.tolist() == [len(w) for w in want]
            assert ids.tolist() == [i for w in want for i in w]
    finally:
        cache.threads = threads_before


@pytest.mark.parametrize("bits", [2, 7, 11])
def test_packed_keys_equal_the_per_piece_layout(bits):
    """The hash table's keys, packed round by round on pieces sorted by rest length, equal the
    layout written out per piece: rest code i + 1 at bits * i of w1 (then of w2, below the lead)."""
    from pi05._fast_pieces import _LEAD_BITS, PieceCache

    rng = np.random.default_rng(bits)
    k1, k2 = 64 // bits, (64 - _LEAD_BITS) // bits
    flat = rng.integers(0, (1 << bits) - 1, 4000).astype(np.int32)
    m = 600
    rest_len = rng.integers(0, k1 + k2 + 3, m)
    rest_start = rng.integers(0, flat.size - rest_len.max(), m)
    lead = rng.integers(0, 40, m)
    lead[:5] = 1 << _LEAD_BITS  # too long a lead: not packable
    w1, w2, packable = PieceCache._packed_keys(flat, rest_start, rest_len, lead, bits)
    assert packable.any() and not packable.all()
    for i in np.flatnonzero(packable).tolist():
        a, b = 0, int(lead[i]) << (bits * k2)
        for j, c in enumerate(flat[rest_start[i] : rest_start[i] + rest_len[i]].tolist()):
            if j < k1:
                a |= (c + 1) << (bits * j)
            else:
                b |= (c + 1) << (bits * (j - k1))
        assert (int(w1[i]), int(w2[i])) == (a, b), i
    assert (packable == ((rest_len <= k1 + k2) & (lead < (1 << _LEAD_BITS)))).all()
