"""Exact, cached byte-pair encoding of FAST code strings through Hugging Face `tokenizers`.

Why: BPE inside `tokenizers` dominates FAST encoding. Smooth chunks are mostly runs of the zero
coefficient, and the ByteLevel pre-tokenizer leaves them as one long word (~1400 of the 1600 codes
of a 50 x 32 chunk), which BPE rebuilds merge by merge for every chunk. The same short pieces recur
across chunks, so we cut each code string into pieces, BPE-encode each distinct piece once with the
tokenizer itself, and reuse its ids. Every id still comes from `tokenizers`; nothing here merges.

How (per block of rows, all steps vectorised over the block):
0. Split off each row's trailing zero run (three quarters of a smooth chunk's codes) where that is a
   zero cut: it is looked up by its length alone (unseen lengths are built from the vocabulary's
   zero-only tokens, pi05/_fast_zeros.py), so the per-code passes below see only the codes before
   it. The split is checked like any zero cut; where it fails (15 % of 50 x 32 rows: a long token
   spans the last nonzero code), both sides' ids are joined and settled by the repair of step 2 on
   a segment of the row (`_settle`, pi05/_fast_tails.py: from a word boundary before the split to a
   checked zero cut).
1. Cut where the pre-tokenizer must start a new word (word cuts: never checked) and before every
   zero run inside a word (zero cuts: checked). Look each piece up; unseen pieces go to `tokenizers`.
2. The block is now a flat token sequence. Every checked boundary between two tokens a | b is tested
   with `_compatible(a, b)` (below). Where it fails, the two tokens are replaced by the BPE of their
   joined text (a window, also cached: windows are two or three tokens and recur a lot), grown to
   the nearest boundaries where a cut is allowed, and the window's new edges are checked next round.
   Rounds end when every checked boundary passes; each round only grows windows, so they end. The
   first round works on the whole block, later ones (a few boundaries) near them (the rounds are in
   pi05/_fast_repair.py).
   For vocabularies up to 2048 ids, `_compatible` is one lookup in a table of all pairs built with
   the tokenizer (pi05/_fast_merges.py); `clear()` keeps it, as it depends on the tokenizer alone.

Why the ids are the tokenizer's ids for the whole string:
- Word cuts: where the GPT-2 regex of the ByteLevel pre-tokenizer must start a new word, i.e. the
  regex class (letter, number, other) changes between two non-space characters and the left one is
  not an apostrophe (which can open a contraction), before whitespace after a non-whitespace, and
  after an apostrophe before a digit (`_class_tables`). Both sides then pre-tokenize as in the whole
  string (no cut after whitespace: its lookahead would see across). BPE never crosses words.
- Zero cuts and window edges split a word inside a run of the zero coefficient's class, with two more
  characters of that class on the left (so no contraction such as 'll is split) and one on the right
  (not an apostrophe): the pre-tokenizer then gives each side the same words as the whole string,
  except that the split word becomes two (greedy class runs; no lookahead crosses them).
- A split word's BPE equals the concatenation of its sides' BPE iff no merge crosses the cut.
  `tokenizers` applies merges lowest rank first, leftmost on ties, and a merge ranks after the merges
  that built its parts (checked). So, until a merge crosses the cut, each side evolves as it does
  alone, and its edge symbol runs through the spine of the final edge token's merge tree (right
  spine on the left, left spine on the right). A crossing merge (x, y) of rank m fires iff both are
  current when m pops: m < rank of x's successor and m <= rank of y's successor (x is left of the
  crossing pair, so ties go to x's own merge first and to the crossing pair before y's).
  `_compatible` checks every spine pair. By induction over cuts, a sequence whose every checked
  boundary passes is the whole string's BPE; a boundary inside one BPE result needs no check.
Unseen pieces that are one word each go to the tokenizer's own model, pre-tokenized (`_encode_words`;
the piece store is pi05/_fast_pieces.py).
The preconditions (plain BPE, ByteLevel pre-tokenizer with the regex and without a prefix space, no
normaliser, added tokens, truncation or padding, one merge per token, ranks after their parts) are
checked from the tokenizer's JSON (pi05/_fast_merges.py); if one fails, `reason` says which and every
string goes to `tokenizers` whole.
"""

