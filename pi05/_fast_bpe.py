"""Exact, cached byte-pair encoding of FAST code strings through Hugging Face `tokenizers`.

Why: BPE inside `tokenizers` dominates FAST encoding. Smooth chunks are mostly runs of the zero
coefficient, and the ByteLevel pre-tokenizer leaves them as one long word (~1400 of the 1600 codes
of a 50 x 32 chunk), which BPE rebuilds merge by merge for every chunk. The same short pieces recur
across chunks, so we cut each code string into pieces, BPE-encode each distinct piece once with the
tokenizer itself, and reuse its ids. Every id still comes from `tokenizers`; nothing here merges.

How (per block of rows, all steps vectorised over the block):
1. Cut where the pre-tokenizer must start a new word (word cuts: never checked) and before every
   zero run inside a word (zero cuts: checked). Look each piece up; unseen pieces go to `tokenizers`.
2. The block is now a flat token sequence. Every checked boundary between two tokens a | b is tested
   with `_compatible(a, b)` (below). Where it fails, the two tokens are replaced by the BPE of their
   joined text (a window, also cached: windows are two or three tokens and recur a lot), grown to
   the nearest boundaries where a cut is allowed, and the window's new edges are checked next round.
   Rounds end when every checked boundary passes; each round only grows windows, so they end.

Why the ids are the tokenizer's ids for the whole string:
- Word cuts: where the GPT-2 regex of the ByteLevel pre-tokenizer must start a new word, i.e. the
  regex class (letter, number, other) changes between two non-space characters and the left one is
  not an apostrophe (which can open a contraction). BPE never crosses words.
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
The preconditions (plain BPE, ByteLevel pre-tokenizer with the regex and without a prefix space, no
normaliser or added tokens, one merge per token, ranks after their parts) are checked from the
tokenizer's JSON; if one fails, `reason` says which and every string goes to `tokenizers` whole.
"""

from __future__ import annotations

import functools
import json
import threading

import numpy as np
import tokenizers

from pi05._fast_arrays import Grow, KeyTable, exclusive_cumsum, ranges, text

_APOSTROPHE = ord("'")
_NO_RANK = np.int64(1) << np.int64(62)
# Cache bounds: beyond these the piece cache starts over (memory stays bounded on endless streams).
_MAX_ENTRIES = 1 << 21
_MAX_COMPAT_IDS = 4096
_BLOCK_CODES = 1 << 19
# Pairs checked per vectorised step of `_compatible` (bounds the spine-pair temporaries).
_COMPAT_STEP = 1 << 13


@functools.lru_cache(maxsize=1)
def byte_level_tables() -> tuple[dict[str, int], np.ndarray]:
    """GPT-2 byte <-> symbol map of the ByteLevel pre-tokenizer: (symbol -> byte, byte -> code point).

    Printable Latin-1 bytes stand for themselves; the other 68 bytes take code points 256, 257, ... in
    byte order. Checked against `tokenizers`' own alphabet so a library change cannot go unnoticed.
    """
    keep = [*range(0x21, 0x7F), *range(0xA1, 0xAD), *range(0xAE, 0x100)]
    byte_to_cp = np.zeros(256, dtype=np.int64)
    byte_to_cp[keep] = keep
    others = [b for b in range(256) if b not in set(keep)]
    byte_to_cp[others] = 256 + np.arange(len(others))
    char_to_byte = {chr(int(cp)): b for b, cp in enumerate(byte_to_cp)}
    if set(char_to_byte) != set(tokenizers.pre_tokenizers.ByteLevel.alphabet()):
        raise RuntimeError("tokenizers' ByteLevel alphabet differs from the GPT-2 byte map")
    return char_to_byte, byte_to_cp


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


