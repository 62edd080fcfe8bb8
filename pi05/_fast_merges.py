"""The merge rules of a byte-level BPE `tokenizers` model, as arrays: whether the FAST piece cache
may use it, token lengths, and whether a merge crosses the cut between two tokens.

Why a module of its own: these are facts about the tokenizer alone (read once from its JSON), while
pi05/_fast_bpe.py is about cutting code strings and caching their pieces; its docstring proves
why `MergeRules.compatible` decides exactly when two pieces' ids may be joined.
"""

from __future__ import annotations

import functools

import numpy as np
import tokenizers

from pi05._fast_arrays import exclusive_cumsum, ranges

_NO_RANK = np.int64(1) << np.int64(62)
# Pair tables are num_ids ** 2 bytes: beyond this many ids the cache is not used.
_MAX_COMPAT_IDS = 4096
# Pairs checked per vectorised step of `compatible` (bounds the spine-pair temporaries).
_COMPAT_STEP = 1 << 13
# Up to this many ids, every pair is checked once when the rules are built (`_all_pairs`, ~60 ms
# and num_ids ** 2 bytes at 2048 ids); above, pairs are checked as they come and memoised.
_ALL_PAIRS_IDS = 2048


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


def byte_symbols(codes: np.ndarray) -> np.ndarray:
    """Code points -> the ByteLevel pre-tokenizer's symbols of their UTF-8 bytes (one per byte)."""
    _, byte_to_cp = byte_level_tables()
    c = np.asarray(codes, np.int64)
    if not c.size or c.max() < 0x80:
        return byte_to_cp[c]
    n = np.where(c < 0x80, 1, np.where(c < 0x800, 2, 3))
    lead = np.where(n == 1, c, np.where(n == 2, 0xC0 | (c >> 6), 0xE0 | (c >> 12)))
    b = np.stack([lead, 0x80 | ((c >> np.where(n == 3, 6, 0)) & 0x3F), 0x80 | (c & 0x3F)], axis=1)
    keep = np.arange(3)[None, :] < n[:, None]
    return byte_to_cp[b[keep]]


def unsupported(cfg: dict) -> str | None:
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
    for key in ("truncation", "padding"):
        if cfg.get(key) is not None:
            return f"the tokenizer has {key} set"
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


