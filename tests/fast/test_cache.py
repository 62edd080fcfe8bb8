"""The FAST piece cache over tokenizers' BPE (pi05/_fast_bpe.py, _fast_pieces.py, _fast_zeros.py): exact
ids against plain `tokenizers` everywhere, and each speed-up's fallback."""

import json

import numpy as np
import pytest
import tokenizers
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pi05 import fast

from .helpers import ORACLE, needs_oracle, smooth_chunks


def _plain_ids(tok, codes):
    return [tok.bpe.encode(np.asarray(r, "<u4").tobytes().decode("utf-32-le")).ids for r in codes]


@st.composite
def _code_rows(draw, alphabet, zero, n_rows=3, length=160):
    """Rows of codes from the alphabet with long zero runs mixed in, as smooth chunks have."""
    rows = []
    for _ in range(n_rows):
        row: list[int] = []
        while len(row) < length:
            if draw(st.booleans()):
                row += [zero] * draw(st.integers(1, 40))
            else:
                row += draw(st.lists(st.sampled_from(alphabet), min_size=1, max_size=6))
        rows.append(row[:length])
    return np.array(rows, np.int64)


@pytest.fixture(scope="module")
def long_fitted():
    """Long smooth chunks, so that the codes end in long zero runs (the case the cache is for)."""
    return fast.fit(smooth_chunks(np.random.default_rng(2), 300, 40, 4), vocab_size=600, scale=10)


def test_cache_is_exact_and_stable(long_fitted):
    tok = long_fitted
    assert tok.bpe_cache is not None and tok.bpe_cache.reason is None
    plain = fast.FastTokenizer(tok.bpe, scale=10, vocab_size=600, min_token=tok.min_token, cache=False)
    x = smooth_chunks(np.random.default_rng(3), 200, 40, 4)
    x = x[tok.representable_mask(x)]
    want = plain.encode(x)
    assert tok.encode(x) == want  # cold
    assert tok.bpe_cache.num_entries > 0
    assert tok.encode(x) == want  # warm, same data
    assert tok.encode(x[::-1]) == want[::-1]  # warm, other order
    assert tok.encode(x[:7]) == want[:7]
    tok.bpe_cache.clear()
    assert tok.encode(x[5:9]) == want[5:9]


def test_cache_is_thread_safe(long_fitted):
    """Data loaders encode from several threads at once (a race here once crashed training)."""
    import concurrent.futures

    tok = fast.fit(smooth_chunks(np.random.default_rng(2), 300, 40, 4), vocab_size=600, scale=10)
    plain = fast.FastTokenizer(tok.bpe, scale=10, vocab_size=600, min_token=tok.min_token, cache=False)
    parts = [smooth_chunks(np.random.default_rng(10 + i), 120, 40, 4) for i in range(8)]
    parts = [x[tok.representable_mask(x)] for x in parts]
    with concurrent.futures.ThreadPoolExecutor(4) as pool:
        got = list(pool.map(tok.encode, parts))
    assert got == [plain.encode(x) for x in parts]


def test_cache_splits_off_trailing_zero_runs_both_ways(long_fitted, monkeypatch):
    """Most rows' trailing zero run is looked up by its length; where a merge crosses that split
    (a long token spans the last nonzero code), the row is settled whole. Both paths must run here
    and give the tokenizer's ids, cold and warm."""
    tok = long_fitted
    cache = tok.bpe_cache
    assert cache is not None
    x = smooth_chunks(np.random.default_rng(7), 300, 40, 4)
    codes = tok.quantize(x[tok.representable_mask(x)]).reshape(-1, 160) - tok.min_token
    q = cache._tail_starts(codes.astype(np.int32))
    assert (q < codes.shape[1]).mean() > 0.5
    settled = []
    rows = cache._encode_rows

    def spy(flat, rs, joined=None):
        settled.append(joined is not None)
        return rows(flat, rs, joined)

    monkeypatch.setattr(cache, "_encode_rows", spy)
    want = _plain_ids(tok, codes)
    cache.clear()
    assert cache.encode(codes) == want
    assert any(settled), "no row's tail split failed its check: the settle path went untested"
    assert cache.encode(codes) == want


