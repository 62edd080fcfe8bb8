"""FAST action tokenizer (Pertsch et al. 2025, "FAST: Efficient Action Tokenization for VLAs").

A chunk `a[T, D]` becomes: orthonormal DCT-II along time per dimension, `round(coeff * scale)` (half to
even), flattened coefficient-major / dimension-minor (the first D values are every dimension's DC term),
shifted by `-min_token` so every value is >= 0, written as one character per value and byte-pair
encoded with the Hugging Face `tokenizers` BPE. The file layout (`tokenizer.json` +
`processor_config.json`) is the one of the released FAST / FAST+ tokenizers, so those load unchanged
and give the reference `UniversalActionProcessor`'s token ids exactly.

Departures from the reference, all about failing loudly instead of silently:
- A coefficient the vocabulary cannot represent (below `min_token`, which the reference clamps to 0, or
  one whose byte-level symbols the BPE never saw, which the reference silently drops) raises
  `FastEncodeError`, or is clipped to the nearest representable value when the caller asks for it.
- Decoding returns a per-example `valid` mask (or raises `FastDecodeError` with `strict=True`): ids
  outside the vocabulary, invalid UTF-8, a wrong number of coefficients or a coefficient outside the
  representable range are flagged. Invalid rows hold zeros and `valid` is False; they are never NaN.
- No hidden state: `time_horizon` / `action_dim` come from the call or the config, not from the last
  encode.
- The DCT is a precomputed orthonormal DCT-II matrix applied in float64 to the whole batch; float32
  DCTs can flip rounding ties (see ../shared/oracle/fast/README.md).

Axis letters: B batch, T time steps, D action dimensions, K DCT coefficients (K = T).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import itertools
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import numpy as np
import tokenizers
from jaxtyping import Bool, Float, Int

from pi05._fast_arrays import exclusive_cumsum
from pi05._fast_arrays import ranges as _ranges
from pi05._fast_bpe import CachedBpe
from pi05._fast_bpe import byte_level_tables as _byte_level_tables

__all__ = [
    "FastDecodeError",
    "FastEncodeError",
    "FastTokenMap",
    "FastTokenizer",
    "dct_matrix",
    "fit",
    "load",
]

# Largest code point we tabulate: anything above cannot be represented by a FAST vocabulary of a few
# thousand tokens (3-byte UTF-8 symbols would all have to have been seen in training).
_MAX_CODEPOINT = 1 << 16
# Rows per block in encode / decode: about this many coefficients, so temporaries stay in cache.
_BLOCK_CODES = 1 << 18


class FastEncodeError(ValueError):
    """A chunk has DCT coefficients the FAST vocabulary cannot represent."""


class FastDecodeError(ValueError):
    """A FAST id sequence does not decode to a valid action chunk."""


@functools.lru_cache(maxsize=32)
def dct_matrix(n: int) -> np.ndarray:
    """Orthonormal DCT-II matrix `C[k, t]` (float64, read-only): `coeff = C @ x`, `x = C.T @ coeff`."""
    t = np.arange(n, dtype=np.float64)
    k = t[:, None]
    c = np.cos(np.pi * (2.0 * t[None, :] + 1.0) * k / (2.0 * n)) * np.sqrt(2.0 / n)
    c[0] *= np.sqrt(0.5)
    c.setflags(write=False)
    return c


def _utf8_bytes(cp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """UTF-8 bytes of code points < 2**16 as a [N, 3] table (unused slots -1) and the byte counts."""
    n = np.where(cp < 0x80, 1, np.where(cp < 0x800, 2, 3))
    out = np.full((cp.size, 3), -1, dtype=np.int64)
    one, two, three = n == 1, n == 2, n == 3
    out[one, 0] = cp[one]
    out[two, 0] = 0xC0 | (cp[two] >> 6)
    out[two, 1] = 0x80 | (cp[two] & 0x3F)
    out[three, 0] = 0xE0 | (cp[three] >> 12)
    out[three, 1] = 0x80 | ((cp[three] >> 6) & 0x3F)
    out[three, 2] = 0x80 | (cp[three] & 0x3F)
    return out, n


@dataclasses.dataclass(frozen=True, kw_only=True)
class FastTokenMap:
    """Where FAST ids live in a language model's vocabulary.

    openpi maps FAST id `t` to `vocab_size - 1 - num_skip - t`: counting down from just below the
    `num_skip` = 128 `<seg>` tokens at the top of PaliGemma's 257 152-token vocabulary. A custom VLA
    with its own vocabulary sets `vocab_size` (and `num_skip`, 0 when nothing is reserved on top).
    """

    vocab_size: int
    fast_vocab_size: int
    num_skip: int = 128

    def __post_init__(self):
        if self.num_skip < 0:
            raise ValueError(f"FastTokenMap.num_skip must be >= 0, got {self.num_skip}")
        if self.fast_vocab_size <= 0:
            raise ValueError(f"FastTokenMap.fast_vocab_size must be > 0, got {self.fast_vocab_size}")
        if self.fast_vocab_size + self.num_skip > self.vocab_size:
            raise ValueError(
                "FastTokenMap: fast_vocab_size + num_skip must be <= vocab_size, got "
                f"{self.fast_vocab_size} + {self.num_skip} > {self.vocab_size}"
            )

    @property
    def lm_range(self) -> tuple[int, int]:
        """Half-open range `[lo, hi)` of LM ids that FAST ids occupy."""
        hi = self.vocab_size - self.num_skip
        return hi - self.fast_vocab_size, hi

    def to_lm(self, fast_ids: Int[np.ndarray, "*N"] | Sequence[int]) -> Int[np.ndarray, "*N"]:
        """FAST ids -> LM ids; raises ValueError for ids outside `[0, fast_vocab_size)`."""
        ids = np.asarray(fast_ids, dtype=np.int64)
        if ids.size and (ids.min() < 0 or ids.max() >= self.fast_vocab_size):
            raise ValueError(
                f"FastTokenMap.to_lm: FAST ids must be in [0, {self.fast_vocab_size}), got range "
                f"[{ids.min()}, {ids.max()}]"
            )
        return (self.vocab_size - 1 - self.num_skip - ids).astype(np.int32)

    def from_lm(
        self, lm_ids: Int[np.ndarray, "*N"] | Sequence[int]
    ) -> tuple[Int[np.ndarray, "*N"], Bool[np.ndarray, "*N"]]:
        """LM ids -> (FAST ids, mask of the ids that were in the FAST range); others map to 0."""
        ids = np.asarray(lm_ids, dtype=np.int64)
        lo, hi = self.lm_range
        ok = (ids >= lo) & (ids < hi)
        return np.where(ok, self.vocab_size - 1 - self.num_skip - ids, 0).astype(np.int32), ok


class FastTokenizer:
    """A fitted FAST tokenizer: DCT + scale + BPE. Build with `fit` or `load`; see the module docstring."""

    def __init__(
        self,
        bpe: tokenizers.Tokenizer,
        *,
        scale: float | int,
        vocab_size: int,
        min_token: int,
        time_horizon: int | None = None,
        action_dim: int | None = None,
        cache: bool = True,
    ):
        if not scale > 0:
            raise ValueError(f"FastTokenizer.scale must be > 0, got {scale}")
        self.bpe = bpe
        self.scale = scale
        self.vocab_size = int(vocab_size)
        self.min_token = int(min_token)
        self.time_horizon = time_horizon
        self.action_dim = action_dim
        self._build_tables()
        # Piece cache over the tokenizer's own BPE (pi05/_fast_bpe.py says why the ids are exact).
        self.bpe_cache = CachedBpe(bpe, zero=-self.min_token, max_code=self.max_value) if cache else None

    # ---- tables derived from the vocabulary ---------------------------------------------------------

    def _build_tables(self) -> None:
        char_to_byte, byte_to_cp = _byte_level_tables()
        vocab = self.bpe.get_vocab()
        self.num_ids = max(vocab.values()) + 1 if vocab else 0
        # Bytes of each id exactly as the ByteLevel decoder produces them: symbols of the byte-level
        # alphabet map to their byte; a token holding any other character (the raw initial alphabet the
        # reference trainer adds) decodes to its own UTF-8 bytes.
        pieces: list[bytes] = [b""] * self.num_ids
        for tok, i in vocab.items():
            if all(c in char_to_byte for c in tok):
                pieces[i] = bytes(char_to_byte[c] for c in tok)
            else:
                pieces[i] = tok.encode("utf-8")
        self._id_nbytes = np.array([len(p) for p in pieces], dtype=np.int64)
        self._id_offset = np.concatenate([[0], np.cumsum(self._id_nbytes)[:-1]]).astype(np.int64)
        self._id_bytes = np.frombuffer(b"".join(pieces), dtype=np.uint8)
        # A value v survives encoding iff every byte-level symbol of UTF-8(chr(v)) is a vocabulary
        # token: BPE starts from single symbols and, with no unk token, drops unknown ones.
        byte_known = np.array([chr(int(byte_to_cp[b])) in vocab for b in range(256)])
        cps = np.arange(_MAX_CODEPOINT, dtype=np.int64)
        table, _ = _utf8_bytes(cps)
        known = np.where(table >= 0, byte_known[np.clip(table, 0, 255)], True).all(axis=1)
        known[0xD800:0xE000] = False  # surrogates have no UTF-8 encoding
        self.representable = known
        # id -> code points, for ids whose bytes are whole UTF-8 of representable code points.
        id_cps: list[list[int]] = []
        for p in pieces:
            try:
                c = [ord(ch) for ch in p.decode("utf-8")]
            except UnicodeDecodeError:
                c = None
            id_cps.append(c if c is not None and all(x < _MAX_CODEPOINT and known[x] for x in c) else [])
        self._id_whole = np.array([bool(c) or not p for c, p in zip(id_cps, pieces, strict=True)], bool)
        self._cp_len = np.array([len(c) for c in id_cps], np.int64)
        self._cp_off = np.concatenate([[0], np.cumsum(self._cp_len)[:-1]]).astype(np.int64)
        self._cp = np.array([x for c in id_cps for x in c], np.int32)
        # The nonzero coefficients of each id, as (position among its code points, float value
        # (code + min_token) / scale: the same float operations as on the integers). The zero
        # coefficient decodes to 0.0, so a row starts as zeros and only these are written.
        value = self._cp.astype(np.int64) + self.min_token
        nonzero = value != 0
        id_of_cp = np.repeat(np.arange(self.num_ids), self._cp_len)
        self._nz_len = np.bincount(id_of_cp[nonzero], minlength=self.num_ids).astype(np.int64)
        self._nz_off = exclusive_cumsum(self._nz_len)[:-1]
        self._nz_pos = (np.arange(self._cp.size) - np.repeat(self._cp_off, self._cp_len))[nonzero]
        self._nz_val = value[nonzero].astype(np.float64) / self.scale
        self.max_value = int(np.flatnonzero(known).max()) if known.any() else -1
        # Nearest representable value for clipping (ties go down).
        idx = np.flatnonzero(known)
        if idx.size:
            pos = np.clip(np.searchsorted(idx, cps), 1, max(idx.size - 1, 1))
            lo, hi = idx[pos - 1], idx[np.minimum(pos, idx.size - 1)]
            self._nearest = (
                np.where(cps - lo <= hi - cps, lo, hi) if idx.size > 1 else np.full_like(cps, idx[0])
            )
            self._nearest = np.where(cps < idx[0], idx[0], self._nearest)

    def _bpe_encode(self, v: np.ndarray, ends: np.ndarray | None = None) -> list[list[int]]:
        if self.bpe_cache is not None:
            return self.bpe_cache.encode(v, ends=ends)
        n = v.shape[1]
        # One UTF-32 decode for the whole batch, then fixed-width slices: every value is one character.
        text = np.ascontiguousarray(v, dtype="<u4").tobytes().decode("utf-32-le")
        strings = [text[i * n : (i + 1) * n] for i in range(v.shape[0])]
        encode_batch = getattr(self.bpe, "encode_batch_fast", self.bpe.encode_batch)
        return [e.ids for e in encode_batch(strings)]

    # ---- encode -------------------------------------------------------------------------------------

    def quantize(self, chunks: Float[np.ndarray, "B T D"]) -> Int[np.ndarray, "B T D"]:
        """Rounded, scaled DCT coefficients (before the `min_token` shift), float64 throughout."""
        return self._rounded(chunks).astype(np.int64)

    def _rounded(self, chunks: Float[np.ndarray, "B T D"], check: bool = True) -> np.ndarray:
        """`check=False`: the caller checks the result instead (NaN / inf in a chunk reach its DC
        coefficients, whose DCT weights are all positive)."""
        x = np.asarray(chunks, dtype=np.float64)
        if x.ndim != 3:
            raise ValueError(f"chunks must have shape [B, T, D], got shape {x.shape}")
        if check and not np.isfinite(x).all():
            raise FastEncodeError("chunks contain NaN or inf")
        with np.errstate(invalid="ignore", over="ignore") if not check else contextlib.nullcontext():
            coeff = np.matmul(dct_matrix(x.shape[1]), x)
            coeff *= self.scale
        return np.rint(coeff, out=coeff)

    def representable_mask(self, chunks: Float[np.ndarray, "B T D"]) -> Bool[np.ndarray, " B"]:
        """Which chunks encode exactly (every shifted coefficient has a vocabulary symbol)."""
        v, lo, hi, _ = self._shifted(chunks)
        return self._representable(v, lo, hi).all(axis=1)

    def _shifted(self, chunks: Float[np.ndarray, "B T D"]) -> tuple[np.ndarray, int, int, np.ndarray]:
        """(shifted codes [B, T * D] int32, their min and max, one past each row's last code that is
        not the zero coefficient's (0 if none)). One pass of blocks of rows, each in cache: the
        DCT, rounding, shift, range and the last nonzero are computed while a block is there."""
        # int32 halves the memory traffic; values beyond any code point are clipped first, so they
        # stay unrepresentable instead of wrapping around.
        x = np.asarray(chunks)
        if x.ndim != 3:
            raise ValueError(f"chunks must have shape [B, T, D], got shape {x.shape}")
        b, t, d = x.shape
        n = t * d
        out = np.empty((b, n), np.int32)
        ends = np.zeros(b, np.int64)
        lo, hi = 0, 0
        step = max(1, _BLOCK_CODES // max(n, 1))
        zero = -self.min_token
        # Position + 1 of each code, to find each row's last nonzero by one max.
        pos = np.arange(1, n + 1, dtype=np.int16 if n < (1 << 15) else np.int32)
        for s in range(0, b, step):
            r = self._rounded(x[s : s + step], check=False).reshape(-1, n)
            if not r.size:
                continue
            r -= self.min_token
            r_lo, r_hi = float(r.min()), float(r.max())  # NaN if any code is
            if not (np.isfinite(r_lo) and np.isfinite(r_hi)):
                if not np.isfinite(x[s : s + step]).all():
                    raise FastEncodeError("chunks contain NaN or inf")
                np.nan_to_num(r, copy=False, nan=-1.0)  # finite input overflowed: unrepresentable
                r_lo, r_hi = float(r.min()), float(r.max())
            if r_lo < -1 or r_hi > 2 * _MAX_CODEPOINT:
                np.clip(r, -1, 2 * _MAX_CODEPOINT, out=r)
                r_lo, r_hi = max(r_lo, -1.0), min(r_hi, 2.0 * _MAX_CODEPOINT)
            blk = out[s : s + step]
            blk[...] = r
            lo, hi = (int(r_lo), int(r_hi)) if s == 0 else (min(lo, int(r_lo)), max(hi, int(r_hi)))
            ends[s : s + step] = ((blk != zero) * pos).max(axis=1)
        return out, lo, hi, ends

    def _representable(self, v: np.ndarray, lo: int | None = None, hi: int | None = None) -> np.ndarray:
        """Which codes of `v` have vocabulary symbols; `lo` / `hi`: v's min and max, when known."""
        if lo is None or hi is None:
            lo, hi = (int(v.min()), int(v.max())) if v.size else (0, 0)
        if lo >= 0 and hi < _MAX_CODEPOINT:
            # The usual case, without a gather per coefficient: no value hits one of the few holes.
            holes = np.flatnonzero(~self.representable[lo : hi + 1])
            if holes.size <= 8 and not any((v == lo + h).any() for h in holes.tolist()):
                return np.ones(v.shape, bool)
        inside = (v >= 0) & (v < _MAX_CODEPOINT)
        return inside & self.representable[np.where(inside, v, 0)]

    def encode(
        self,
        chunks: Float[np.ndarray, "B T D"],
        *,
        on_unrepresentable: Literal["raise", "clip"] = "raise",
    ) -> list[list[int]]:
        """Encode a batch of chunks to one list of FAST ids per chunk.

        Args:
            chunks: float `[B, T, D]`, normally in the normalised range the tokenizer was fitted on.
            on_unrepresentable: "raise" (default) raises `FastEncodeError` naming the offending chunks;
                "clip" replaces each unrepresentable coefficient by the nearest representable one
                (check `representable_mask` first if you need to know which chunks changed).
        """
        v, lo, hi, ends = self._shifted(chunks)
        ok = self._representable(v, lo, hi)
        if not ok.all():
            if on_unrepresentable == "raise":
                bad = np.flatnonzero(~ok.all(axis=1))
                vals = self.quantize(np.asarray(chunks)[bad[:8]]).reshape(-1)[~ok[bad[:8]].reshape(-1)]
                raise FastEncodeError(
                    f"{bad.size} chunk(s) (first: {bad[:8].tolist()}) have quantised DCT coefficients "
                    f"the FAST vocabulary cannot represent (e.g. {vals[:4].tolist()}; representable "
                    f"range [{self.min_token}, {self.min_token + self.max_value}]); the reference would "
                    "silently clamp or drop them. Pass on_unrepresentable='clip' to saturate."
                )
            if on_unrepresentable != "clip":
                raise ValueError(f"on_unrepresentable must be 'raise' or 'clip', got {on_unrepresentable!r}")
            v, ends = self._nearest[np.clip(v, 0, _MAX_CODEPOINT - 1)], None
        if v.size == 0:
            return [[] for _ in range(v.shape[0])]
        return self._bpe_encode(v, ends)

    # ---- decode -------------------------------------------------------------------------------------

    def decode(
        self,
        id_lists: Sequence[Sequence[int]] | Sequence[np.ndarray],
        *,
        time_horizon: int | None = None,
        action_dim: int | None = None,
        strict: bool = False,
    ) -> tuple[Float[np.ndarray, "B T D"], Bool[np.ndarray, " B"]]:
        """Decode FAST id lists to `(actions [B, T, D] float64, valid [B])`.

        A row is valid iff all ids are in the vocabulary, their bytes are valid UTF-8, they give exactly
        `T * D` coefficients and each coefficient is representable. Invalid rows are zeros with
        `valid` False; `strict=True` raises `FastDecodeError` instead.
        """
        t = time_horizon if time_horizon is not None else self.time_horizon
        d = action_dim if action_dim is not None else self.action_dim
        if t is None or d is None or t <= 0 or d <= 0:
            raise ValueError(
                "decode needs positive time_horizon and action_dim (from the call or the config), got "
                f"time_horizon={t}, action_dim={d}"
            )
        b = len(id_lists)
        rows = [r if isinstance(r, list) else np.asarray(r, dtype=np.int64).reshape(-1) for r in id_lists]
        lens = np.fromiter(map(len, rows), np.int64, b)
        flat = np.fromiter(itertools.chain.from_iterable(rows), np.int64, int(lens.sum()))
        first_id = np.cumsum(lens) - lens

        def per_row(x: np.ndarray) -> np.ndarray:  # sum of x over each row's ids
            c = exclusive_cumsum(x)
            return c[first_id + lens] - c[first_id]

        in_vocab = (flat >= 0) & (flat < self.num_ids)
        ids_ok = per_row(~in_vocab) == 0
        safe = np.where(in_vocab, flat, 0)
        n = t * d
        reasons: dict[int, str] = {
            int(i): f"ids outside the vocabulary [0, {self.num_ids})" for i in np.flatnonzero(~ids_ok)
        }
        # Rows of ids that are each whole UTF-8 of representable code points (nearly all) come
        # straight from the id -> code points table; the others go through their bytes.
        whole = self._id_whole[safe] & in_vocab
        simple = ids_ok & (per_row(~whole) == 0)
        count = per_row(self._cp_len[safe] * in_vocab)
        good = simple & (count == n)
        for i in np.flatnonzero(simple & ~good):
            reasons[int(i)] = f"{count[i]} coefficients, expected time_horizon*action_dim = {t}*{d} = {n}"
        byte_rows: dict[int, np.ndarray] = {}  # rows decoded through their bytes: coefficients
        for i in np.flatnonzero(ids_ok & ~simple).tolist():
            ids = np.asarray(rows[i], dtype=np.int64)
            raw = self._id_bytes[_ranges(self._id_offset[ids], self._id_nbytes[ids])].tobytes()
            try:
                s = raw.decode("utf-8")
            except UnicodeDecodeError:
                reasons[i] = "bytes are not valid UTF-8"
                continue
            if len(s) != n:
                reasons[i] = f"{len(s)} coefficients, expected time_horizon*action_dim = {t}*{d} = {n}"
                continue
            values = np.frombuffer(s.encode("utf-32-le"), dtype="<u4").astype(np.int64)
            if not self._representable(values).all():
                reasons[i] = "coefficient outside the representable range"
                continue
            byte_rows[i] = ((values + self.min_token).astype(np.float64) / self.scale).reshape(t, d)
        valid = np.ones(b, bool)
        valid[list(reasons)] = False
        if strict and reasons:
            first = sorted(reasons)[:8]
            raise FastDecodeError(
                f"{len(reasons)} of {b} FAST sequence(s) are invalid: "
                + "; ".join(f"row {i}: {reasons[i]}" for i in first)
            )
        # Block by block: the coefficients go into a small zeroed buffer (in cache), the inverse DCT
        # writes the output once (a fresh 128 MB array costs a page fault per page touched twice).
        out = np.empty((b, t, d))
        inverse = dct_matrix(t).T
        step = max(1, _BLOCK_CODES // n)
        buf = np.zeros((min(step, b), t, d))
        flat_buf = buf.reshape(-1)
        good_rows = np.flatnonzero(good)
        byte_idx = np.array(sorted(byte_rows), np.int64)
        bounds = np.searchsorted(good_rows, np.arange(0, b + step, step))
        for k, s in enumerate(range(0, b, step)):
            e = min(s + step, b)
            blk = good_rows[bounds[k] : bounds[k + 1]]
            coeff = buf[: e - s]
            coeff[:] = 0.0
            sel = safe[_ranges(first_id[blk], lens[blk])]
            # Each id's first code point in the block: its row's start plus the code points before
            # it in the row (every good row has exactly n).
            start = exclusive_cumsum(self._cp_len[sel])[:-1]
            start += np.repeat((blk - s - np.arange(blk.size)) * n, lens[blk])
            nz = self._nz_len[sel]
            at = _ranges(self._nz_off[sel], nz)
            flat_buf[np.repeat(start, nz) + self._nz_pos[at]] = self._nz_val[at]
            for i in byte_idx[np.searchsorted(byte_idx, s) : np.searchsorted(byte_idx, e)].tolist():
                coeff[i - s] = byte_rows[i]
            np.matmul(inverse, coeff, out=out[s:e])
        out[~valid] = 0.0
        return out, valid

    # ---- persistence --------------------------------------------------------------------------------

    def config(self) -> dict:
        """The `processor_config.json` fields of the released FAST+ tokenizer."""
        scale = int(self.scale) if float(self.scale).is_integer() else float(self.scale)
        return {
            "action_dim": self.action_dim,
            "min_token": self.min_token,
            "processor_class": "UniversalActionProcessor",
            "scale": scale,
            "time_horizon": self.time_horizon,
            "vocab_size": self.vocab_size,
        }

    def save(self, directory: str | Path) -> Path:
        """Write `tokenizer.json`, `processor_config.json` (+ the two small HF side files)."""
        path = Path(directory)
        path.mkdir(parents=True, exist_ok=True)
        self.bpe.save(str(path / "tokenizer.json"))
        (path / "processor_config.json").write_text(
            json.dumps(self.config(), indent=2, sort_keys=True) + "\n"
        )
        # Written by the reference's save_pretrained; harmless, and let HF loaders find the tokenizer.
        hf_cfg = {
            "added_tokens_decoder": {},
            "clean_up_tokenization_spaces": False,
            "extra_special_tokens": {},
            "processor_class": "UniversalActionProcessor",
            "tokenizer_class": "PreTrainedTokenizerFast",
        }
        (path / "tokenizer_config.json").write_text(json.dumps(hf_cfg, indent=2, sort_keys=True) + "\n")
        (path / "special_tokens_map.json").write_text("{}\n")
        return path

    def __repr__(self) -> str:
        return (
            f"FastTokenizer(scale={self.scale}, vocab_size={self.vocab_size}, min_token={self.min_token}, "
            f"time_horizon={self.time_horizon}, action_dim={self.action_dim}, num_ids={self.num_ids})"
        )


def load(directory: str | Path) -> FastTokenizer:
    """Load a FAST tokenizer directory (ours, the oracle's, or the released FAST / FAST+)."""
    path = Path(directory)
    cfg_path, tok_path = path / "processor_config.json", path / "tokenizer.json"
    for p in (cfg_path, tok_path):
        if not p.is_file():
            raise FileNotFoundError(f"FAST tokenizer directory {path} lacks {p.name}")
    cfg = json.loads(cfg_path.read_text())
    missing = [k for k in ("scale", "vocab_size", "min_token") if k not in cfg]
    if missing:
        raise ValueError(f"{cfg_path} lacks required field(s) {missing}")
    return FastTokenizer(
        tokenizers.Tokenizer.from_file(str(tok_path)),
        scale=cfg["scale"],
        vocab_size=cfg["vocab_size"],
        min_token=cfg["min_token"],
        time_horizon=cfg.get("time_horizon"),
        action_dim=cfg.get("action_dim"),
    )


def fit(
    action_chunks: Float[np.ndarray, "B T D"],
    *,
    vocab_size: int = 1024,
    scale: float | int = 10,
    time_horizon: int | None = None,
    action_dim: int | None = None,
) -> FastTokenizer:
    """Fit FAST on a user's chunks, as the reference `UniversalActionProcessor.fit` does.

    `min_token` is the smallest quantised coefficient; the BPE is a byte-level BPE whose initial
    alphabet is every shifted value up to the largest one, trained with `min_frequency=2`.
    `time_horizon` / `action_dim` default to the chunks' shape (the reference leaves them None).
    """
    x = np.asarray(action_chunks, dtype=np.float64)
    if x.ndim != 3 or x.shape[0] == 0:
        raise ValueError(f"action_chunks must have shape [B, T, D] with B > 0, got {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError("action_chunks contain NaN or inf")
    q = np.rint(np.matmul(dct_matrix(x.shape[1]), x) * scale).astype(np.int64).reshape(x.shape[0], -1)
    min_token, max_token = int(q.min()), int(q.max())
    if max_token - min_token > vocab_size:
        raise ValueError(
            f"vocab_size must be >= max_token - min_token = {max_token} - ({min_token}) = "
            f"{max_token - min_token} for scale {scale}, got {vocab_size}; raise vocab_size or lower scale"
        )
    v = q - min_token
    text = np.ascontiguousarray(v, dtype="<u4").tobytes().decode("utf-32-le")
    n = v.shape[1]
    bpe = tokenizers.Tokenizer(tokenizers.models.BPE())
    bpe.pre_tokenizer = tokenizers.pre_tokenizers.ByteLevel(add_prefix_space=False, trim_offsets=True)
    bpe.decoder = tokenizers.decoders.ByteLevel(add_prefix_space=True, trim_offsets=True)
    bpe.post_processor = tokenizers.processors.ByteLevel(add_prefix_space=True, trim_offsets=False)
    trainer = tokenizers.trainers.BpeTrainer(
        vocab_size=vocab_size,
        min_frequency=2,
        show_progress=False,
        special_tokens=[],
        initial_alphabet=[chr(i) for i in range(max_token - min_token + 1)],
        max_token_length=10000,
    )
    bpe.train_from_iterator((text[i * n : (i + 1) * n] for i in range(v.shape[0])), trainer=trainer)
    return FastTokenizer(
        bpe,
        scale=scale,
        vocab_size=vocab_size,
        min_token=min_token,
        time_horizon=time_horizon if time_horizon is not None else x.shape[1],
        action_dim=action_dim if action_dim is not None else x.shape[2],
    )
