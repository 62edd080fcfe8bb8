"""Exact, cached byte-pair encoding of FAST code strings through Hugging Face `tokenizers`.

Why: BPE inside `tokenizers` dominates FAST encoding. Smooth chunks are mostly runs of the zero
coefficient, and the ByteLevel pre-tokenizer leaves them as one long word (~1400 of the 1600 codes
of a 50 x 32 chunk), which BPE rebuilds merge by merge for every chunk. The same short pieces recur
across chunks, so we cut each code string into pieces, BPE-encode each distinct piece once with the
tokenizer itself, and reuse its ids. Every id still comes from `tokenizers`; nothing here merges.

Why the concatenated ids are the tokenizer's ids for the whole string:
- Word cuts: where the GPT-2 regex of the ByteLevel pre-tokenizer must start a new word, i.e. the
  regex class (letter, number, other) changes between two non-space characters and the left one is
  not an apostrophe (which can open a contraction). BPE never crosses words.
- Zero cuts: inside a run of the zero coefficient's class, just before a run of zero coefficients
  (and two characters of that class before it, so no contraction is split). These split a word, and
  are kept only if no merge would cross them. `tokenizers` applies merges lowest rank first,
  leftmost on ties, and a merge ranks after the merges that built its parts (checked). So, until a
  merge crosses the cut, each side evolves as it does alone, and its edge symbol runs through the
  spine of the final edge token's merge tree (right spine on the left, left spine on the right). A
  crossing merge (x, y) of rank m fires iff both are current when m pops: m < rank of x's successor
  and m <= rank of y's successor (x is left of the crossing pair, so ties go to x's own merge first
  and to the crossing pair before y's). `_compatible` checks every spine pair; a cut that fails is
  removed and its row encoded again.
- Both cut kinds split the string where the pre-tokenizer gives each piece the same words as the
  whole string (greedy class runs; no lookahead crosses them).
The preconditions (plain BPE, ByteLevel pre-tokenizer with the regex and without a prefix space, no
normaliser or added tokens, one merge per token, ranks after their parts) are checked from the
tokenizer's JSON; if one fails, `reason` says which and every string goes to `tokenizers` whole.
"""

from __future__ import annotations

import json
import threading

import numpy as np
import tokenizers

_APOSTROPHE = ord("'")
_NO_RANK = np.iinfo(np.int64).max
# Cache bounds: beyond these the piece cache starts over (memory stays bounded on endless streams).
_MAX_ENTRIES = 1 << 21
_MAX_COMPAT_IDS = 4096
_MIN_ZERO_RUN = 8
_BLOCK_CODES = 1 << 19


def _unsupported(cfg: dict) -> str | None:
    model = cfg.get("model") or {}
    if model.get("type") != "BPE":
        return f"model type {model.get('type')!r} is not BPE"
    for key, want in (
        ("dropout", None),
        ("continuing_subword_prefix", None),
        ("end_of_word_suffix", None),
        ("ignore_merges", False),
        ("byte_fallback", False),
    ):
        if model.get(key, want) not in (want, ""):
            return f"model.{key} is {model.get(key)!r}, need {want!r}"
    if cfg.get("normalizer") is not None:
        return "the tokenizer has a normalizer"
    pre = cfg.get("pre_tokenizer") or {}
    if (pre.get("type"), pre.get("add_prefix_space"), pre.get("use_regex", True)) != (
        "ByteLevel",
        False,
        True,
    ):
        return f"pre_tokenizer {pre} is not ByteLevel(add_prefix_space=False, use_regex=True)"
    if cfg.get("added_tokens"):
        return "the tokenizer has added tokens"
    return None