@pytest.mark.parametrize("which", ["long_fitted", "wide_fitted", "oracle"])
def test_zero_runs_are_the_tokenizers_bpe(which, request, monkeypatch):
    """Zero runs are built from the vocabulary's zero-only tokens by the cut rule, without BPE on
    them (pi05/_fast_zeros.py): every length must be the tokenizer's ids, also with a search that
    explains no run (every run then comes from tokenizers)."""
    if which == "oracle" and ORACLE is None:
        pytest.skip("FAST oracle not found")
    tok = request.getfixturevalue(which)
    tok = tok[0] if which == "oracle" else tok
    cache = tok.bpe_cache
    assert cache is not None and cache._zeros is not None
    zeros = cache._zeros
    lengths = [*range(1, 700), 1000, 1296, 1297, 1600, 2500]
    z = chr(cache.zero)
    want = [e.ids for e in tok.bpe.encode_batch([z * n for n in lengths])]
    cache.clear()
    assert zeros.encode(lengths[::-1])[::-1] == want
    assert zeros.encode(lengths) == want  # from the memo
    zeros.clear()
    monkeypatch.setattr(zeros, "_ok", set())
    assert zeros.encode(lengths[200:260]) == want[200:260]
    assert zeros.fallbacks > 0


@pytest.mark.parametrize(("back", "tail_ids"), [(1, 1), (4, 1), (64, 2), (64, 10**6)])
def test_failed_tail_splits_settle_on_segments(long_fitted, monkeypatch, back, tail_ids):
    """A failed tail split is settled on a segment from a word boundary before it (the row start if
    none among the last `back` ids) over the first `tail_ids` ids of the zero run; where the
    segment's end fails its check, the row is settled to its end. Each mix gives the tokenizer's
    ids, cold and warm."""
    from pi05 import _fast_tails

    monkeypatch.setattr(_fast_tails, "_SETTLE_BACK", back)
    monkeypatch.setattr(_fast_tails, "_SETTLE_TAIL", tail_ids)
    tok = long_fitted
    cache = tok.bpe_cache
    assert cache is not None
    x = smooth_chunks(np.random.default_rng(8), 300, 40, 4)
    codes = tok.quantize(x[tok.representable_mask(x)]).reshape(-1, 160) - tok.min_token
    want = _plain_ids(tok, codes)
    cache.clear()
    assert cache.encode(codes) == want
    assert cache.encode(codes[::-1]) == want[::-1]
    if tail_ids == 1:  # every segment end fails: all rows go on to their end
        monkeypatch.setattr(cache, "_segment_end_ok", lambda a, b: np.zeros(a.size, bool))
        cache.clear()
        assert cache.encode(codes) == want


@pytest.mark.parametrize("which", ["long_fitted", "wide_fitted"])
def test_table_of_all_pairs_is_the_spine_check(which, request):
    """Small vocabularies get every pair's merge-crossing check at construction (two steps over whole
    rows); it must be the pairwise spine check `_crosses` on every pair."""
    tok = request.getfixturevalue(which)
    rules = tok.bpe_cache._rules
    assert rules._all
    n = rules.num_ids
    a, b = np.divmod(np.arange(n * n), n)
    step = 1 << 16
    crosses = np.concatenate(
        [rules._crosses(a[s : s + step], b[s : s + step]) for s in range(0, n * n, step)]
    )
    np.testing.assert_array_equal(rules._compat, np.where(crosses, 2, 1))
    assert 0.01 < crosses.mean() < 0.99