def _spines(child: np.ndarray, rank_of: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ragged spines of every token: (offsets [n + 1], tokens, ranks). Token t's spine is t (rank
    infinite), then child[t] with the rank of the merge that made t, and so on down to a base symbol."""
    n = child.size
    owners, toks, ranks = [], [], []
    alive, cur, rank = np.arange(n), np.arange(n), np.full(n, _NO_RANK)
    while alive.size:
        owners.append(alive)
        toks.append(cur)
        ranks.append(rank)
        nxt = child[cur]
        keep = nxt >= 0
        alive, rank, cur = alive[keep], rank_of[cur[keep]], nxt[keep]
    owner = np.concatenate(owners)
    order = np.argsort(owner, kind="stable")
    offsets = exclusive_cumsum(np.bincount(owner, minlength=n))
    return offsets, np.concatenate(toks)[order], np.concatenate(ranks)[order]


class CachedBpe:
    """`encode(codes [B, N]) -> B id lists`, equal to `bpe.encode_batch` on the code strings."""

    def __init__(self, bpe: tokenizers.Tokenizer, *, zero: int, max_code: int, threads: int = 1):
        self.bpe = bpe
        self.zero = int(zero)
        self.max_code = int(max_code)
        # Joined strings per `tokenizers` call: `tokenizers` runs one per Rayon thread.
        self.threads = max(1, int(threads))
        self.min_zero_run = 2
        cfg = json.loads(bpe.to_str())
        self.reason = _unsupported(cfg)
        if self.reason is None:
            self.reason = self._build_merges(cfg["model"])
        self._classes: np.ndarray | None = None
        self._pair_cut: np.ndarray | None = None
        # The cache's arrays grow while a block is encoded; data loaders encode from several threads,
        # so every read-modify-write of the cache holds this lock.
        self._lock = threading.RLock()
        self.clear()

    def _build_merges(self, model: dict) -> str | None:
        vocab: dict[str, int] = model["vocab"]
        n = max(vocab.values()) + 1 if vocab else 0
        creator_l = np.full(n, -1, np.int64)
        creator_r = np.full(n, -1, np.int64)
        rank_of = np.full(n, -1, np.int64)
        seen: set[tuple[int, int]] = set()
        for rank, m in enumerate(model["merges"]):
            a, b = m.split(" ", 1) if isinstance(m, str) else m
            ia, ib, ic = vocab.get(a), vocab.get(b), vocab.get(a + b)
            if ia is None or ib is None or ic is None:
                return f"merge {rank} ({a!r}, {b!r}) refers to tokens outside the vocabulary"
            if creator_l[ic] >= 0 or (ia, ib) in seen:
                return f"token {a + b!r} has more than one merge"
            if rank <= rank_of[ia] or rank <= rank_of[ib]:
                return f"merge {rank} ({a!r}, {b!r}) ranks before a merge that built its parts"
            creator_l[ic], creator_r[ic], rank_of[ic] = ia, ib, rank
            seen.add((ia, ib))
        self.num_ids = n
        char_to_byte, _ = byte_level_tables()
        nbytes = np.zeros(n, np.int64)
        nchars = np.zeros(n, np.int64)  # UTF-8 lead bytes: the code points a token starts
        lead_first = np.ones(n, bool)  # the token starts at a code point boundary
        for tok, i in vocab.items():
            raw = [char_to_byte.get(c, 0) for c in tok]  # byte-level symbols: one per byte
            nbytes[i] = len(raw)
            nchars[i] = sum((x & 0xC0) != 0x80 for x in raw)
            lead_first[i] = not raw or (raw[0] & 0xC0) != 0x80
        self._tok_nbytes, self._tok_nchars, self._tok_lead = nbytes, nchars, lead_first
        ((newline, _),) = self.bpe.pre_tokenizer.pre_tokenize_str("\n")
        self._newline_id = vocab.get(newline)
        if n <= _MAX_COMPAT_IDS:
            made = np.flatnonzero(creator_l >= 0)
            self._merge_rank = np.full(n * n, -1, np.int16 if n < (1 << 15) else np.int32)
            self._merge_rank[creator_l[made] * n + creator_r[made]] = rank_of[made]
            self._rspine = _spines(creator_r, rank_of)
            self._lspine = _spines(creator_l, rank_of)
        return None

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
        n = getattr(self, "num_ids", 0)
        self._compat = np.zeros(n * n if n <= _MAX_COMPAT_IDS else 0, np.int8)  # 0 ?, 1 ok, 2 crosses

    @property
    def num_entries(self) -> int:
        return self._e_len.n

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

    def _cuts(self, v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """On the flat codes of a block: (piece starts, starts to check, word boundaries, boundaries a
        window may end at); the last two have one more slot, the block's end."""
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
        word = np.empty(f.size + 1, bool)
        word[0] = word[-1] = True
        word[1:-1] = self._pair_cut[c5[:-1] * 5 + c5[1:]]  # pyright: ignore[reportOptionalSubscript]
        word[:-1].reshape(b, n)[:, 0] = True
        edge = word.copy()
        check = np.zeros(f.size, bool)
        zc = int(cls[self.zero]) if self.zero <= self.max_code else 0
        if zc and self.zero != _APOSTROPHE and self._compat.size and n > 2:
            ok = c5 == zc
            split = edge[2:-1]
            split |= ok[2:] & ok[1:-1] & ok[:-2]
            edge[:-1].reshape(b, n)[:, 1:2] = word[:-1].reshape(b, n)[:, 1:2]  # no split 1 code in
            is_zero = f == self.zero
            check[2:] = is_zero[2:] & ~is_zero[1:-1] & ok[1:-1] & ok[:-2]
            check.reshape(b, n)[:, :2] = False
            run = self.min_zero_run
            if run > 1:  # only before runs of at least `run` zeros (within the row)
                zsum = exclusive_cumsum(is_zero)
                long = np.zeros(f.size, bool)
                long[: f.size - run + 1] = (zsum[run:] - zsum[:-run]) == run
                check &= long
                check.reshape(b, n)[:, n - run + 1 :] = False
        return word[:-1] | check, check, word, edge

    # ---- encode ---------------------------------------------------------------------------------

    def encode(self, v: np.ndarray) -> list[list[int]]:
        b, n = v.shape
        if self.reason is not None or n < 2:
            return self._encode_strings([text(r) for r in v])
        v = np.ascontiguousarray(v, dtype=np.int32)
        with self._lock:
            if self.num_entries > _MAX_ENTRIES:
                self._clear()
            # Blocks of rows keep the temporaries in cache and out of fresh pages.
            step = max(1, _BLOCK_CODES // n)
            return [ids for s in range(0, b, step) for ids in self._encode_block(v[s : s + step])]

    def _encode_block(self, v: np.ndarray) -> list[list[int]]:
        b, n = v.shape
        flat = v.reshape(-1)
        cut, check, word, edge = self._cuts(v)
        nonzero = np.append(np.flatnonzero(flat != self.zero), flat.size)
        starts = np.flatnonzero(cut)
        lens = np.diff(starts, append=flat.size)
        entry = self._lookup(flat, nonzero, starts, lens, n)
        tl = self._e_len.a[entry]
        first = exclusive_cumsum(tl)
        toks = self._tok.a[ranges(self._e_off.a[entry], tl)]
        need = np.zeros(toks.size, bool)
        need[first[:-1][check[starts]]] = True
        while True:
            idx = np.flatnonzero(need)
            if not idx.size:
                break
            bad = idx[~self._compatible(toks[idx - 1], toks[idx])]
            if not bad.size:
                break
            toks, need = self._repair(flat, nonzero, n, toks, bad, word, edge)
        # Row r + 1 starts at the first token that starts a code point at or after (r + 1) * n (a
        # token holding only the tail of a code point's UTF-8 counts half a code point earlier).
        at = 2 * exclusive_cumsum(self._tok_nchars[toks])[:-1] - ~self._tok_lead[toks]
        ends = np.searchsorted(at, np.arange(1, b + 1) * (2 * n)).tolist()
        out = toks.tolist()
        return [out[a:e] for a, e in zip([0, *ends[:-1]], ends, strict=True)]

    def _repair(self, flat, nonzero, n, toks, bad, word, edge) -> tuple[np.ndarray, np.ndarray]:
        """Replace the two tokens at each failing boundary by the BPE of their text, grown to the
        nearest boundaries where a window may end; return the new tokens and the boundaries to check."""
        nt = toks.size
        cpos = exclusive_cumsum(self._tok_nchars[toks])  # [nt + 1], the last is the block's end
        aligned = np.append(self._tok_lead[toks], True)
        safe = aligned & word[cpos]  # never checked, and windows do not cross them
        ends = aligned & edge[cpos]
        mark = np.zeros(nt + 1, bool)
        mark[bad - 1] = True
        mark[bad] = True
        prev = np.zeros(nt + 1, bool)
        while True:
            prev[1:] = mark[:-1]
            left = mark & (~prev | safe)
            right = prev & (~mark | safe)
            grow_left = np.flatnonzero(left & ~ends)
            grow_right = right & ~ends
            if not grow_left.size and not grow_right.any():
                break
            mark[grow_left - 1] = True
            mark |= grow_right
        s, e = np.flatnonzero(left), np.flatnonzero(right)
        entry = self._lookup(flat, nonzero, cpos[s], cpos[e] - cpos[s], n)
        sl = self._e_len.a[entry]
        keep = ~mark[:nt]
        new_len = keep.astype(np.int64)
        new_len[s] = sl
        at = exclusive_cumsum(new_len)
        out = np.empty(int(at[-1]), np.int32)
        out[at[:-1][keep]] = toks[keep]
        out[ranges(at[s], sl)] = self._tok.a[ranges(self._e_off.a[entry], sl)]
        need = np.zeros(out.size + 1, bool)
        need[at[s]] = ~safe[s]
        need[at[e]] |= ~safe[e]
        return out, need[:-1]

    # ---- the piece cache ------------------------------------------------------------------------

    def _lookup(self, flat, nonzero, starts, lens, n) -> np.ndarray:
        """Cache entries of the pieces `flat[s : s + l]`, encoding the unseen ones. Exact keys: a
        piece is (leading zero count, rest) with the rest's codes + 1 packed into two uint64."""
        bits = max(1, (self.max_code + 1).bit_length())
        lead_bits = int(n).bit_length()
        k1, k2 = 64 // bits, max(0, (64 - lead_bits) // bits)
        lead = np.minimum(nonzero[np.searchsorted(nonzero, starts)] - starts, lens)
        rest_start, rest_len = starts + lead, lens - lead
        packable = rest_len <= k1 + k2
        w1 = np.zeros(starts.size, np.uint64)
        w2 = lead.astype(np.uint64) << np.uint64(bits * k2)
        sel = np.flatnonzero(packable & (rest_len > 0))
        for j in range(k1 + k2):
            sel = sel[rest_len[sel] > j]
            if not sel.size:
                break
            code = flat[rest_start[sel] + j].astype(np.uint64) + np.uint64(1)
            if j < k1:
                w1[sel] |= code << np.uint64(bits * j)
            else:
                w2[sel] |= code << np.uint64(bits * (j - k1))
        entry = np.full(starts.size, -1, np.int64)
        pk = np.flatnonzero(packable)
        if pk.size:
            found = self._table.get(w1[pk], w2[pk])
            entry[pk] = found
            miss = pk[found < 0]
            if miss.size:
                both = np.stack([w1[miss], w2[miss]], axis=1)
                _, first, inv = np.unique(both, axis=0, return_index=True, return_inverse=True)
                rep = miss[first]
                new = self._add(flat, starts[rep], lens[rep])
                self._table.put(w1[rep], w2[rep], new)
                entry[miss] = new[inv.reshape(-1)]
        strs = np.flatnonzero(~packable)
        if strs.size:
            entry[strs] = self._lookup_strings(flat, starts[strs], lens[strs])
        return entry

    def _lookup_strings(self, flat, starts, lens) -> np.ndarray:
        strings = self._strings(flat, starts, lens)
        out = np.array([self._str_entry.get(s, -1) for s in strings], np.int64)
        miss = np.flatnonzero(out < 0)
        if miss.size:
            todo: dict[str, int] = {}
            for i in miss.tolist():
                todo.setdefault(strings[i], i)
            idx = np.array(list(todo.values()), np.int64)
            for st, e in zip(todo, self._add(flat, starts[idx], lens[idx]).tolist(), strict=True):
                self._str_entry[st] = e
            out[miss] = [self._str_entry[strings[i]] for i in miss.tolist()]
        return out

    @staticmethod
    def _strings(flat, starts, lens) -> list[str]:
        t = text(flat[ranges(starts, lens)])
        ends = np.cumsum(lens)
        return [t[a:b] for a, b in zip((ends - lens).tolist(), ends.tolist(), strict=True)]

    def _add(self, flat, starts, lens) -> np.ndarray:
        """Encode new pieces with `tokenizers` and append them to the cache; returns their entries."""
        m = starts.size
        strings = self._strings(flat, starts, lens)
        codes = flat[ranges(starts, lens)]
        piece = np.repeat(np.arange(m), lens)
        size = np.where(codes < 0x80, 1, np.where(codes < 0x800, 2, 3))
        nbytes = np.bincount(piece, weights=size, minlength=m).astype(np.int64)
        spaced = np.bincount(piece[self.classes()[codes] == 0], minlength=m) > 0
        ids_len = np.zeros(m, np.int64)
        parts: list[tuple[np.ndarray, np.ndarray]] = []  # (string index, ids)
        joined = np.flatnonzero(~spaced)
        if joined.size:
            ids, jl = self._encode_joined([strings[i] for i in joined.tolist()], nbytes[joined])
            parts.append((joined, ids))
            ids_len[joined] = jl
        alone = np.flatnonzero(spaced)
        if alone.size:
            lists = self._encode_strings([strings[i] for i in alone.tolist()])
            ids_len[alone] = [len(x) for x in lists]
            parts.append((alone, np.fromiter((t for x in lists for t in x), np.int64)))
        if (ids_len == 0).any():
            raise RuntimeError(
                "tokenizers returned no ids for a non-empty piece; codes must be representable"
            )
        off = exclusive_cumsum(ids_len)
        out = np.zeros(int(off[-1]), np.int32)
        for idx, ids in parts:
            out[ranges(off[idx], ids_len[idx])] = ids
        new = np.arange(self.num_entries, self.num_entries + m)
        self._e_off.extend(self._tok.n + off[:-1])
        self._e_len.extend(ids_len)
        self._tok.extend(out)
        return new

    def _encode_joined(self, strings: list[str], nbytes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Encode space-free pieces as a few long strings joined by newlines (one call, one string
        per thread, no per-string overhead). A newline is a word of its own that touches neither
        neighbour's words, so each piece gets the words, and so the ids, it gets alone; the ids are
        split back by their byte lengths, and any mismatch sends the pieces through one by one."""
        groups = np.array_split(np.arange(len(strings)), min(len(strings), self.threads))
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
        n = self.num_ids
        code = a.astype(np.int64) * n + b
        state = self._compat[code]
        unknown = np.unique(code[state == 0])
        for s in range(0, unknown.size, _COMPAT_STEP):
            c = unknown[s : s + _COMPAT_STEP]
            self._compat[c] = np.where(self._crosses(c // n, c % n), 2, 1)
        return self._compat[code] == 1

    def _crosses(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Whether some merge (x, y), x on a's right spine and y on b's left spine, would fire."""
        r_off, r_tok, r_rank = self._rspine
        l_off, l_tok, l_rank = self._lspine
        ra = r_off[a + 1] - r_off[a]
        pair = np.repeat(np.arange(a.size), ra)  # one row per (pair, x)
        at = ranges(r_off[a], ra)
        x, rx = r_tok[at], r_rank[at]
        lb = (l_off[b + 1] - l_off[b])[pair]
        row = np.repeat(np.arange(pair.size), lb)  # one row per (pair, x, y)
        at = ranges(l_off[b[pair]], lb)
        y, ry = l_tok[at], l_rank[at]
        m = self._merge_rank[x[row] * self.num_ids + y].astype(np.int64)
        fires = (m >= 0) & (m < rx[row]) & (m <= ry)
        return np.bincount(pair[row[fires]], minlength=a.size) > 0
