"""Repair rounds of the FAST piece cache: settle the checked cuts of a flat token sequence.

Why a module of its own: pi05/_fast_bpe.py cuts code strings into pieces and says why the ids are
exact (its docstring: the cut rule and `_compatible`); this is step 2 there, the rounds that replace
the tokens at each failing cut by the BPE of their joined text (a window, cached like a piece) until
every checked cut passes. `RepairRounds` is a layer of `CachedBpe`, whose cut tables it uses.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from pi05._fast_arrays import exclusive_cumsum, ranges
from pi05._fast_pieces import PieceCache

# Repair rounds with fewer failing boundaries than 1 / _LOCAL_RATIO of the tokens work near them,
# looking at most _NEAR tokens away for a window's ends.
_LOCAL_RATIO = 64
_NEAR = 16


class RepairRounds(PieceCache):
    """`_encode_rows`: BPE of rows of codes from cached pieces, with every checked cut settled."""

    # Set by CachedBpe.
    _tok_nchars: np.ndarray
    _tok_lead: np.ndarray
    _cuts: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]

    def _encode_rows(
        self, flat: np.ndarray, rs: np.ndarray, joined: tuple[np.ndarray, np.ndarray] | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """BPE of the rows `flat[rs[i] : rs[i + 1]]`: (ids back to back, each row's first id [b + 1]).
        `joined`: (ids, boundaries to check) that the caller already has, instead of the pieces'."""
        cut, check, word, edge = self._cuts(flat, rs)
        nonzero = np.append(np.flatnonzero(flat != self.zero), flat.size)
        if joined is None:
            starts = np.flatnonzero(cut)
            lens = np.diff(starts, append=flat.size)
            entry = self._lookup(flat, nonzero, starts, lens)
            tl = self._e_len.a[entry]
            first = exclusive_cumsum(tl)
            toks = self._tok.a[ranges(self._e_off.a[entry], tl)]
            need = np.zeros(toks.size, bool)
            need[first[:-1][check[starts]]] = True
        else:
            toks, need = joined
        idx = np.flatnonzero(need)
        cpos = None  # token starts in codes, once the rounds go local
        while idx.size:
            bad = idx[~self._compatible(toks[idx - 1], toks[idx])]
            if not bad.size:
                break
            # The first round of a block touches windows all over it; later ones (and the few
            # boundaries of a settled tail split) only a few, so they work near them.
            if cpos is None and bad.size * _LOCAL_RATIO > toks.size:
                toks, need = self._repair(flat, nonzero, toks, bad, word, edge)
                idx = np.flatnonzero(need)
                continue
            if cpos is None:
                cpos = exclusive_cumsum(self._tok_nchars[toks])
            out = self._repair_near(flat, nonzero, toks, cpos, bad, word, edge)
            if out is None:  # a window reaches past the search: one round on the whole block
                toks, need = self._repair(flat, nonzero, toks, bad, word, edge)
                idx, cpos = np.flatnonzero(need), None
            else:
                toks, cpos, idx = out
        if cpos is None:
            cpos = exclusive_cumsum(self._tok_nchars[toks])
        # Row r + 1 starts at the first token that starts a code point at or after rs[r + 1] (a
        # token holding only the tail of a code point's UTF-8 counts half a code point earlier).
        at = 2 * cpos[:-1] - ~np.take(self._tok_lead, toks)  # take: faster on an int32 index
        ends = np.searchsorted(at, 2 * rs[1:])
        return toks, np.concatenate([[0], ends])

    def _repair(self, flat, nonzero, toks, bad, word, edge) -> tuple[np.ndarray, np.ndarray]:
        """Replace the two tokens at each failing boundary by the BPE of their text, grown to the
        nearest boundaries where a window may end; return the new tokens and the boundaries to check.
        Windows that overlap, or touch at a boundary that is not a word boundary, are one window; no
        window holds a word boundary (those are window ends), so windows never cross words."""
        nt = toks.size
        cpos = exclusive_cumsum(self._tok_nchars[toks])  # [nt + 1], the last is the block's end
        aligned = np.append(np.take(self._tok_lead, toks), True)
        end_at = np.flatnonzero(aligned & edge[cpos])  # boundaries a window may end at (0 and nt too)
        lo = end_at[np.searchsorted(end_at, bad - 1, side="right") - 1]
        hi = end_at[np.searchsorted(end_at, bad + 1)]
        if lo.size > 1:  # bad is sorted, so lo and hi are too
            touch = lo[1:] == hi[:-1]
            safe_touch = aligned[lo[1:]] & word[cpos[lo[1:]]]
            alone = np.append(True, (lo[1:] > hi[:-1]) | (touch & safe_touch))
            last = np.append(alone[1:], True)
            lo, hi = lo[alone], hi[last]
        entry = self._lookup(flat, nonzero, cpos[lo], cpos[hi] - cpos[lo])
        sl = self._e_len.a[entry]
        # Output: kept run 0, window 0, kept run 1, window 1, ..., kept run k.
        keep_at = np.append(0, hi)
        keep_len = np.append(lo, nt) - keep_at
        lens = np.empty(2 * lo.size + 1, np.int64)
        lens[0::2], lens[1::2] = keep_len, sl
        at = exclusive_cumsum(lens)
        out = np.empty(int(at[-1]), np.int32)
        out[ranges(at[:-1][0::2], keep_len)] = toks[ranges(keep_at, keep_len)]
        out[ranges(at[1:-1:2], sl)] = self._tok.a[ranges(self._e_off.a[entry], sl)]
        need = np.zeros(out.size + 1, bool)
        need[at[1:-1:2]] = ~(aligned[lo] & word[cpos[lo]])
        need[at[2:-1:2]] |= ~(aligned[hi] & word[cpos[hi]])
        return out, need[:-1]

    def _repair_near(self, flat, nonzero, toks, cpos, bad, word, edge):
        """`_repair` for a few failing boundaries: the same windows, found by looking at most
        `_NEAR` tokens away from each and spliced in, so the round costs one copy of the block's
        tokens instead of several passes over them. Returns (tokens, their starts in codes [nt + 1],
        boundaries to check), or None where some window end lies farther away."""
        nt = toks.size
        lead = self._tok_lead

        def allowed(j):  # boundary j (0..nt) may end a window (as `end_at` in `_repair`)
            return np.where(j < nt, lead[toks[np.minimum(j, nt - 1)]], True) & edge[cpos[j]]

        steps = np.arange(_NEAR)
        back = np.maximum(bad[:, None] - 1 - steps, 0)
        fwd = np.minimum(bad[:, None] + 1 + steps, nt)
        ok_b, ok_f = allowed(back), allowed(fwd)
        if not (ok_b.any(axis=1).all() and ok_f.any(axis=1).all()):
            return None
        lo = back[np.arange(bad.size), ok_b.argmax(axis=1)]
        hi = fwd[np.arange(bad.size), ok_f.argmax(axis=1)]

        def aligned_word(j):  # a word boundary at a code point boundary: never checked
            return np.where(j < nt, lead[toks[np.minimum(j, nt - 1)]], True) & word[cpos[j]]

        if lo.size > 1:  # the same merging of windows as `_repair`
            touch = lo[1:] == hi[:-1]
            alone = np.append(True, (lo[1:] > hi[:-1]) | (touch & aligned_word(lo[1:])))
            last = np.append(alone[1:], True)
            lo, hi = lo[alone], hi[last]
        entry = self._lookup(flat, nonzero, cpos[lo], cpos[hi] - cpos[lo])
        e_off, e_len = self._e_off.a[entry], self._e_len.a[entry]
        tok_store = self._tok.a
        keep_at, keep_end = np.append(0, hi).tolist(), np.append(lo, nt).tolist()
        w_at, w_end = e_off.tolist(), (e_off + e_len).tolist()
        blank = np.zeros(int(e_len.max()), np.int64)
        parts, cparts = [toks[: keep_end[0]]], [cpos[: keep_end[0]]]
        for k in range(lo.size):  # windows and the kept runs after them: views, one copy at the end
            parts += [tok_store[w_at[k] : w_end[k]], toks[keep_at[k + 1] : keep_end[k + 1]]]
            cparts += [blank[: w_end[k] - w_at[k]], cpos[keep_at[k + 1] : keep_end[k + 1]]]
        cparts.append(cpos[nt:])
        out, ocpos = np.concatenate(parts), np.concatenate(cparts)
        # New index of each window's first token, and of the token after it; the windows' starts.
        start = lo + exclusive_cumsum(e_len - (hi - lo))[:-1]
        end = start + e_len
        inside = ranges(start, e_len)
        n_in = self._tok_nchars[out[inside]]
        before = exclusive_cumsum(n_in)[:-1]
        ocpos[inside] = np.repeat(cpos[lo] - before[exclusive_cumsum(e_len)[:-1]], e_len) + before
        check = np.concatenate([start[~aligned_word(lo)], end[~aligned_word(hi) & (end < out.size)]])
        return out, ocpos, np.unique(check)

    # ---- may a merge cross the cut between a piece ending in token a and one starting with b? ----

    def _compatible(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return self._rules.compatible(a, b)