class MergeRules:
    """Token tables and the merge-crossing check of a BPE model (`reason` is None when usable)."""

    def __init__(self, bpe: tokenizers.Tokenizer, model: dict):
        self.bpe = bpe
        self.num_ids = 0
        self.reason = self._build(model)
        self._all = self.has_pair_tables and 0 < self.num_ids <= _ALL_PAIRS_IDS
        self._compat = self._all_pairs() if self._all else np.zeros(0, np.int8)
        self.clear()

    @property
    def has_pair_tables(self) -> bool:
        return self.reason is None and self.num_ids <= _MAX_COMPAT_IDS

    def clear(self) -> None:
        """Forget the memo of checked pairs (0 unknown, 1 compatible, 2 a merge crosses); a table of
        all pairs (small vocabularies) is a fact about the tokenizer and stays."""
        if not self._all:
            n = self.num_ids
            self._compat = np.zeros(n * n if self.has_pair_tables else 0, np.int8)

    def _all_pairs(self) -> np.ndarray:
        """`compatible`'s answer for every pair at once, as its memo (1 compatible, 2 a merge crosses):
        the same test as `_crosses`, in two steps over whole rows. G[b, x] = lowest rank of a merge
        (x, y), y on b's left spine, that fires on b's side (rank <= ry); a merge crosses (a, b) iff
        G[b, x] < rx for some x on a's right spine. Spines are walked by depth, so every step is one
        gather of whole rows."""
        n = self.num_ids
        inf = np.int16(np.iinfo(np.int16).max)  # ranks < num_ids <= _ALL_PAIRS_IDS

        def by_depth(spine):
            off, tok, rank = spine
            ln = np.diff(off)
            for d in range(int(ln.max())):
                own = np.flatnonzero(ln > d)
                yield own, tok[off[own] + d], np.minimum(rank[off[own] + d], inf).astype(np.int16)

        rank_yx = np.full(n * n, inf, np.int16)  # [y, x]: the rank of merge (x, y)
        rank_yx[self.creator_r[self._made] * n + self.creator_l[self._made]] = self._rank_of[self._made]
        rank_yx = rank_yx.reshape(n, n)
        g = np.full((n, n), inf, np.int16)  # [b, x]
        for own, y, ry in by_depth(self._lspine):
            rows = rank_yx[y]
            rows[rows > ry[:, None]] = inf
            g[own] = np.minimum(g[own], rows)
        g = np.ascontiguousarray(g.T)  # [x, b]
        crosses = np.zeros((n, n), bool)  # [a, b]
        for own, x, rx in by_depth(self._rspine):
            crosses[own] |= g[x] < rx[:, None]
        return crosses.reshape(-1).view(np.int8) + np.int8(1)  # 1 compatible, 2 crosses

    def _build(self, model: dict) -> str | None:
        vocab: dict[str, int] = model.get("vocab", {})
        self.tok_nbytes = self.tok_nchars = np.zeros(0, np.int64)
        self.tok_lead = np.zeros(0, bool)
        self.creator_l = self.creator_r = np.zeros(0, np.int64)
        self.newline_id = None
        if not vocab:
            return "the BPE model has no vocabulary"
        n = max(vocab.values()) + 1 if vocab else 0
        creator_l = np.full(n, -1, np.int64)
        creator_r = np.full(n, -1, np.int64)
        rank_of = np.full(n, -1, np.int64)
        seen: set[tuple[int, int]] = set()
        for rank, m in enumerate(model.get("merges", [])):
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
        self.creator_l, self.creator_r = creator_l, creator_r
        char_to_byte, _ = byte_level_tables()
        nbytes = np.zeros(n, np.int64)
        nchars = np.zeros(n, np.int64)  # UTF-8 lead bytes: the code points a token starts
        lead_first = np.ones(n, bool)  # the token starts at a code point boundary
        for tok, i in vocab.items():
            raw = [char_to_byte.get(c, 0) for c in tok]  # byte-level symbols: one per byte
            nbytes[i] = len(raw)
            nchars[i] = sum((x & 0xC0) != 0x80 for x in raw)
            lead_first[i] = not raw or (raw[0] & 0xC0) != 0x80
        self.tok_nbytes, self.tok_nchars, self.tok_lead = nbytes, nchars, lead_first
        ((newline, _),) = self.bpe.pre_tokenizer.pre_tokenize_str("\n")
        self.newline_id = vocab.get(newline)
        if n <= _MAX_COMPAT_IDS:
            made = np.flatnonzero(creator_l >= 0)
            self._made, self._rank_of = made, rank_of
            self._merge_rank = np.full(n * n, -1, np.int16 if n < (1 << 15) else np.int32)
            self._merge_rank[creator_l[made] * n + creator_r[made]] = rank_of[made]
            self._rspine = _spines(creator_r, rank_of)
            self._lspine = _spines(creator_l, rank_of)
        return None

    def compatible(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """For token pairs (a, b) ending and starting two pieces: may their ids be joined (no merge
        crosses the cut)? Memoised per pair; False where the pair tables are absent."""
        if not self.has_pair_tables:
            return np.zeros(a.size, bool)
        if not a.size:
            return np.ones(0, bool)
        n = self.num_ids
        code = a.astype(np.int64) * n + b
        if self._all:
            return self._compat[code] == 1
        state = self._compat[code]
        unknown = np.unique(code[state == 0])
        for s in range(0, unknown.size, _COMPAT_STEP):
            c = unknown[s : s + _COMPAT_STEP]
            self._compat[c] = np.where(self._crosses(c // n, c % n), 2, 1)
        return self._compat[code] == 1

    def _crosses(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Whether some merge (x, y), x on a's right spine and y on b's left spine, would fire."""
        pair, fires, _ = self._fires(a, b)
        return np.bincount(pair[fires], minlength=a.size) > 0

    def merges_whole(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """For tokens a, b that are the BPE of their own texts: is the BPE of a's text + b's text the
        single token merge(a, b)? Exactly when (a, b) is a merge and no other spine pair fires: both
        sides then evolve alone to a and b (see `_fires`), and the merge (a, b) joins them."""
        if not self.has_pair_tables or not a.size:
            return np.zeros(a.size, bool)
        pair, fires, top = self._fires(a, b)
        other = np.bincount(pair[fires & ~top], minlength=a.size) > 0
        whole = np.bincount(pair[fires & top], minlength=a.size) > 0
        return whole & ~other

    def _fires(self, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per spine pair (x, y), x on a's right spine and y on b's left spine: (which (a, b) pair it
        belongs to, whether its merge fires while both sides evolve alone, whether it is (a, b))."""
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
        owner = pair[row]
        # A spine starts with its token, and spine tokens are distinct: x == a is the top of a's.
        top = (x[row] == a[owner]) & (y == b[owner])
        return owner, fires, top