from __future__ import annotations

import json
import os
import threading

import numpy as np
import tokenizers

from pi05._fast_arrays import Grow, KeyTable, exclusive_cumsum, gc_paused, ranges, text
from pi05._fast_merges import MergeRules, byte_level_tables, unsupported
from pi05._fast_pieces import _DIRECT_CODE_BITS, _DIRECT_LEAD_BITS, NCLASS
from pi05._fast_tails import TailSplits
from pi05._fast_zeros import ZeroRuns

__all__ = ["CachedBpe", "byte_level_tables"]

_APOSTROPHE = ord("'")
# Cache bounds: beyond these the piece cache starts over (memory stays bounded on endless streams).
_MAX_ENTRIES = 1 << 21
_BLOCK_CODES = 1 << 20


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


class CachedBpe(TailSplits):
    """`encode(codes [B, N]) -> B id lists`, equal to `bpe.encode_batch` on the code strings."""

    def __init__(self, bpe: tokenizers.Tokenizer, *, zero: int, max_code: int, threads: int | None = None):
        self.bpe = bpe
        self.zero = int(zero)
        self.max_code = int(max_code)
        # Inputs per `tokenizers` call: it runs one per Rayon thread (one per core unless
        # RAYON_NUM_THREADS / TOKENIZERS_PARALLELISM say otherwise); 1 keeps BPE on one thread.
        self.threads = max(1, int(threads if threads is not None else min(8, _cores())))
        self.min_zero_run = 2
        cfg = json.loads(bpe.to_str())
        self.reason = unsupported(cfg)
        self._rules = MergeRules(bpe, cfg["model"] if self.reason is None else {})
        self.reason = self.reason or self._rules.reason
        r = self._rules
        self._tok_nbytes, self._tok_nchars, self._tok_lead = r.tok_nbytes, r.tok_nchars, r.tok_lead
        if self.reason is None:
            # The same model, words split at NUL only (`_encode_words`); the ids are the model's.
            nul = {"type": "CharDelimiterSplit", "delimiter": "\x00"}
            raw = {**cfg, "pre_tokenizer": nul, "post_processor": None, "decoder": None}
            self._raw = tokenizers.Tokenizer.from_str(json.dumps(raw))
        self._zeros = self._zero_runs(cfg)
        self._classes: np.ndarray | None = None
        self._pair_cut: np.ndarray | None = None
        self._class5 = np.zeros(0, np.uint8)
        # The cache's arrays grow while a block is encoded; data loaders encode from several threads,
        # so every read-modify-write of the cache holds this lock.
        self._lock = threading.RLock()
        self.clear()

    def clear(self) -> None:
        """Forget every cached piece and spine check (ids are unaffected; only speed is)."""
        with self._lock:
            self._clear()

    def _clear(self) -> None:
        self._table = KeyTable()  # packed keys of short pieces -> entry
        self._str_entry: dict[str, int] = {}  # pieces too long to pack
        self._tok = Grow(np.int32)  # every entry's ids, back to back
        self._e_off = Grow(np.int64)
        self._e_len = Grow(np.int64)
        self._tail_entry = np.full(0, -1, np.int64)  # zero run length -> entry
        bits = max(1, (self.max_code + 1).bit_length())
        size = 1 << (_DIRECT_LEAD_BITS + 2 * bits) if bits <= _DIRECT_CODE_BITS else 0
        self._direct = np.full(size, -1, np.int32)  # entries stay far below 2 ** 31 (_MAX_ENTRIES)
        self._rules.clear()
        if self._zeros is not None:
            self._zeros.clear()

    def _zero_runs(self, cfg: dict) -> ZeroRuns | None:
        """Zero runs built from zero-only tokens (pi05/_fast_zeros.py), where the zero is one byte."""
        if self.reason is not None or not 0 <= self.zero < 0x80 or not self._rules.has_pair_tables:
            return None
        _, byte_to_cp = byte_level_tables()
        sym = chr(int(byte_to_cp[self.zero]))
        tokens = {len(t): i for t, i in cfg["model"]["vocab"].items() if t and t.count(sym) == len(t)}
        z = chr(self.zero)
        return ZeroRuns(self._rules, tokens, lambda lens: self._encode_strings([z * n for n in lens]))

    # ---- the pre-tokenizer's character classes --------------------------------------------------

    def classes(self) -> np.ndarray:
        """Regex class of each code (1 letter, 2 number, 3 other, 0 space / none), probed through the
        tokenizer's own pre-tokenizer: `r + c + r` is one word iff c is in r's class."""
        if self._classes is None:
            pre = self.bpe.pre_tokenizer.pre_tokenize_str
            cls = np.zeros(self.max_code + 1, np.uint8)
            for u in range(self.max_code + 1):
                if 0xD800 <= u < 0xE000:
                    continue
                c = chr(u)
                for k, r in ((1, "a"), (2, "1"), (3, "=")):
                    if len(pre(r + c + r)) == 1:
                        cls[u] = k
                        break
            self._classes = cls
        return self._classes

    def _cuts(self, f: np.ndarray, rs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """On the flat codes of a block of rows starting at `rs[:-1]` (each at least 2 codes): (piece
        starts, starts to check, word boundaries, boundaries a window may end at); the last two have
        one more slot, the block's end."""
        class5, pair_cut = self._class_tables()
        row0 = rs[:-1]
        c5 = np.take(class5, f)  # take: faster than indexing on millions of codes
        word = np.empty(f.size + 1, bool)
        word[0] = word[-1] = True
        # pair_cut as the bits of one word, shifted by the uint8 pair index: no gather (whose
        # index numpy would first widen to 64 bits). NCLASS ** 2 <= 32.
        bits = np.uint32(sum(1 << int(i) for i in np.flatnonzero(pair_cut)))
        word[1:-1] = (bits >> (c5[:-1] * NCLASS + c5[1:])) & 1
        word[row0] = True
        edge = word.copy()
        check = np.zeros(f.size, bool)
        zc = self._zero_class()
        if zc and f.size > 2:
            ok = c5 == zc
            split = edge[2:-1]
            split |= ok[2:] & ok[1:-1] & ok[:-2]
            edge[row0 + 1] = word[row0 + 1]  # no split 1 code in
            is_zero = f == self.zero
            check[2:] = is_zero[2:] & ~is_zero[1:-1] & ok[1:-1] & ok[:-2]
            check[row0] = False
            check[row0 + 1] = False
            run = self.min_zero_run
            if run > 1:  # only before runs of at least `run` zeros (within the row)
                if run == 2:  # the usual rule: one AND with the next code's test
                    check[:-1] &= is_zero[1:]
                    check[-1] = False
                else:
                    zsum = exclusive_cumsum(is_zero)
                    long = np.zeros(f.size, bool)
                    long[: f.size - run + 1] = (zsum[run:] - zsum[:-run]) == run
                    check &= long
                row_len = np.diff(rs)
                k = np.minimum(run - 1, row_len)
                check[ranges(rs[1:] - k, k)] = False
        return word[:-1] | check, check, word, edge

    def _class_tables(self) -> tuple[np.ndarray, np.ndarray]:
        """(class of each code: 0 whitespace / 1 letter / 2 number / 3 other / 4 apostrophe, whether
        the pre-tokenizer must start a new word between classes l and r, at l * NCLASS + r). Besides
        class changes between non-whitespace (not after an apostrophe, which may open a
        contraction): before whitespace after a non-whitespace (no word but the whitespace ones
        holds whitespace after its first code, and none of those looks behind); after an
        apostrophe before a number (every contraction starts with a letter). Never after
        whitespace: `\\s+(?!\\S)` looks ahead across the cut (" \\t5" is " ", "\\t", "5", but
        " \\t" alone is one word)."""
        if self._pair_cut is None:
            c5 = self.classes().copy()
            if self.max_code >= _APOSTROPHE:
                c5[_APOSTROPHE] = 4
            regex = np.array([0, 1, 2, 3, 3])
            lc, rc = np.divmod(np.arange(NCLASS * NCLASS), NCLASS)
            lws, rws = regex[lc] == 0, regex[rc] == 0
            cut = ~lws & ~rws & (lc != 4) & (regex[lc] != regex[rc])
            cut |= ~lws & rws
            cut |= (lc == 4) & (rc == 2)
            self._class5, self._pair_cut = c5, cut
        assert self._pair_cut is not None
        return self._class5, self._pair_cut

    def _zero_class(self) -> int:
        """Regex class of the zero code where cuts inside its runs are allowed, else 0."""
        if self.zero > self.max_code or self.zero == _APOSTROPHE or not self._rules.has_pair_tables:
            return 0
        return int(self.classes()[self.zero])

    # ---- encode ---------------------------------------------------------------------------------

    def encode(self, v: np.ndarray, *, ends: np.ndarray | None = None) -> list[list[int]]:
        """`ends`: one past each row's last code that is not the zero (0 if none), when the caller
        has it (the encoder finds it while the codes are in cache); found here otherwise."""
        b, n = v.shape
        if self.reason is not None or n < 2:
            return self._encode_strings([text(r) for r in v])
        v = np.ascontiguousarray(v, dtype=np.int32)
        with self._lock:
            if self.num_entries > _MAX_ENTRIES:
                self._clear()
            q = self._tail_starts(v, ends)
            # Blocks of rows of about _BLOCK_CODES codes before the tails keep the temporaries in
            # cache and out of fresh pages.
            bounds = np.searchsorted(np.cumsum(q), np.arange(1, q.sum() // _BLOCK_CODES + 1) * _BLOCK_CODES)
            bounds = np.unique(np.concatenate([[0], bounds + 1, [b]]).clip(0, b))
            out: list[list[int]] = []
            for s, e in zip(bounds[:-1].tolist(), bounds[1:].tolist(), strict=True):
                out += self._encode_block(v, np.arange(s, e), q[s:e])
            return out

    def _encode_block(self, v: np.ndarray, rows: np.ndarray, q: np.ndarray) -> list[list[int]]:
        """Rows `rows` of v: codes before q by the piece machinery, the zero run from q by its length.
        The split at q is a zero cut, checked like any other; where a merge crosses it, the row's
        ids so far (both sides' BPE) are settled on the whole row by the repair, as anywhere else."""
        n = v.shape[1]
        flat_v = v.reshape(-1)
        toks, roff = self._encode_rows(flat_v[ranges(rows * n, q)], exclusive_cumsum(q))
        pre_at, pre_len = roff[:-1].copy(), np.diff(roff)
        pool = toks
        tail = np.flatnonzero(q < n)
        tail_entry = self._tails(n - q[tail]) if tail.size else np.zeros(0, np.int64)
        first = self._tok.a[self._e_off.a[tail_entry]]
        ok = self._compatible(toks[roff[tail + 1] - 1], first)
        redo, redo_entry = tail[~ok], tail_entry[~ok]
        tail, tail_entry = tail[ok], tail_entry[ok]
        if redo.size:
            t2, a2, l2 = self._settle(v[rows[redo]], q[redo], toks, pre_at[redo], pre_len[redo], redo_entry)
            pre_at[redo], pre_len[redo] = toks.size + a2, l2
            pool = np.concatenate([toks, t2])
        tail_len = np.zeros(rows.size, np.int64)
        tail_len[tail] = self._e_len.a[tail_entry]
        tail_at = np.zeros(rows.size, np.int64)
        tail_at[tail] = self._e_off.a[tail_entry]
        off = exclusive_cumsum(pre_len + tail_len)
        out = np.empty(int(off[-1]), np.int32)
        out[ranges(off[:-1], pre_len)] = pool[ranges(pre_at, pre_len)]
        out[ranges(off[:-1] + pre_len, tail_len)] = self._tok.a[ranges(tail_at, tail_len)]
        with gc_paused():  # one list per row: faster than slicing one big list (and freeing it)
            return [out[a:e].tolist() for a, e in zip(off[:-1].tolist(), off[1:].tolist(), strict=True)]
