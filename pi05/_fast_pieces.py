"""The piece cache of the FAST BPE cache: cache entries of code pieces, unseen pieces BPE-encoded.

Why a module of its own: pi05/_fast_bpe.py cuts code strings and settles the cuts (its docstring says
why the ids are exact); this is the store it looks pieces up in, and the only place that sends text
to `tokenizers`. `PieceCache` is a mixin of `CachedBpe`, whose state it uses (`zero`, `max_code`, the
entry arrays, the tables, `bpe`, the copy `_raw` that splits words at NUL only, `threads`).
"""

from __future__ import annotations

import numpy as np
import tokenizers

from pi05._fast_arrays import Grow, KeyTable, exclusive_cumsum, ranges, text, unique_pairs
from pi05._fast_merges import MergeRules, byte_symbols

_APOSTROPHE = ord("'")
# Code classes of the cut rule (CachedBpe._class_tables): whitespace, letter, number, other, apostrophe.
NCLASS = 5
_SPACE = ord(" ")
# Bits of a piece key that count its leading zeros (longer leads take the string path).
_LEAD_BITS = 16
# The direct table of short pieces: lead < 2 ** 6, rest of <= 2 codes of <= 8 bits (4 MiB at 7 bits).
_DIRECT_LEAD_BITS = 6
_DIRECT_CODE_BITS = 8
# String keys of pieces ending in at least this many zeros hold the zeros' count, not the zeros.
_KEY_TRAIL = 32


def _as_array(ids: list[int]) -> np.ndarray:
    return np.fromiter(ids, np.int64, len(ids))  # a little faster than np.asarray on a list


