"""A FAST tokenizer that remembers the ids of the chunks it has encoded.

A training loader encodes one action chunk per example, one call at a time (`pi05.data.transforms.Tokenize`),
and a call for one chunk costs ~1.5 ms of fixed work, however fast the batched path is. Over a run the
same (episode, frame) is drawn again and again: the `small` main job draws each of its ~100 k frames about
four times per stage, in two FAST stages. So the loader keeps the ids of every chunk it has seen.

    memo = MemoFast(fast)            # drop-in: same `encode`, everything else delegated
    memo.encode(chunks)              # rows seen before come from the memo, the rest in one batched call
    memo.stats()                     # {"hits": ..., "misses": ..., "entries": ...}

The key of a chunk is a 128-bit BLAKE2b digest of its shape, dtype and bytes, so the ids are exactly
those of `FastTokenizer.encode` (two different chunks would need a digest collision, ~2⁻⁶⁴ at 10⁹
entries). Keys cost 16 bytes instead of the chunk's ~0.5-2 KB. Once ``max_entries`` chunks are held, new
ones are encoded but not stored: the first pass over a dataset fills the memo, and later passes hit it.
Threads may share one memo (dict reads and writes are atomic; two threads missing the same chunk at
once both encode it, with equal results).
"""

from __future__ import annotations

import hashlib
from typing import Any, Literal

import numpy as np
from jaxtyping import Float

from pi05.fast import FastTokenizer


class MemoFast:
    """`FastTokenizer.encode` with a memo of chunk -> ids; other attributes come from the tokenizer."""

    def __init__(self, fast: FastTokenizer, *, max_entries: int = 2_000_000):
        if isinstance(fast, MemoFast):
            raise TypeError("MemoFast: the tokenizer is already memoised")
        if max_entries < 0:
            raise ValueError(f"MemoFast.max_entries: expected >= 0, got {max_entries}")
        self.fast, self.max_entries = fast, max_entries
        self._ids: dict[bytes, tuple[int, ...]] = {}
        self.hits = self.misses = 0
        self._absorbed_entries = 0  # memo entries of worker processes (`absorb`)

    def __getattr__(self, name: str) -> Any:  # decode, config, save, ... of the wrapped tokenizer
        if name == "fast":  # not set yet (e.g. during unpickling): do not recurse
            raise AttributeError(name)
        return getattr(self.fast, name)

    def __repr__(self) -> str:
        return f"MemoFast({self.fast!r}, entries={len(self._ids)})"

    @staticmethod
    def _keys(x: np.ndarray, mode: str) -> list[bytes]:
        """One key per row of x: the digest of the rows' dtype and shape (hashed once), the row's
        bytes, then the mode's initial ("clip" may give ids where "raise" raises)."""
        head = hashlib.blake2b(f"{x.dtype.str}{x.shape[1:]}".encode(), digest_size=16)
        tag = mode[:1].encode()
        keys = []
        for row in np.ascontiguousarray(x):
            h = head.copy()
            h.update(row.tobytes())
            keys.append(h.digest() + tag)
        return keys

    def encode(
        self,
        chunks: Float[np.ndarray, "B T D"],
        *,
        on_unrepresentable: Literal["raise", "clip"] = "raise",
    ) -> list[list[int]]:
        """Same as `FastTokenizer.encode` (same ids, same errors)."""
        x = np.asarray(chunks)
        if x.ndim != 3:
            # let the tokenizer raise its own error for the wrong rank
            return self.fast.encode(x, on_unrepresentable=on_unrepresentable)
        keys = self._keys(x, on_unrepresentable)
        out: list[list[int] | None] = []
        todo: list[int] = []
        for i, k in enumerate(keys):
            ids = self._ids.get(k)
            out.append(None if ids is None else list(ids))
            if ids is None:
                todo.append(i)
        self.hits += len(keys) - len(todo)
        self.misses += len(todo)
        if todo:
            new = self.fast.encode(x[todo], on_unrepresentable=on_unrepresentable)
            for i, ids in zip(todo, new, strict=True):
                out[i] = ids
                if len(self._ids) < self.max_entries:
                    self._ids[keys[i]] = tuple(ids)
        return out  # type: ignore[return-value]

    def stats(self) -> dict[str, int]:
        """Hits, misses and memo entries; with a loader's worker processes, totals over them all
        (each worker's memo is its own)."""
        return {
            "hits": self.hits,
            "misses": self.misses,
            "entries": len(self._ids) + self._absorbed_entries,
        }

    def counters(self) -> dict[str, int]:  # `pi05.data.mixture.Counted`
        return {"hits": self.hits, "misses": self.misses, "entries": len(self._ids)}

    def absorb(self, delta) -> None:
        self.hits += delta.get("hits", 0)
        self.misses += delta.get("misses", 0)
        self._absorbed_entries += delta.get("entries", 0)
