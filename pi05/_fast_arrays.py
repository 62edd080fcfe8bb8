"""Array helpers of the FAST piece cache: a vectorised hash table, growable arrays, index ranges.

Why: the cache is probed with about a million pieces per 10 000 chunks and grows in many small steps;
a sorted key array needs a full re-sort on every growth and a Python dict a Python call per piece.
"""

from __future__ import annotations

import contextlib
import gc

import numpy as np

_M1 = np.uint64(0x9E3779B97F4A7C15)
_M2 = np.uint64(0xC2B2AE3D27D4EB4F)
_M3 = np.uint64(0xBF58476D1CE4E5B9)


class KeyTable:
    """Open-addressing (linear probing) hash table from exact 128-bit keys `(k1, k2)` (uint64 each) to
    int64 values >= 0; every operation is a few numpy passes over the whole query."""

    def __init__(self, log2: int = 12):
        self._alloc(log2)
        self.size = 0

    def _alloc(self, log2: int) -> None:
        self.log2 = log2
        self.k1 = np.zeros(1 << log2, np.uint64)
        self.k2 = np.zeros(1 << log2, np.uint64)
        self.val = np.full(1 << log2, -1, np.int64)

    def _slot(self, k1: np.ndarray, k2: np.ndarray) -> np.ndarray:
        h = (k1 * _M1) ^ ((k2 ^ (k2 >> np.uint64(29))) * _M2)
        h ^= h >> np.uint64(32)
        h *= _M3
        return (h >> np.uint64(64 - self.log2)).astype(np.int64)

    def get(self, k1: np.ndarray, k2: np.ndarray) -> np.ndarray:
        """Values of the keys, -1 where absent."""
        out = np.full(k1.size, -1, np.int64)
        if not self.size or not k1.size:
            return out
        mask = (1 << self.log2) - 1
        pos = self._slot(k1, k2)
        # The first probe on whole arrays (most keys end there), the rest on the keys still probing.
        v = self.val[pos]
        hit = (self.k1[pos] == k1) & (self.k2[pos] == k2) & (v >= 0)
        out[hit] = v[hit]
        todo = np.flatnonzero((v >= 0) & ~hit)
        pos = (pos[todo] + 1) & mask
        while todo.size:
            v = self.val[pos]
            hit = (v >= 0) & (self.k1[pos] == k1[todo]) & (self.k2[pos] == k2[todo])
            out[todo[hit]] = v[hit]
            go_on = (v >= 0) & ~hit
            todo, pos = todo[go_on], (pos[go_on] + 1) & mask
        return out

    def put(self, k1: np.ndarray, k2: np.ndarray, val: np.ndarray) -> None:
        """Insert keys that are distinct and absent (the caller checked with `get`)."""
        if (self.size + k1.size) * 2 > (1 << self.log2):
            used = self.val >= 0
            old = self.k1[used], self.k2[used], self.val[used]
            log2 = self.log2
            while (self.size + k1.size) * 2 > (1 << log2):
                log2 += 1
            self._alloc(log2)
            self.size = 0
            self._insert(*old)
        self._insert(k1, k2, np.asarray(val, np.int64))

    def _insert(self, k1: np.ndarray, k2: np.ndarray, val: np.ndarray) -> None:
        mask = (1 << self.log2) - 1
        pos = self._slot(k1, k2)
        todo = np.arange(k1.size)
        while todo.size:
            p = pos[todo]
            free = self.val[p] < 0
            # One winner per free slot, without a sort: each writes its index there, the last
            # write stays; the keys are distinct, so everyone else probes on.
            cand, pc = todo[free], p[free]
            self.val[pc] = cand
            won = self.val[pc] == cand
            win, wp = cand[won], pc[won]
            self.k1[wp], self.k2[wp], self.val[wp] = k1[win], k2[win], val[win]
            todo = np.concatenate([todo[~free], cand[~won]])
            pos[todo] = (pos[todo] + 1) & mask
        self.size += k1.size


def unique_pairs(k1: np.ndarray, k2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distinct keys `(k1, k2)`: (index of one occurrence of each, in index order; inverse: which
    distinct key each input is). Linear probing in a scratch table of twice the keys' count: each
    round, keys at free slots write their index there (the last write stays), and every key whose
    slot holds an equal key is done; the others probe on. Exact keys are compared, so a hash
    collision costs a probe, never a wrong answer; about half the time of sorting a 64-bit mix."""
    n = k1.size
    log2 = max(4, (2 * n).bit_length())
    mask = (1 << log2) - 1
    h = (k1 * _M1) ^ ((k2 ^ (k2 >> np.uint64(29))) * _M2)
    h ^= h >> np.uint64(32)
    h *= _M3
    pos = (h >> np.uint64(64 - log2)).astype(np.int64)
    owner = np.full(1 << log2, -1, np.int64)
    inv = np.empty(n, np.int64)
    todo = np.arange(n)
    while todo.size:
        p = pos[todo]
        free = owner[p] < 0
        owner[p[free]] = todo[free]
        own = owner[p]
        same = (k1[own] == k1[todo]) & (k2[own] == k2[todo])
        inv[todo[same]] = own[same]
        todo = todo[~same]
        pos[todo] = (pos[todo] + 1) & mask
    rep = np.flatnonzero(inv == np.arange(n))
    rank = np.empty(n, np.int64)
    rank[rep] = np.arange(rep.size)
    return rep, rank[inv]


class Grow:
    """An append-only numpy array with amortised O(1) appends."""

    def __init__(self, dtype):
        self._a = np.zeros(1024, dtype)
        self.n = 0

    def extend(self, x: np.ndarray) -> None:
        need = self.n + x.size
        if need > self._a.size:
            grown = np.zeros(max(need, 2 * self._a.size), self._a.dtype)
            grown[: self.n] = self._a[: self.n]
            self._a = grown
        self._a[self.n : need] = x
        self.n = need

    @property
    def a(self) -> np.ndarray:
        """The live storage (valid up to `n`; indexing past it is the caller's bug)."""
        return self._a


def ranges(starts: np.ndarray, lens: np.ndarray) -> np.ndarray:
    """Concatenation of `arange(s, s + n)` for each (s, n), without a Python loop: a cumulative sum of
    ones with a jump at each range's first element (faster than repeat + arange on millions). Empty
    ranges are dropped first, only where there are any (usually none: two passes saved)."""
    starts, lens = np.asarray(starts, np.int64), np.asarray(lens, np.int64)
    if lens.size and lens.min() <= 0:
        keep = lens > 0
        starts, lens = starts[keep], lens[keep]
    if not lens.size:
        return np.zeros(0, np.int64)
    ends = np.cumsum(lens)
    step = np.ones(int(ends[-1]), np.int64)
    step[0] = starts[0]
    step[ends[:-1]] = starts[1:] - (starts[:-1] + lens[:-1] - 1)
    return np.cumsum(step, out=step)


def exclusive_cumsum(x: np.ndarray) -> np.ndarray:
    """`[0, x0, x0 + x1, ...]` with one more element than `x` (int64)."""
    out = np.zeros(x.size + 1, np.int64)
    np.cumsum(x, out=out[1:])
    return out


def text(codes: np.ndarray) -> str:
    """Code points -> str, one UTF-32 decode for all."""
    return np.ascontiguousarray(codes, dtype="<u4").tobytes().decode("utf-32-le")


@contextlib.contextmanager
def gc_paused():
    """Python's cycle collector paused: building ten thousand id lists (which hold no cycles) would
    otherwise trigger collections that scan every young list, a third of the lists' cost. Restores
    the previous state, so a caller that keeps it off is not overridden."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()