def test_cache_is_shared_across_row_lengths(long_fitted):
    """One cache serves chunks of any shape: piece keys do not depend on the row length (a layout
    per length once let a long-lead piece of one shape collide with a long piece of another)."""
    tok = long_fitted
    cache = tok.bpe_cache
    assert cache is not None
    zero = -tok.min_token
    near = [c for c in range(zero - 3, zero + 4) if tok.representable[c]]
    rng = np.random.default_rng(5)
    cache.clear()
    for n in (160, 20, 300, 3, 2, 161, 40):
        rows = _near_zero_rows(int(rng.integers(1 << 30)), 0.7, near, zero, n_rows=6, length=n)
        rows[0, n // 2 :] = zero  # long trailing runs and long leads
        rows[1, : n - 1] = zero
        rows[2, :] = zero
        assert cache.encode(rows) == _plain_ids(tok, rows), n
    # The collision once possible: with lead bits from the row length, a 17-code piece of a 20-code
    # row and a piece of (last code + 1) zeros before its first 16 codes, in a 300-code row, packed
    # to the same key.
    cls = cache.classes()
    same = [c for c in near if c != zero and cls[c] == cls[zero]]
    assert same, "the fixture's zero has no neighbours of its class"
    c = rng.choice(same, 17)
    a = np.array([[*c, zero, zero, zero]])
    b = np.full((1, 300), zero)
    b[0, :2] = c[:2]
    b[0, 2 + c[-1] + 1 : 2 + c[-1] + 17] = c[:16]
    cache.clear()
    assert cache.encode(a) == _plain_ids(tok, a)
    assert cache.encode(b) == _plain_ids(tok, b)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_cache_matches_tokenizers_on_any_codes(long_fitted, data):
    """Any representable codes (spaces, apostrophes, control characters and digits included)."""
    tok = long_fitted
    alphabet = np.flatnonzero(tok.representable[: tok.max_value + 1]).tolist()
    codes = data.draw(_code_rows(alphabet, -tok.min_token))
    assert tok.bpe_cache.encode(codes) == _plain_ids(tok, codes)


@needs_oracle
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_cache_matches_tokenizers_on_oracle_codes(oracle, data):
    """The oracle's zero coefficient is the letter F: letter-class cuts, contractions ('s, 'll)."""
    tok = oracle[0]
    alphabet = np.flatnonzero(tok.representable[: tok.max_value + 1]).tolist()
    contractions = [[39, ord(c)] for c in "stmd"] + [[39, ord(a), ord(b)] for a, b in ("re", "ve", "ll")]
    codes = data.draw(_code_rows(alphabet, -tok.min_token))
    extra = data.draw(st.lists(st.sampled_from(contractions), max_size=6))
    for i, c in enumerate(extra):  # drop contractions into the rows
        pos = (37 * i) % (codes.shape[1] - 3)
        codes[i % len(codes), pos : pos + len(c)] = c
    assert tok.bpe_cache.encode(codes) == _plain_ids(tok, codes)


@pytest.fixture(scope="module")
def wide_fitted():
    """Shifted chunks: the zero coefficient is ')' (other class) and codes reach 2-byte UTF-8."""
    x = smooth_chunks(np.random.default_rng(2), 300, 40, 4)
    x[:, :, :2] += 2.5
    return fast.fit(x, vocab_size=800, scale=10)


def _near_zero_rows(seed, p_zero, near, zero, n_rows=4, length=200):
    """Rows like the dense middle of a smooth chunk: short zero runs between codes next to zero, where
    merges cross most cuts and the repair windows grow. (Built from a drawn seed: drawing each code
    through hypothesis makes examples too large for it.)"""
    rng = np.random.default_rng(seed)
    return np.where(rng.random((n_rows, length)) < p_zero, zero, rng.choice(np.array(near), (n_rows, length)))


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**32 - 1), p_zero=st.floats(0.2, 0.9), wide=st.booleans())
def test_cache_matches_tokenizers_near_zero(long_fitted, wide_fitted, seed, p_zero, wide):
    tok = wide_fitted if wide else long_fitted
    zero = -tok.min_token
    near = [c for c in range(max(0, zero - 8), zero + 9) if tok.representable[c]]
    if wide:  # 2-byte UTF-8 codes of the other class, next to 1-byte ones
        near += [c for c in (0xD7, 0xF7, 0xA7, 0xB6) if tok.representable[c]]
    codes = _near_zero_rows(seed, p_zero, near, zero)
    tok.bpe_cache.clear()  # cold: every window goes through tokenizers
    assert tok.bpe_cache.encode(codes) == _plain_ids(tok, codes)
    assert tok.bpe_cache.encode(codes[::-1]) == _plain_ids(tok, codes[::-1])  # warm


