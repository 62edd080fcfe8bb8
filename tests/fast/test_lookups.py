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


def test_id_lists_hold_plain_shared_ints(long_fitted):
    """The id lists are built from one Python int per id (no int allocated per id): they are plain
    `int`s, equal to tokenizers' ids, and the same id is the same object in every row."""
    tok = long_fitted
    x = _chunks(tok, 7)
    want = _plain(tok).encode(x)
    tok.bpe_cache.clear()
    got = tok.encode(x)
    assert got == want
    assert all(type(i) is int for row in got for i in row)
    first: dict[int, int] = {}
    for row in got:
        for i in row:
            assert first.setdefault(i, id(i)) == id(i)
    assert max(first) > 256  # ids beyond CPython's small-int cache are shared too
