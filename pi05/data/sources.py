"""Data sources: one record per source with its kind and mixture weight, and the datasets behind them.

Kinds follow the π0.5 paper:

- ``MM`` mobile-manipulator robot data, ``ME`` multi-environment static robots, ``CE`` cross-embodiment
  lab data: robot episodes; the example trains actions (FAST tokens and / or flow);
- ``HL`` high-level subtask prediction: a robot frame whose text target is the current subtask label;
- ``WD`` web data: captioning / VQA / localisation, an image with a text target, no actions;
- ``VI`` verbal instructions: robot episodes whose prompt is a step-level verbal command.

A dataset is anything with ``sample(rng) -> dict`` (one example, see ``episodes.frame``) and
``describe() -> str``; ``RobotDataset`` and ``TextImageDataset`` are the two shapes used here.
"""

from __future__ import annotations

import dataclasses
import enum
import threading
from collections.abc import Callable, Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np

from pi05.data.episodes import DataError, Episode, frame, validate


class Kind(enum.StrEnum):
    MM = "MM"
    ME = "ME"
    CE = "CE"
    HL = "HL"
    WD = "WD"
    VI = "VI"

    @property
    def has_actions(self) -> bool:
        return self in (Kind.MM, Kind.ME, Kind.CE, Kind.VI)


@runtime_checkable
class Dataset(Protocol):
    def sample(self, rng: np.random.Generator) -> dict[str, Any]: ...
    def describe(self) -> str: ...


@dataclasses.dataclass(frozen=True, kw_only=True, eq=False)
class Source:
    """One entry of a mixture: a kind, a unique name, a weight, a dataset."""

    kind: Kind | str
    name: str
    weight: float | int
    dataset: Dataset

    def __post_init__(self):
        object.__setattr__(self, "kind", Kind(self.kind))
        if not self.name:
            raise ValueError("Source.name: expected a non-empty name")
        if not (self.weight >= 0 and np.isfinite(self.weight)):
            raise ValueError(f"Source.weight ({self.name}): expected a finite weight >= 0, got {self.weight}")


class RobotDataset:
    """Frames of robot episodes, each with its action chunk of length ``horizon``.

    ``episodes`` is a sequence (a list, ``EpisodeDir``, a LeRobot reader) loaded lazily and kept in a
    small cache. Frames are drawn uniformly over all steps of all episodes. ``target`` decides the text
    target: ``None`` for action examples, ``"subtask"`` for HL examples.
    """

    def __init__(
        self,
        episodes: Any,
        *,
        horizon: int,
        name: str = "robot",
        target: str | None = None,
        lengths: Any = None,
        cache: int = 64,
    ):
        if len(episodes) == 0:
            raise DataError(name, "empty dataset (no episodes)")
        if horizon < 1:
            raise ValueError(f"RobotDataset.horizon: expected >= 1, got {horizon}")
        if target not in (None, "subtask"):
            raise ValueError(f"RobotDataset.target: expected None or 'subtask', got {target!r}")
        self.episodes, self.horizon, self.name, self.target = episodes, horizon, name, target
        if lengths is None:
            lengths = getattr(episodes, "lengths", None)
        if lengths is None:
            lengths = [self._episode(i).length for i in range(len(episodes))]
        self.lengths = np.asarray(lengths, np.int64)
        if self.lengths.sum() == 0:
            raise DataError(name, "empty dataset (all episodes have 0 steps)")
        self._cum = np.cumsum(self.lengths)
        self._cache: dict[int, Episode] = {}
        self._cache_size = cache
        self._lock = threading.Lock()

    def _episode(self, i: int) -> Episode:
        cache = getattr(self, "_cache", None)
        hit = None if cache is None else cache.get(i)  # one lookup: another thread may evict `i`
        if hit is not None:
            return hit
        ep = validate(self.episodes[i])
        if cache is not None:
            # The loader's worker threads share this cache: evict and insert under a lock (two threads
            # evicting the same oldest entry raised KeyError in a main-job run).
            with self._lock:
                while cache and len(cache) >= self._cache_size:
                    cache.pop(next(iter(cache)), None)
                cache[i] = ep
        return ep

    def __len__(self) -> int:
        return int(self._cum[-1])

    def describe(self) -> str:
        return f"{self.name}: {len(self.episodes)} episodes, {len(self)} frames"

    def get(self, index: int) -> dict[str, Any]:
        i = int(np.searchsorted(self._cum, index, side="right"))
        t = index - (int(self._cum[i - 1]) if i else 0)
        ep = self._episode(i)
        ex = frame(ep, t, self.horizon)
        if self.target == "subtask":
            if ex["subtask"] is None:
                raise DataError(ex["where"], "HL source needs per-step subtask labels; this episode has none")
            ex["target"] = ex["subtask"]
        return ex

    def sample(self, rng: np.random.Generator) -> dict[str, Any]:
        return self.get(int(rng.integers(len(self))))


class TextImageDataset:
    """Image + prompt + text target examples (captioning, VQA, boxes): ``items[i]`` is a dict with
    ``images`` {camera: uint8 [H, W, 3]}, ``prompt`` and ``target``; or ``make(i)`` builds it on demand."""

    def __init__(
        self,
        items: Sequence[dict[str, Any]] | None = None,
        *,
        name: str = "web",
        make: Callable[[int], dict[str, Any]] | None = None,
        size: int | None = None,
    ):
        if (items is None) == (make is None):
            raise ValueError("TextImageDataset: pass exactly one of `items` and `make`")
        n = len(items) if items is not None else size
        if not n:
            raise DataError(name, "empty dataset (no items)")
        self.items, self.make, self.n, self.name = items, make, int(n), name

    def describe(self) -> str:
        return f"{self.name}: {self.n} image-text items"

    def sample(self, rng: np.random.Generator) -> dict[str, Any]:
        i = int(rng.integers(self.n))
        item = dict(self.items[i] if self.items is not None else self.make(i))  # type: ignore[misc]
        where = f"{self.name}[{i}]"
        for k in ("images", "prompt", "target"):
            if k not in item:
                raise DataError(where, f"image-text item lacks {k!r}; has {sorted(item)}")
        item.setdefault("where", where)
        item.setdefault("embodiment", None)
        return item