@pytest.mark.parametrize(("near_tokens", "local_ratio"), [(1, 1), (2, 1), (16, 1), (16, 10**9)])
def test_repair_rounds_near_and_whole_agree(long_fitted, wide_fitted, monkeypatch, near_tokens, local_ratio):
    """Repair rounds with few failing boundaries work near them (`_repair_near`), falling back to a
    round over the whole block where a window end lies farther than `_NEAR` tokens: every mix of
    the two (always near, near with 1-2 tokens of search so the fallback runs, never near) must
    give the tokenizer's ids on rows where most cuts fail, and on smooth chunks."""
    from pi05 import _fast_repair

    monkeypatch.setattr(_fast_repair, "_NEAR", near_tokens)
    monkeypatch.setattr(_fast_repair, "_LOCAL_RATIO", local_ratio)
    for tok in (long_fitted, wide_fitted):
        zero = -tok.min_token
        near = [c for c in range(max(0, zero - 8), zero + 9) if tok.representable[c]]
        for seed, p_zero in ((0, 0.3), (1, 0.6), (2, 0.85)):
            codes = _near_zero_rows(seed, p_zero, near, zero, n_rows=6, length=300)
            tok.bpe_cache.clear()
            assert tok.bpe_cache.encode(codes) == _plain_ids(tok, codes)
        x = smooth_chunks(np.random.default_rng(4), 100, 40, 4)
        x = x[tok.representable_mask(x)]
        codes = tok.quantize(x).reshape(x.shape[0], -1) - tok.min_token
        tok.bpe_cache.clear()
        assert tok.bpe_cache.encode(codes) == _plain_ids(tok, codes)


def test_exactness_tests_catch_a_broken_cut_rule(long_fitted, monkeypatch):
    """The checks are what make the ids exact: a cache that trusts every cut (no merge-crossing
    check) gives other ids on smooth chunks and on near-zero rows, so the tests above would fail."""
    from pi05._fast_bpe import CachedBpe

    tok = long_fitted
    zero = -tok.min_token
    cache = CachedBpe(tok.bpe, zero=zero, max_code=tok.max_value)
    monkeypatch.setattr(cache, "_compatible", lambda a, b: np.ones(a.size, bool))
    x = smooth_chunks(np.random.default_rng(3), 200, 40, 4)
    codes = tok.quantize(x[tok.representable_mask(x)]).reshape(-1, 160) - tok.min_token
    assert cache.encode(codes) != _plain_ids(tok, codes)
    near = [c for c in range(zero - 4, zero + 5) if tok.representable[c]]
    rows = _near_zero_rows(0, 0.6, near, zero, n_rows=20)
    assert cache.encode(rows) != _plain_ids(tok, rows)
    monkeypatch.undo()
    assert cache.encode(rows) == _plain_ids(tok, rows)


def test_cache_falls_back_when_preconditions_fail(fitted):
    cfg = json.loads(fitted.bpe.to_str())
    cfg["pre_tokenizer"]["add_prefix_space"] = True  # every piece would get its own prefix space
    bpe = tokenizers.Tokenizer.from_str(json.dumps(cfg))
    tok = fast.FastTokenizer(
        bpe, scale=10, vocab_size=400, min_token=fitted.min_token, time_horizon=10, action_dim=3
    )
    assert tok.bpe_cache is not None and "add_prefix_space" in (tok.bpe_cache.reason or "")
    x = smooth_chunks(np.random.default_rng(4), 20, 10, 3)
    x = x[tok.representable_mask(x)]
    codes = tok.quantize(x).reshape(len(x), -1) - tok.min_token
    assert tok.encode(x) == [bpe.encode(s).ids for s in ("".join(map(chr, r)) for r in codes)]


