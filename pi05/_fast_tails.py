"""Tail splits of the FAST piece cache: each row's trailing zero run, looked up by its length.

Why a module of its own: pi05/_fast_bpe.py cuts code strings into pieces and says why the ids are
exact; this is its step 0. Most of a smooth chunk's codes are its trailing zero run, so it is split
off where that is a zero cut, looked up by its length (unseen lengths built by pi05/_fast_zeros.py),
and where a merge crosses the split the row is settled on a segment around it (`_settle`).
`TailSplits` is a layer of `CachedBpe`, whose cut tables it uses.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable

import numpy as np

from pi05._fast_arrays import exclusive_cumsum, ranges
from pi05._fast_pieces import NCLASS
from pi05._fast_repair import RepairRounds
from pi05._fast_zeros import MAX_RUN, ZeroRuns

# A failed tail split is settled on a segment: back to a word boundary among the last _SETTLE_BACK
# ids before it, forward over the first _SETTLE_TAIL ids of the zero run.
_SETTLE_BACK = 64
_SETTLE_TAIL = 2


class TailSplits(RepairRounds):
    """Where rows' zero runs are split off, their cache entries, and the settling of failed splits."""

    # Set by CachedBpe.
    _zeros: ZeroRuns | None
    _tail_entry: np.ndarray
    _class_tables: Callable[[], tuple[np.ndarray, np.ndarray]]
    _zero_class: Callable[[], int]

    def _tail_starts(self, v: np.ndarray, ends: np.ndarray | None = None) -> np.ndarray:
        """Where each row's trailing zero run is split off (n: it is not). Most of a smooth chunk's
        codes are that run; it is looked up by its length alone, so the per-code passes below only
        see the codes before it. The split is a zero cut (two codes of the zero's class before it)."""
        b, n = v.shape
        q = np.full(b, n, np.int64)
        zc = self._zero_class()
        if not zc or n < 3:
            return q
        if ends is None:  # the last nonzero of each row: the first of the reversed row
            rev = v[:, ::-1] != self.zero
            k = rev.argmax(axis=1)
            ends = np.where(rev[np.arange(b), k], n - k, 0)
        rows = np.flatnonzero((ends >= 2) & (ends < n))
        s = ends[rows]  # one past the last nonzero
        c5, _ = self._class_tables()
        base = rows * n + s
        flat = v.reshape(-1)
        good = (c5[flat[base - 1]] == zc) & (c5[flat[base - 2]] == zc)
        q[rows[good]] = s[good]
        return q

    def _tails(self, m: np.ndarray) -> np.ndarray:
        """Cache entries of the zero runs of lengths `m` (each >= 1), encoding the unseen ones."""
        top = int(m.max()) + 1
        if self._tail_entry.size < top:
            grown = np.full(max(top, 2 * self._tail_entry.size), -1, np.int64)
            grown[: self._tail_entry.size] = self._tail_entry
            self._tail_entry = grown
        entry = self._tail_entry[m]
        miss = np.unique(m[entry < 0])
        if miss.size and self._zeros is not None and self._zero_class() and miss[-1] <= MAX_RUN:
            lists = self._zeros.encode(miss.tolist())
            ids_len = np.array([len(x) for x in lists], np.int64)
            self._tail_entry[miss] = self._append(np.fromiter(itertools.chain(*lists), np.int32), ids_len)
            entry = self._tail_entry[m]
        elif miss.size:
            zeros = np.full(int(miss.max()), self.zero, np.int32)
            self._tail_entry[miss] = self._add(zeros, np.zeros(miss.size, np.int64), miss)
            entry = self._tail_entry[m]
        return entry

    def _settle(self, v, q, toks, pre_at, pre_len, tail_entry) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rows `v` whose split at q failed its check: (their ids back to back, each row's first id,
        id counts). Only a segment around the split is settled: from the last word boundary among
        the row's last `_SETTLE_BACK` ids before it (the pre-tokenizer starts a word there, so no
        window crosses it; the row's start if none) to the end of the first `_SETTLE_TAIL` ids of
        the zero run after it. That end is a zero cut, checked like any other: rows that fail it are
        settled again up to the row's end."""
        b, n = v.shape
        flat = v.reshape(-1)
        tail_tok = self._tok.a
        t_off, t_len = self._e_off.a[tail_entry], self._e_len.a[tail_entry]
        # Candidate segment starts: the boundaries before each of the row's last k pre ids.
        k = np.minimum(pre_len, _SETTLE_BACK)
        cand = ranges(pre_at + pre_len - k, k)
        owner = np.repeat(np.arange(b), k)
        nch = self._tok_nchars[toks[cand]]
        cs = np.cumsum(nch)
        row_end = np.repeat(cs[np.cumsum(k) - 1], k)
        c = np.repeat(q, k) - (row_end - cs + nch)  # code offset of each candidate in its row
        class5, pair_cut = self._class_tables()
        at = owner * n + c
        left = class5[flat[np.maximum(at - 1, 0)]]
        word = (c == 0) | (self._tok_lead[toks[cand]] & pair_cut[left * NCLASS + class5[flat[at]]])
        start_j, start_c = np.zeros(b, np.int64), np.zeros(b, np.int64)  # row start if none
        hit = np.flatnonzero(word)  # in row order: the last write per row is its last hit
        start_j[owner[hit]] = (cand - np.repeat(pre_at, k))[hit]
        start_c[owner[hit]] = c[hit]

        def segments(sel, keep):
            """Settle rows `sel` from start to `keep` tail ids: (ids, first id per row [len + 1])."""
            pj, pa, pl = start_j[sel], pre_at[sel], pre_len[sel]
            head = pl - pj
            o = exclusive_cumsum(head + keep)
            t = np.empty(int(o[-1]), np.int32)
            t[ranges(o[:-1], head)] = toks[ranges(pa + pj, head)]
            t[ranges(o[:-1] + head, keep)] = tail_tok[ranges(t_off[sel], keep)]
            need = np.zeros(t.size, bool)
            need[o[:-1] + head] = True
            end = q[sel] + np.bincount(
                np.repeat(np.arange(sel.size), keep),
                self._tok_nchars[t[ranges(o[:-1] + head, keep)]],
                sel.size,
            ).astype(np.int64)
            seg_len = end - start_c[sel]
            seg = flat[ranges(sel * n + start_c[sel], seg_len)]
            return self._encode_rows(seg, exclusive_cumsum(seg_len), (t, need))

        rows_all = np.arange(b)
        keep = np.minimum(t_len, max(1, _SETTLE_TAIL))
        t_seg, r_seg = segments(rows_all, keep)
        seg_at, seg_len = r_seg[:-1], np.diff(r_seg)
        rest = np.flatnonzero(keep < t_len)
        if rest.size:
            ok = self._segment_end_ok(t_seg[r_seg[rest + 1] - 1], tail_tok[t_off[rest] + keep[rest]])
            again = rest[~ok]
            if again.size:
                keep[again] = t_len[again]
                t3, r3 = segments(again, keep[again])
                seg_at[again], seg_len[again] = t_seg.size + r3[:-1], np.diff(r3)
                t_seg = np.concatenate([t_seg, t3])
        # Each row: its pre ids before the segment, the segment's ids, the zero run's ids after it.
        pj, rl = start_j, t_len - keep
        o = exclusive_cumsum(pj + seg_len + rl)
        out = np.empty(int(o[-1]), np.int32)
        out[ranges(o[:-1], pj)] = toks[ranges(pre_at, pj)]
        out[ranges(o[:-1] + pj, seg_len)] = t_seg[ranges(seg_at, seg_len)]
        out[ranges(o[:-1] + pj + seg_len, rl)] = tail_tok[ranges(t_off + keep, rl)]
        return out, o[:-1], np.diff(o)

    def _segment_end_ok(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """The check at a settled segment's end (its own method so tests can fail it)."""
        return self._compatible(a, b)
