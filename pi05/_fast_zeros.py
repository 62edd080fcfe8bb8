"""Exact BPE of runs of the zero code, built from the vocabulary's zero-only tokens.

Why: each row's trailing zero run (three quarters of a smooth 50 x 32 chunk's codes) is looked up by
its length alone, and a fresh cache meets a few hundred new lengths of ~1200 zeros per 10 000 chunks:
a third of the codes it sends to `tokenizers`. Their BPE is short (FAST vocabularies learn zero runs
of up to the whole tail: `=` * 1169 may be one token, `=` * 1000 is 512 + 256 + 128 + 64 + 32 + 8)
and is found here from shorter runs with the cache's own cut rule, without running BPE on them.

How (every step exact; pi05/_fast_bpe.py proves the cut rule):
- Runs up to `_BASE` zeros are encoded by `tokenizers` (one short call).
- A zero-only token t = merge(x, y) of more than `_BASE` zeros is the whole BPE of its text when x
  and y are the BPE of theirs and `MergeRules.merges_whole(x, y)`: (x, y) fires and no other merge
  across the cut does. Such tokens are the "singles".
- A run of L zeros is a single's run (l >= 2 zeros) followed by the run of L - l zeros when the
  single and the first token of that run are `compatible`: a cut inside a zero run has two zeros on
  its left and one on its right, so that is the cut rule. Singles are tried longest first, and only
  against first tokens no longer than themselves (those are the splits that explain runs; checking
  all pairs cost more than the search); a run no split explains goes to `tokenizers` (none did on
  the fitted tokenizers we tried, for every length up to 1600).
"""

from __future__ import annotations

import bisect
import itertools
from collections.abc import Callable

import numpy as np

from pi05._fast_arrays import ranges
from pi05._fast_merges import MergeRules

# Runs up to this many zeros come from `tokenizers` directly.
_BASE = 32
# Longer runs take the piece path (the split search recurses about L / longest single deep).
MAX_RUN = 1 << 13


class ZeroRuns:
    """BPE ids of runs of one code that is a single UTF-8 byte; `encode(lengths)` -> id lists."""

    def __init__(
        self, rules: MergeRules, zero_tokens: dict[int, int], encode: Callable[[list[int]], list[list[int]]]
    ):
        """`zero_tokens`: run length -> id of the vocabulary's zero-only tokens; `encode(lengths)`:
        `tokenizers`' ids of those runs."""
        self._rules = rules
        self._encode = encode
        self._tokens = zero_tokens
        # Facts about the tokenizer, found once: the short runs, the singles, the joinable pairs.
        self._base = self._start()
        self.clear()

    def clear(self) -> None:
        """Forget the runs found since (the tables made at construction stay)."""
        self._memo = dict(self._base)
        self.fallbacks = 0  # runs no split explained (sent to tokenizers)

    def _start(self) -> dict[int, list[int]]:
        memo = dict(zip(range(1, _BASE + 1), self._encode(list(range(1, _BASE + 1))), strict=True))
        rules = self._rules
        by_len = sorted(self._tokens.items())
        single = {ln: memo[ln] == [t] for ln, t in by_len if ln <= _BASE}
        long = [(ln, t) for ln, t in by_len if ln > _BASE]
        if long:
            ids = np.array([t for _, t in long], np.int64)
            x, y = rules.creator_l[ids], rules.creator_r[ids]
            whole = rules.merges_whole(x, y).tolist()
            length = {t: ln for ln, t in by_len}
            for (ln, t), xi, yi, w in zip(long, x.tolist(), y.tolist(), whole, strict=True):
                lx, ly = length.get(xi, 0), length.get(yi, 0)  # parts of a zero-only token are zero-only
                single[ln] = bool(w and single.get(lx, False) and single.get(ly, False))
                if single[ln]:
                    memo[ln] = [t]
        self._singles = [ln for ln in sorted(single, reverse=True) if single[ln] and ln >= 2]
        self._neg_singles = [-ln for ln in self._singles]  # ascending, for bisect
        # Splits are tried longest single first, so the rest's first token is rarely longer than the
        # single: only those pairs are checked (a pair left out can only cost a `tokenizers` call).
        first_len = np.array(sorted(self._tokens), np.int64)
        firsts = np.array([self._tokens[ln] for ln in first_len.tolist()], np.int64)
        head_len = np.array(self._singles, np.int64)
        count = np.searchsorted(first_len, head_len, side="right")
        h = np.repeat(head_len, count)
        f = firsts[ranges(np.zeros(count.size, np.int64), count)]
        ok = rules.compatible(np.array([self._tokens[ln] for ln in h.tolist()], np.int64), f)
        self._ok = set(zip(h[ok].tolist(), f[ok].tolist(), strict=True))
        return memo

    def encode(self, lengths: list[int]) -> list[list[int]]:
        for n in sorted(set(lengths)):
            self._run(n)
        return [self._memo[n] for n in lengths]

    def _run(self, n: int) -> None:
        """Fill memo[n], the shorter runs it needs first (an explicit stack: runs may be long)."""
        memo = self._memo
        stack = [n]
        while stack:
            m = stack[-1]
            if m in memo:
                stack.pop()
                continue
            # Singles shorter than m, longest first (they are sorted longest first).
            for ln in itertools.islice(self._singles, bisect.bisect_left(self._neg_singles, -m + 1), None):
                rest = memo.get(m - ln)
                if rest is None:
                    stack.append(m - ln)  # come back to m once it is known
                    break
                if (ln, rest[0]) in self._ok:
                    memo[m] = [self._tokens[ln], *rest]
                    break
            else:  # no split explains the run
                memo[m] = self._encode([m])[0]
                self.fallbacks += 1