class PieceCache:
    """Cache entries of pieces `flat[s : s + l]` (ids back to back in `_tok`), `tokenizers` for new ones."""

    # Set by CachedBpe.
    bpe: tokenizers.Tokenizer
    _raw: tokenizers.Tokenizer
    _rules: MergeRules
    zero: int
    max_code: int
    threads: int
    _tok_nbytes: np.ndarray
    _direct: np.ndarray  # packed key of a short piece -> entry
    _table: KeyTable  # packed keys of other packable pieces -> entry
    _str_entry: dict[str, int]  # pieces too long to pack
    _tok: Grow  # every entry's ids, back to back
    _e_off: Grow
    _e_len: Grow

    @property
    def num_entries(self) -> int:
        return self._e_len.n

    def classes(self) -> np.ndarray:
        raise NotImplementedError  # CachedBpe's

    def _lookup(self, flat, nonzero, starts, lens) -> np.ndarray:
        """Cache entries of the pieces `flat[s : s + l]`, encoding the unseen ones. Exact keys: a
        piece is (leading zero count, rest). Most pieces (four in five on smooth chunks) have a rest
        of at most 2 codes and a short lead: their key indexes a direct table; the others' rests'
        codes + 1 are packed into two uint64 for the hash table (or, when too long, a string)."""
        bits = max(1, (self.max_code + 1).bit_length())
        lead = np.zeros(starts.size, np.int64)
        z = np.flatnonzero(flat[starts] == self.zero)  # most pieces start on a nonzero code
        lead[z] = np.minimum(nonzero[np.searchsorted(nonzero, starts[z])] - starts[z], lens[z])
        rest_start, rest_len = starts + lead, lens - lead
        entry = np.full(starts.size, -1, np.int64)
        direct = short = None
        if bits <= _DIRECT_CODE_BITS:
            short = np.flatnonzero((rest_len <= 2) & (lead < (1 << _DIRECT_LEAD_BITS)))
            last = flat.size - 1
            rl, rs0 = rest_len[short], rest_start[short]
            c1 = np.where(rl >= 1, flat[np.minimum(rs0, last)].astype(np.int64) + 1, 0)
            c2 = np.where(rl >= 2, flat[np.minimum(rs0 + 1, last)].astype(np.int64) + 1, 0)
            direct = lead[short] | (c1 << _DIRECT_LEAD_BITS) | (c2 << (_DIRECT_LEAD_BITS + bits))
            found = self._direct[direct]
            entry[short] = found
            unseen = found < 0
            if unseen.any():
                entry[short[unseen]] = self._add_direct(flat, starts, lens, short[unseen], direct[unseen])
            todo = np.flatnonzero(entry < 0)
        else:
            todo = np.arange(starts.size)
        if todo.size:
            self._lookup_packed(flat, nonzero, starts, lens, lead, rest_start, rest_len, entry, todo, bits)
        return entry

    def _add_direct(self, flat, starts, lens, pieces, keys) -> np.ndarray:
        """Entries of short pieces the direct table lacks (`keys`: their exact direct keys). The
        table itself deduplicates them: each piece writes its marker at its key (the last write
        stays), so every piece reads back one representative of its key. Only those are encoded;
        the table then holds their entries (its markers are undone if encoding raises)."""
        marker = -2 - np.arange(keys.size)
        self._direct[keys] = marker
        owner = -2 - self._direct[keys].astype(np.int64)
        rep = np.flatnonzero(owner == np.arange(keys.size))
        try:
            new = self._add(flat, starts[pieces[rep]], lens[pieces[rep]])
        except BaseException:
            self._direct[keys] = -1
            raise
        self._direct[keys[rep]] = new
        rank = np.empty(keys.size, np.int64)
        rank[rep] = np.arange(rep.size)
        return new[rank[owner]]

    def _lookup_packed(
        self, flat, nonzero, starts, lens, lead, rest_start, rest_len, entry, todo, bits
    ) -> None:
        """Fill `entry[todo]` through the hash table (packable pieces) or the string dict."""
        starts, lens, lead = starts[todo], lens[todo], lead[todo]
        rest_start, rest_len = rest_start[todo], rest_len[todo]
        w1, w2, packable = self._packed_keys(flat, rest_start, rest_len, lead, bits)
        sub = np.full(starts.size, -1, np.int64)
        pk = np.flatnonzero(packable)
        if pk.size:
            found = self._table.get(w1[pk], w2[pk])
            sub[pk] = found
            miss = pk[found < 0]
            if miss.size:
                first, inv = unique_pairs(w1[miss], w2[miss])
                rep = miss[first]
                new = self._add(flat, starts[rep], lens[rep])
                self._table.put(w1[rep], w2[rep], new)
                sub[miss] = new[inv]
        strs = np.flatnonzero(~packable)
        if strs.size:
            sub[strs] = self._lookup_strings(flat, nonzero, starts[strs], lens[strs])
        entry[todo] = sub

    @staticmethod
    def _packed_keys(flat, rest_start, rest_len, lead, bits) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Exact keys (w1, w2) of pieces (lead zeros, then the rest `flat[rest_start : + rest_len]`)
        and which pieces are packable: rest codes + 1 at `bits` each, the first 64 // bits in w1,
        the next in w2 below the lead count (`_LEAD_BITS`). A fixed layout, whatever the row
        length: keys of all calls share one table."""
        k1, k2 = 64 // bits, max(0, (64 - _LEAD_BITS) // bits)
        packable = (rest_len <= k1 + k2) & (lead < (1 << _LEAD_BITS))
        w1 = np.zeros(rest_len.size, np.uint64)
        w2 = lead.astype(np.uint64) << np.uint64(bits * k2)
        sel = np.flatnonzero(packable & (rest_len > 0))
        # The pieces by rest length (a radix sort of small ints): those with more than j codes are a
        # suffix, so round j packs code j of contiguous slices, without filtering or scattering.
        order = sel[np.argsort(rest_len[sel].astype(np.uint8), kind="stable")]
        r_start = rest_start[order]
        more = np.searchsorted(rest_len[order], np.arange(k1 + k2), side="right").tolist()
        s1, s2 = np.zeros(order.size, np.uint64), np.zeros(order.size, np.uint64)
        for j, f in enumerate(more):
            if f == order.size:
                break
            code = flat[r_start[f:] + j].astype(np.uint64) + np.uint64(1)
            if j < k1:
                s1[f:] |= code << np.uint64(bits * j)
            else:
                s2[f:] |= code << np.uint64(bits * (j - k1))
        w1[order] = s1
        w2[order] |= s2
        return w1, w2, packable

    def _lookup_strings(self, flat, nonzero, starts, lens) -> np.ndarray:
        """Entries of pieces too long to pack, keyed by their text; a piece ending in a long zero run
        (the windows of settled tail splits: a few codes and a thousand zeros) by the text before
        the run, a marker (U+10FFFE, never a FAST code) and the run's length, so the key is short."""
        strings = self._key_strings(flat, nonzero, starts, lens)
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

    def _key_strings(self, flat, nonzero, starts, lens) -> list[str]:
        """Keys of pieces for the string dict: the text, or, for a piece ending in at least
        `_KEY_TRAIL` zeros, the text before them + U+10FFFE + chr(their count)."""
        if self.max_code >= 0x10FFFE or not lens.size or not nonzero.size:
            return self._strings(flat, starts, lens)
        at = np.searchsorted(nonzero, starts + lens) - 1  # each piece's last nonzero, if any
        last = nonzero[np.maximum(at, 0)]
        trail = np.where((at >= 0) & (last >= starts), starts + lens - 1 - last, lens)
        marked = (trail >= _KEY_TRAIL) & (trail < 0xD800)  # chr(trail) is one code, no surrogate
        if not marked.any():
            return self._strings(flat, starts, lens)
        body = np.where(marked, lens - trail, lens)
        codes = flat[ranges(starts, body)]
        if codes.size and codes.max() >= 0x10FFFE:
            return self._strings(flat, starts, lens)
        off = exclusive_cumsum(body + 2 * marked + 1)  # + 1: the U+10FFFF after each key
        spaced = np.full(int(off[-1]), 0x10FFFF, np.uint32)
        spaced[ranges(off[:-1], body)] = codes
        k = np.flatnonzero(marked)
        spaced[off[k] + body[k]] = 0x10FFFE
        spaced[off[k] + body[k] + 1] = trail[k]
        return text(spaced).split("\U0010ffff")[:-1]

    @staticmethod
    def _strings(flat, starts, lens) -> list[str]:
        codes = flat[ranges(starts, lens)]
        if codes.size and codes.max() >= 0x10FFFF:  # not FAST codes: slice one string
            t, ends = text(codes), np.cumsum(lens)
            return [t[a:b] for a, b in zip((ends - lens).tolist(), ends.tolist(), strict=True)]
        # One string with U+10FFFF after each piece (FAST codes stay below 2 ** 16), split in C.
        m = lens.size
        spaced = np.full(codes.size + m, 0x10FFFF, np.uint32)
        spaced[np.arange(codes.size) + np.repeat(np.arange(m), lens)] = codes
        return text(spaced).split("\U0010ffff")[:-1]

    def _add(self, flat, starts, lens) -> np.ndarray:
        """Encode new pieces with `tokenizers` and append them to the cache; returns their entries."""
        m = starts.size
        codes = flat[ranges(starts, lens)]
        piece = np.repeat(np.arange(m), lens)
        if codes.size and codes.max() < 0x80:  # one UTF-8 byte per code (the usual FAST codes)
            nbytes = np.asarray(lens, np.int64)
        else:
            size = np.where(codes < 0x80, 1, np.where(codes < 0x800, 2, 3))
            nbytes = np.bincount(piece, weights=size, minlength=m).astype(np.int64)
        spaced, apostrophe = self._piece_kinds(codes, piece, starts, lens)
        ids_len = np.zeros(m, np.int64)
        parts: list[tuple[np.ndarray, np.ndarray]] = []  # (string index, ids)
        words = np.flatnonzero(~spaced & ~apostrophe)
        if words.size:
            sel = ranges(starts[words], lens[words])
            ids, wl = self._encode_words(flat[sel], nbytes[words], flat, starts[words], lens[words])
            parts.append((words, ids))
            ids_len[words] = wl
        joined = np.flatnonzero(~spaced & apostrophe)
        if joined.size:
            ids, jl = self._encode_joined(self._strings(flat, starts[joined], lens[joined]), nbytes[joined])
            parts.append((joined, ids))
            ids_len[joined] = jl
        alone = np.flatnonzero(spaced)
        if alone.size:
            lists = self._encode_strings(self._strings(flat, starts[alone], lens[alone]))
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
        return self._append(out, ids_len)

    def _piece_kinds(self, codes, piece, starts, lens) -> tuple[np.ndarray, np.ndarray]:
        """Which pieces may not be one pre-tokenizer word: (holding whitespace, other than a space
        that opens the piece or a lone whitespace code; holding an apostrophe before a letter).
        The word cuts (CachedBpe._class_tables) leave the others one word each: a class run, a
        space + a class run (` ?\\p{L}+` and the like) or one whitespace code (at a row's end), and
        an apostrophe that no letter follows opens no contraction."""
        m = starts.size
        cls = self.classes()[codes]
        ws = np.flatnonzero(cls == 0)
        ws_count = np.bincount(piece[ws], minlength=m)
        first = codes[exclusive_cumsum(lens)[:-1]]
        one_word = (ws_count == 1) & (self.classes()[first] == 0) & ((first == _SPACE) | (lens == 1))
        spaced = (ws_count > 0) & ~one_word
        apos = np.flatnonzero(codes[:-1] == _APOSTROPHE)
        apos = apos[(cls[apos + 1] == 1) & (piece[apos + 1] == piece[apos])]
        return spaced, np.bincount(piece[apos], minlength=m) > 0

    def _append(self, ids: np.ndarray, ids_len: np.ndarray) -> np.ndarray:
        """New entries holding `ids` back to back, `ids_len` each; returns their entry numbers."""
        new = np.arange(self.num_entries, self.num_entries + ids_len.size)
        self._e_off.extend(self._tok.n + exclusive_cumsum(ids_len)[:-1])
        self._e_len.extend(ids_len)
        self._tok.extend(ids)
        return new

    def _encode_words(self, codes, nbytes, flat, starts, lens) -> tuple[np.ndarray, np.ndarray]:
        """Encode pieces that are one pre-tokenizer word each with the tokenizer's own model (a class
        run, or a space + a class run: every class change is a word cut, and so a piece boundary;
        `_piece_kinds` picks them). Their byte-level symbols are made here, vectorised, and handed
        over, NUL-separated, to a copy of the tokenizer whose pre-tokenizer only splits at NUL
        (`CharDelimiterSplit`; no byte-level symbol is NUL), which skips its regex and byte mapping
        (a third of its time on FAST pieces), in one string per thread: cheaper than a list of words
        (one Python string each, converted one by one). Ids are split back by their byte lengths;
        any mismatch sends the pieces through the whole tokenizer one by one."""
        sym = byte_symbols(codes)
        m = nbytes.size
        spaced = np.zeros(sym.size + m, np.uint32)
        nul = np.cumsum(nbytes + 1) - 1  # a NUL after each piece
        keep = np.ones(sym.size + m, bool)
        keep[nul] = False
        spaced[keep] = sym
        joined = text(spaced)
        groups = np.array_split(np.arange(m), min(m, self.threads))
        first = [0, *(nul[[g[0] - 1 for g in groups[1:]]] + 1).tolist()]
        strings = [joined[a:e] for a, e in zip(first, nul[[g[-1] for g in groups]].tolist(), strict=True)]
        ids_out, lens_out = [], []
        for g, enc in zip(groups, self._raw.encode_batch_fast(strings), strict=True):
            ids, ln = self._split_back(
                _as_array(enc.ids),
                nbytes[g],
                lambda g=g: self._encode_strings(self._strings(flat, starts[g], lens[g])),
            )
            ids_out.append(ids)
            lens_out.append(ln)
        return np.concatenate(ids_out), np.concatenate(lens_out)

    def _split_back(self, ids: np.ndarray, nbytes: np.ndarray, one_by_one) -> tuple[np.ndarray, np.ndarray]:
        """(ids, ids per piece) of pieces encoded back to back: split where the ids' byte lengths reach
        each piece's end; if any piece end falls inside a token, `one_by_one()` re-encodes them."""
        tok_ends = np.cumsum(self._tok_nbytes[ids])
        piece_ends = np.cumsum(nbytes)
        cut = np.searchsorted(tok_ends, piece_ends)
        if cut.size and (
            cut[-1] != ids.size - 1 or (tok_ends[np.minimum(cut, ids.size - 1)] != piece_ends).any()
        ):
            lists = one_by_one()
            return (
                np.fromiter((t for x in lists for t in x), np.int64),
                np.array([len(x) for x in lists], np.int64),
            )
        return ids, np.diff(cut, prepend=-1)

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
            if self._rules.newline_id is not None:
                ids = ids[ids != self._rules.newline_id]
            ids, ln = self._split_back(
                ids, nbytes[g], lambda g=g: self._encode_strings(strings[g[0] : g[-1] + 1])
            )
            ids_out.append(ids)
            lens_out.append(ln)
        return np.concatenate(ids_out), np.concatenate(lens_out)

    def _encode_strings(self, strings: list[str]) -> list[list[int]]:
        encode_batch = getattr(self.bpe, "encode_batch_fast", self.bpe.encode_batch)
        return [e.ids for e in encode_batch(strings)]