@needs_oracle
def test_decode_table_path_equals_byte_path(oracle):
    """Ids that are whole UTF-8 decode through the id -> code point table; forcing every row through
    the byte path gives the same actions and the same flags (incl. split UTF-8 and bad sequences)."""
    tok, _, ids = oracle
    lead = tok.bpe.token_to_id("Â")
    rng = np.random.default_rng(0)
    seqs = [list(s) for s in ids]
    seqs += [s[:-1] for s in ids[:3]] + [[*ids[4][:-1], lead, ids[4][-1]], [*ids[5], 5000], []]
    for _ in range(20):  # random ids spliced in, partial-UTF-8 tokens included
        s = list(ids[rng.integers(len(ids))])
        s[rng.integers(len(s))] = int(rng.integers(tok.num_ids))
        seqs.append(s)
    fast_acts, fast_valid = tok.decode(seqs, time_horizon=50, action_dim=7)
    assert fast_valid[: len(ids)].all() and not fast_valid[len(ids) : len(ids) + 6].any()
    assert ORACLE is not None
    slow = fast.load(ORACLE)
    slow._id_whole[:] = False
    slow_acts, slow_valid = slow.decode(seqs, time_horizon=50, action_dim=7)
    np.testing.assert_array_equal(fast_valid, slow_valid)
    np.testing.assert_array_equal(fast_acts, slow_acts)
    assert not tok._id_whole.all()  # the oracle has ids that are part of a UTF-8 sequence


def test_key_table_put_get_and_growth():
    """The cache's hash table: exact keys, values kept through growth, absent keys -1, crowded slots."""
    from pi05._fast_arrays import KeyTable

    rng = np.random.default_rng(0)
    table = KeyTable(log2=4)
    keys = np.unique(rng.integers(0, 1 << 20, (3000, 2)).astype(np.uint64), axis=0)
    keys[:50, 0] = keys[0, 0]  # pairs sharing one half
    keys = np.unique(keys, axis=0)
    vals = rng.permutation(keys.shape[0]).astype(np.int64)
    for part in np.array_split(np.arange(keys.shape[0]), 7):
        assert (table.get(keys[part, 0], keys[part, 1]) == -1).all()
        table.put(keys[part, 0], keys[part, 1], vals[part])
    np.testing.assert_array_equal(table.get(keys[:, 0], keys[:, 1]), vals)
    assert table.size == keys.shape[0] and (1 << table.log2) >= 2 * table.size
    other = keys.copy()
    other[:, 1] += np.uint64(1 << 21)
    assert (table.get(other[:, 0], other[:, 1]) == -1).all()


def test_shifted_codes_range_and_row_ends(long_fitted, monkeypatch):
    """The encoder's one pass over blocks of rows gives the shifted codes, their min / max and each
    row's end of nonzero codes; the cache's tail split from those ends equals its own search. Blocks
    of 3 rows, so that rows of every kind (all zeros too) fall in several blocks."""
    tok = long_fitted
    monkeypatch.setattr(fast, "_BLOCK_CODES", 3 * 160)
    x = smooth_chunks(np.random.default_rng(11), 40, 40, 4)
    x = x[tok.representable_mask(x)]
    x[3] = 0.0  # a row of zeros only: no nonzero code, end 0
    v, lo, hi, ends = tok._shifted(x)
    want = (tok.quantize(x) - tok.min_token).reshape(len(x), -1)
    np.testing.assert_array_equal(v, want)
    assert (lo, hi) == (want.min(), want.max())
    nz = want != -tok.min_token
    want_ends = np.where(nz.any(axis=1), want.shape[1] - nz[:, ::-1].argmax(axis=1), 0)
    np.testing.assert_array_equal(ends, want_ends)
    assert ends[3] == 0
    cache = tok.bpe_cache
    assert cache is not None
    np.testing.assert_array_equal(cache._tail_starts(v, ends), cache._tail_starts(v))


@pytest.mark.parametrize("where", ["nan", "inf", "both_infs", "late_block"])
def test_non_finite_chunks_raise(long_fitted, monkeypatch, where):
    """NaN / inf are found from the DC coefficients (all weights positive), in any block, also where
    +inf and -inf meet in one column; a finite value that overflows is unrepresentable instead."""
    tok = long_fitted
    monkeypatch.setattr(fast, "_BLOCK_CODES", 4 * 160)
    x = smooth_chunks(np.random.default_rng(12), 30, 40, 4)
    x = x[tok.representable_mask(x)]
    row = len(x) - 1 if where == "late_block" else 1
    x[row, 5, 2] = np.inf if where == "inf" else np.nan
    if where == "both_infs":
        x[row, 5, 2], x[row, 9, 2] = np.inf, -np.inf
    with pytest.raises(fast.FastEncodeError, match="NaN or inf"):
        tok.encode(x)
    y = smooth_chunks(np.random.default_rng(12), 30, 40, 4)
    y = y[tok.representable_mask(y)]
    y[1, 5, 2] = y[1, 6, 2] = 1e308
    with (
        np.errstate(over="ignore", invalid="ignore"),
        pytest.raises(fast.FastEncodeError, match="cannot represent"),
    ):
        tok.encode(y)