class CachedBpe:
    """`encode(codes [B, N]) -> B id lists`, equal to `bpe.encode_batch` on the code strings."""

    def __init__(self, bpe: tokenizers.Tokenizer, *, zero: int, max_code: int):
        self.bpe = bpe
        self.zero = int(zero)
        self.max_code = int(max_code)
        cfg = json.loads(bpe.to_str())
        self.reason = _unsupported(cfg)
        if self.reason is None:
            self.reason = self._build_merges(cfg["model"])
        self._classes: np.ndarray | None = None
        self._pair_cut: np.ndarray | None = None
        # The cache's arrays are replaced piecewise while a block is encoded; data loaders encode from
        # several threads, so every read-modify-write of the cache holds this lock.
        self._lock = threading.RLock()
        self.clear()

    def _build_merges(self, model: dict) -> str | None:
        vocab: dict[str, int] = model["vocab"]
        n = max(vocab.values()) + 1 if vocab else 0
        creator_l = np.full(n, -1, np.int64)
        creator_r = np.full(n, -1, np.int64)
        rank_of = np.full(n, -1, np.int64)
        pair_rank: dict[tuple[int, int], int] = {}
        partners: dict[int, dict[int, int]] = {}
        for rank, m in enumerate(model["merges"]):
            a, b = m.split(" ", 1) if isinstance(m, str) else m
            ia, ib, ic = vocab.get(a), vocab.get(b), vocab.get(a + b)
            if ia is None or ib is None or ic is None:
                return f"merge {rank} ({a!r}, {b!r}) refers to tokens outside the vocabulary"
            if creator_l[ic] >= 0 or (ia, ib) in pair_rank:
                return f"token {a + b!r} has more than one merge"
            if rank <= rank_of[ia] or rank <= rank_of[ib]:
                return f"merge {rank} ({a!r}, {b!r}) ranks before a merge that built its parts"
            creator_l[ic], creator_r[ic], rank_of[ic] = ia, ib, rank
            pair_rank[(ia, ib)] = rank
            partners.setdefault(ia, {})[ib] = rank
        self.num_ids = n
        self._tok_nbytes = np.zeros(n, np.int64)
        for tok, i in vocab.items():
            self._tok_nbytes[i] = len(tok)  # byte-level symbols: one per byte
        ((newline, _),) = self.bpe.pre_tokenizer.pre_tokenize_str("\n")
        self._newline_id = vocab.get(newline)
        self._creator_l, self._creator_r, self._rank_of = creator_l, creator_r, rank_of
        self._partners = partners
        return None

    def clear(self) -> None:
        """Forget every cached piece (ids are unaffected; only speed is)."""
        with self._lock:
            self._clear()

    def _clear(self) -> None:
        self._keys = np.zeros(0, np.uint64)  # sorted packed keys of short pieces
        self._key_entry = np.zeros(0, np.int64)
        self._str_entry: dict[str, int] = {}  # pieces too long to pack
        self._tok = np.zeros(0, np.int32)
        self._e_off = np.zeros(0, np.int64)
        self._e_len = np.zeros(0, np.int64)
        self._e_first = np.zeros(0, np.int64)
        self._e_last = np.zeros(0, np.int64)
        n = getattr(self, "num_ids", 0)
        self._compat = np.zeros(n * n if n <= _MAX_COMPAT_IDS else 0, np.int8)  # 0 ?, 1 ok, 2 crosses

    @property
    def num_entries(self) -> int:
        return int(self._e_len.size)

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

    def _cuts(self, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(cut before position c, that cut is a zero cut to check), on the flat codes and then fixed
        at the row edges: one pass per condition over contiguous memory."""
        b, n = v.shape
        cls = self.classes()
        if self._pair_cut is None:
            # Pair (left, right) of classes 0 none / 1 letter / 2 number / 3 other / 4 apostrophe.
            c5 = cls.copy()
            if self.max_code >= _APOSTROPHE:
                c5[_APOSTROPHE] = 4
            regex = np.array([0, 1, 2, 3, 3])
            lc, rc = np.divmod(np.arange(25), 5)
            self._class5, self._pair_cut = c5, (lc != 0) & (rc != 0) & (lc != 4) & (regex[lc] != regex[rc])
        f = v.reshape(-1)
        c5 = self._class5[f]
        cut = np.empty(f.size, bool)
        cut[0] = True
        cut[1:] = self._pair_cut[c5[:-1] * 5 + c5[1:]]  # pyright: ignore[reportOptionalSubscript]
        check = np.zeros(f.size, bool)
        zc = int(cls[self.zero]) if self.zero <= self.max_code else 0
        run = _MIN_ZERO_RUN
        if zc and self.zero != _APOSTROPHE and self._compat.size and n > run + 2:
            is_zero = f == self.zero
            in_class = c5 == zc
            check[2:] = is_zero[2:] & ~is_zero[1:-1] & in_class[1:-1] & in_class[:-2]
            # Only before long zero runs: BPE merges short runs with their neighbours (measured on
            # 50 x 32 chunks: a cut before 1 to 3 zeros crosses a merge 40-60% of the time, before 8
            # or more < 10%; 4 to 12 encode about as fast, 8 was best when cold).
            zsum = np.cumsum(is_zero, dtype=np.int32)
            check[1 : f.size - run + 1] &= (zsum[run:] - zsum[:-run]) == run
            check[f.size - run + 1 :] = False
            rows = check.reshape(b, n)
            rows[:, :2] = False
            rows[:, n - run + 1 :] = False  # the run would reach into the next row
            cut |= check
        cut.reshape(b, n)[:, 0] = True
        return cut.reshape(b, n), check.reshape(b, n)

    # ---- encode ---------------------------------------------------------------------------------

    def encode(self, v: np.ndarray) -> list[list[int]]:
        b, n = v.shape
        if self.reason is not None or n < 2:
            return self._encode_strings([_text(r) for r in v])
        v = np.ascontiguousarray(v, dtype=np.int32)
        with self._lock:
            if self.num_entries > _MAX_ENTRIES:
                self._clear()
            # Blocks of rows keep the temporaries in cache and out of fresh pages.
            step = max(1, _BLOCK_CODES // n)
            return [ids for s in range(0, b, step) for ids in self._encode_block(v[s : s + step])]

    def _encode_block(self, v: np.ndarray) -> list[list[int]]:
        b, n = v.shape
        cut, check = self._cuts(v)
        flat = v.reshape(-1)
        starts = np.flatnonzero(cut.reshape(-1))
        lens = np.diff(starts, append=flat.size)
        entry = self._lookup(flat, starts, lens, n)
        checked = check.reshape(-1)[starts]  # piece whose left edge is a zero cut
        todo = np.flatnonzero(checked)
        while todo.size:
            bad = todo[~self._compatible(self._e_last[entry[todo - 1]], self._e_first[entry[todo]])]
            if not bad.size:
                break
            # A merge would cross these cuts: join each such piece to its left neighbour, encode the
            # joined pieces, and check again the cuts next to them.
            keep = np.ones(starts.size, bool)
            keep[bad] = False
            new_index = np.cumsum(keep) - 1
            joined = np.unique(new_index[bad - 1])
            starts, entry, checked = starts[keep], entry[keep], checked[keep]
            lens = np.diff(starts, append=flat.size)
            entry[joined] = self._lookup(flat, starts[joined], lens[joined], n)
            near = np.unique(np.concatenate([joined, joined + 1]))
            near = near[near < starts.size]
            todo = near[checked[near]]
        tl = self._e_len[entry]
        tok = self._tok[_ranges(self._e_off[entry], tl)].tolist()
        ends = np.cumsum(np.bincount(starts // n, weights=tl, minlength=b).astype(np.int64)).tolist()
        return [tok[a:e] for a, e in zip([0, *ends[:-1]], ends, strict=True)]

    def _lookup(self, flat: np.ndarray, starts: np.ndarray, lens: np.ndarray, n: int) -> np.ndarray:
        bits = max(1, (self.max_code + 1).bit_length())
        k_short = 63 // bits
        keys = np.zeros(starts.size, np.uint64)
        packable = lens <= k_short
        # Long pieces are mostly a zero run and a short rest: key (run length, packed rest).
        long_idx = np.flatnonzero(~packable)
        rest_start = starts.copy()
        rest_len = lens.copy()
        k_rest = 0
        if long_idx.size:
            nonzero = np.append(np.flatnonzero(flat != self.zero), flat.size)
            ls = starts[long_idx]
            first_nz = nonzero[np.searchsorted(nonzero, ls)]
            lead = np.minimum(first_nz - ls, lens[long_idx])
            lead_bits = int(n).bit_length()
            k_rest = max(0, (63 - lead_bits) // bits)
            fits = (lens[long_idx] - lead) <= k_rest
            packable[long_idx[fits]] = True
            rest_start[long_idx] += lead
            rest_len[long_idx] -= lead
            keys[long_idx[fits]] = (np.uint64(1) << np.uint64(63)) | (
                lead[fits].astype(np.uint64) << np.uint64(bits * k_rest)
            )
        sel = np.flatnonzero(packable)
        j = 0
        while sel.size:
            sel = sel[rest_len[sel] > j]
            if not sel.size:
                break
            code = flat[rest_start[sel] + j].astype(np.uint64) + np.uint64(1)
            keys[sel] |= code << np.uint64(bits * j)
            j += 1
        entry = np.full(starts.size, -1, np.int64)
        pk = np.flatnonzero(packable)
        entry[pk] = self._lookup_keys(keys[pk], flat, starts[pk], lens[pk])
        strs = np.flatnonzero(~packable)
        if strs.size:
            entry[strs] = self._lookup_strings(flat, starts[strs], lens[strs])
        return entry

    def _lookup_keys(self, keys, flat, starts, lens) -> np.ndarray:
        entry = np.full(keys.size, -1, np.int64)
        if self._keys.size:
            pos = np.minimum(np.searchsorted(self._keys, keys), self._keys.size - 1)
            hit = self._keys[pos] == keys
            entry[hit] = self._key_entry[pos[hit]]
        else:
            hit = np.zeros(keys.size, bool)
        miss = np.flatnonzero(~hit)
        if miss.size:
            ukeys, first, inv = np.unique(keys[miss], return_index=True, return_inverse=True)
            new = self._add(*self._piece_strings(flat, starts[miss[first]], lens[miss[first]]))
            entry[miss] = new[inv.reshape(-1)]
            keys_all = np.concatenate([self._keys, ukeys])
            order = np.argsort(keys_all, kind="stable")
            self._keys = keys_all[order]
            self._key_entry = np.concatenate([self._key_entry, new])[order]
        return entry

    def _lookup_strings(self, flat, starts, lens) -> np.ndarray:
        strings, nbytes, spaced = self._piece_strings(flat, starts, lens)
        out = np.array([self._str_entry.get(s, -1) for s in strings], np.int64)
        miss = np.flatnonzero(out < 0)
        if miss.size:
            todo: dict[str, int] = {}
            for i in miss.tolist():
                todo.setdefault(strings[i], i)
            idx = np.array(list(todo.values()), np.int64)
            for st, e in zip(todo, self._add(list(todo), nbytes[idx], spaced[idx]).tolist(), strict=True):
                self._str_entry[st] = e
            out[miss] = [self._str_entry[strings[i]] for i in miss.tolist()]
        return out

    def _piece_strings(self, flat, starts, lens) -> tuple[list[str], np.ndarray, np.ndarray]:
        """The pieces as strings (one UTF-32 decode for all), their UTF-8 sizes and whether they hold
        a space-class character."""
        codes = flat[_ranges(starts, lens)]
        text = _text(codes)
        ends = np.cumsum(lens)
        strings = [text[a:b] for a, b in zip((ends - lens).tolist(), ends.tolist(), strict=True)]
        piece = np.repeat(np.arange(lens.size), lens)
        size = np.where(codes < 0x80, 1, np.where(codes < 0x800, 2, 3))
        nbytes = np.bincount(piece, weights=size, minlength=lens.size).astype(np.int64)
        spaced = np.bincount(piece[self.classes()[codes] == 0], minlength=lens.size) > 0
        return strings, nbytes, spaced

    def _add(self, strings: list[str], nbytes: np.ndarray, spaced: np.ndarray) -> np.ndarray:
        m = len(strings)
        lens = np.zeros(m, np.int64)
        parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (string index, ids, lens)
        joined = np.flatnonzero(~spaced)
        if joined.size:
            ids, jl = self._encode_joined([strings[i] for i in joined.tolist()], nbytes[joined])
            parts.append((joined, ids, jl))
        alone = np.flatnonzero(spaced)
        if alone.size:
            lists = self._encode_strings([strings[i] for i in alone.tolist()])
            al = np.array([len(x) for x in lists], np.int64)
            parts.append((alone, np.fromiter((t for x in lists for t in x), np.int64, int(al.sum())), al))
        for idx, _, pl in parts:
            lens[idx] = pl
        if (lens == 0).any():
            raise RuntimeError(
                "tokenizers returned no ids for a non-empty piece; codes must be representable"
            )
        off = np.concatenate([[0], np.cumsum(lens)[:-1]]).astype(np.int64)
        flat = np.zeros(int(lens.sum()), np.int32)
        for idx, ids, pl in parts:
            flat[_ranges(off[idx], pl)] = ids
        new = np.arange(self.num_entries, self.num_entries + m)
        self._e_first = np.concatenate([self._e_first, flat[off]])
        self._e_last = np.concatenate([self._e_last, flat[off + lens - 1]])
        self._e_off = np.concatenate([self._e_off, self._tok.size + off])
        self._e_len = np.concatenate([self._e_len, lens])
        self._tok = np.concatenate([self._tok, flat])
        return new

    def _encode_joined(self, strings: list[str], nbytes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Encode space-free pieces as a few long strings joined by newlines (one call, a few threads,
        no per-string overhead). A newline is a word of its own that touches neither neighbour's
        words, so each piece gets the words, and so the ids, it gets alone; the ids are split back by
        their byte lengths, and any mismatch sends the pieces through one by one."""
        groups = np.array_split(np.arange(len(strings)), min(len(strings), 4))
        bigs = ["\n".join(strings[g[0] : g[-1] + 1]) for g in groups]
        ids_out, lens_out = [], []
        for g, enc in zip(groups, self._encode_strings(bigs), strict=True):
            ids = np.asarray(enc, np.int64)
            if self._newline_id is not None:
                ids = ids[ids != self._newline_id]
            ends = np.cumsum(self._tok_nbytes[ids])
            piece_ends = np.cumsum(nbytes[g])
            cut = np.searchsorted(ends, piece_ends)
            if cut.size and (
                cut[-1] != ids.size - 1 or (ends[np.minimum(cut, ends.size - 1)] != piece_ends).any()
            ):
                lists = self._encode_strings(strings[g[0] : g[-1] + 1])
                ids = np.fromiter((t for x in lists for t in x), np.int64)
                lens_out.append(np.array([len(x) for x in lists], np.int64))
            else:
                lens_out.append(np.diff(cut, prepend=-1))
            ids_out.append(ids)
        return np.concatenate(ids_out), np.concatenate(lens_out)

    def _encode_strings(self, strings: list[str]) -> list[list[int]]:
        encode_batch = getattr(self.bpe, "encode_batch_fast", self.bpe.encode_batch)
        return [e.ids for e in encode_batch(strings)]

    # ---- may a merge cross the cut between a piece ending in token a and one starting with b? ----

    def _compatible(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        if not a.size:
            return np.ones(0, bool)
        code = a * self.num_ids + b
        state = self._compat[code]
        unknown = np.unique(code[state == 0])
        for c in unknown.tolist():
            self._compat[c] = 1 if self._no_crossing(*divmod(c, self.num_ids)) else 2
        return self._compat[code] == 1

    def _spine(self, t: int, child: np.ndarray) -> dict[int, int]:
        """Tokens the edge symbol was on the way to `t`, each with the rank of the merge that ended it."""
        out = {t: int(_NO_RANK)}
        while child[t] >= 0:
            t, rank = int(child[t]), int(self._rank_of[t])
            out[t] = rank
        return out

    def _no_crossing(self, a: int, b: int) -> bool:
        ys = self._spine(b, self._creator_l)
        for x, rx in self._spine(a, self._creator_r).items():
            partners = self._partners.get(x)
            if not partners:
                continue
            pairs = (
                ((y, partners[y]) for y in ys if y in partners)
                if len(ys) < len(partners)
                else ((y, m) for y, m in partners.items() if y in ys)
            )
            for y, m in pairs:
                if m < rx and m <= ys[y]:
                    return False
        return True


def _text(codes: np.ndarray) -> str:
    return np.ascontiguousarray(codes, dtype="<u4").tobytes().decode("utf-32-le")


def _ranges(starts: np.ndarray, lens: np.ndarray) -> np.ndarray:
    """Concatenation of `arange(s, s + n)` for each (s, n), without a Python loop: a cumulative sum of
    ones with a jump at each range's first element (faster than repeat + arange on millions)."""
    keep = lens > 0
    starts, lens = np.asarray(starts, np.int64)[keep], np.asarray(lens, np.int64)[keep]
    total = int(lens.sum())
    if total == 0:
        return np.zeros(0, np.int64)
    step = np.ones(total, np.int64)
    first = np.cumsum(lens) - lens
    step[0] = starts[0]
    step[first[1:]] = starts[1:] - (starts[:-1] + lens[:-1] - 1)
    return np.cumsum(step, out=step)