def test_zero_cut_rule_for_runs_of_two(long_fitted, monkeypatch):
    """Zero cuts go before runs of at least `min_zero_run` zeros within a row; the rule for 2 (one
    AND) must equal the general one (a window sum of zeros), and both must give the tokenizer's ids."""
    tok = long_fitted
    cache = tok.bpe_cache
    assert cache is not None
    x = smooth_chunks(np.random.default_rng(13), 60, 40, 4)
    codes = (tok.quantize(x[tok.representable_mask(x)]) - tok.min_token).reshape(-1, 160).astype(np.int32)
    flat, rs = codes.reshape(-1), np.arange(0, codes.size + 1, 160)
    _, check2, _, _ = cache._cuts(flat, rs)
    zero = flat == cache.zero
    nxt = np.append(zero[1:], False)
    nxt[rs[1:] - 1] = False  # the run must lie within the row
    monkeypatch.setattr(cache, "min_zero_run", 1)
    _, check1, _, _ = cache._cuts(flat, rs)
    np.testing.assert_array_equal(check2, check1 & nxt)
    assert check2.sum() > 0 and (check1 & ~nxt).sum() > 0
    monkeypatch.setattr(cache, "min_zero_run", 2)
    want = _plain_ids(tok, codes)
    cache.clear()
    assert cache.encode(codes) == want


def test_long_pieces_ending_in_zero_runs_keyed_by_run_length(long_fitted):
    """Pieces too long to pack that end in a long zero run (settled tail splits' windows) are keyed
    by the text before the run and the run's length: pieces with the same head and other run lengths,
    or all zeros, must get their own entries, each the tokenizer's ids, cold and warm."""
    from pi05 import _fast_pieces

    tok = long_fitted
    cache = tok.bpe_cache
    assert cache is not None
    z = cache.zero
    heads = [[z + 1] * 20, [z + 1, z - 1, z + 2] * 6, []]
    pieces = [h + [z] * k for h in heads for k in (_fast_pieces._KEY_TRAIL - 1, 40, 41, 300)]
    pieces += [[z] * 5 + h + [z] * 64 for h in heads[:2]]  # a lead too
    flat = np.array([c for p in pieces for c in p], np.int32)
    lens = np.array([len(p) for p in pieces], np.int64)
    starts = np.concatenate([[0], np.cumsum(lens)[:-1]])
    nonzero = np.append(np.flatnonzero(flat != z), flat.size)
    keys = cache._key_strings(flat, nonzero, starts, lens)
    assert len(set(keys)) == len(pieces)
    assert sum("\U0010fffe" in k for k in keys) == len(pieces) - len(heads)
    want = _plain_ids(tok, pieces)
    for _ in range(2):  # cold, then from the dict
        entry = cache._lookup_strings(flat, nonzero, starts, lens)
        got = [
            cache._tok.a[cache._e_off.a[e] : cache._e_off.a[e] + cache._e_len.a[e]].tolist() for e in entry
        ]
        assert got == want
    cache.clear()


def test_ranges_is_concatenated_aranges():
    """`ranges` (every index gather of the cache): with and without empty ranges, all empty, none."""
    from pi05._fast_arrays import ranges

    rng = np.random.default_rng(3)
    starts = rng.integers(0, 1000, 500)
    for lens in (rng.integers(1, 9, 500), rng.integers(0, 4, 500), np.zeros(500, np.int64)):
        want = np.concatenate([np.arange(s, s + n) for s, n in zip(starts, lens, strict=True)])
        np.testing.assert_array_equal(ranges(starts, lens), want.astype(np.int64))
    assert ranges(np.zeros(0, np.int64), np.zeros(0, np.int64)).size == 0
