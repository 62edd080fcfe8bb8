"""Robot episodes: the in-memory record, validation, our on-disk format, frame sampling.

An ``Episode`` holds one demonstration: per-camera uint8 images ``[T, H, W, 3]``, ``state [T, S]``,
``actions [T, A]``, the task prompt, optional per-step subtask labels, the embodiment name, control
mode and rate. ``validate`` rejects what must never enter training (NaN / inf, empty episodes,
length mismatches, an action or state dimension that is not the embodiment's, a camera the dataset
promises but the episode lacks) with a ``DataError`` that says where the episode came from.

On disk (our format)::

    root/meta.json                  {"format": "pi05-episodes", "version": 1, "embodiment", "fps",
                                     "control_mode", "cameras", "state_dim", "action_dim",
                                     "episodes": [{"file", "length", "prompt"}]}
    root/episode_000000.npz         state, actions, images/<camera>, subtasks (optional)
"""

from __future__ import annotations

import dataclasses
import json
import os
import threading
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

FORMAT = "pi05-episodes"


class DataError(ValueError):
    """Bad data, with where it came from (dataset path, episode, frame, source name)."""

    def __init__(self, where: str, problem: str):
        super().__init__(f"{where}: {problem}")
        self.where, self.problem = where, problem

    def __reduce__(self):  # pickled whole: a loader's worker process raises it in the parent
        return DataError, (self.where, self.problem)


@dataclasses.dataclass(frozen=True, kw_only=True, eq=False)
class Episode:
    images: Mapping[str, np.ndarray]
    state: np.ndarray
    actions: np.ndarray
    prompt: str
    embodiment: str
    control_mode: str = "joint"
    fps: float = 50.0
    subtasks: Sequence[str] | None = None
    where: str = "<memory>"

    @property
    def length(self) -> int:
        return int(self.actions.shape[0])

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], where: str = "<memory>") -> Episode:
        """From the scripted-expert generator's numpy dicts (``images``, ``state``, ``actions``, ``prompt``,
        ``subtasks`` or ``subtask``, ``embodiment``, optional ``control_mode`` / ``fps``)."""
        missing = [k for k in ("images", "state", "actions", "prompt", "embodiment") if k not in d]
        if missing:
            raise DataError(where, f"episode dict lacks {missing}; has {sorted(d)}")
        subtasks = d.get("subtasks", d.get("subtask"))
        return cls(
            images={k: np.asarray(v) for k, v in d["images"].items()},
            state=np.asarray(d["state"], np.float32),
            actions=np.asarray(d["actions"], np.float32),
            prompt=str(d["prompt"]),
            embodiment=str(d["embodiment"]),
            control_mode=str(d.get("control_mode", "joint")),
            fps=float(d.get("fps", 50.0)),
            subtasks=None if subtasks is None else [str(s) for s in subtasks],
            where=where,
        )


def validate(
    ep: Episode,
    *,
    cameras: Sequence[str] | None = None,
    state_dim: int | None = None,
    action_dim: int | None = None,
) -> Episode:
    """Raise ``DataError`` (naming ``ep.where``) unless the episode is fit for training."""
    w = ep.where
    if ep.actions.ndim != 2 or ep.state.ndim != 2:
        raise DataError(w, f"state / actions must be [T, dim], got {ep.state.shape} / {ep.actions.shape}")
    t = ep.length
    if t == 0:
        raise DataError(w, "empty episode (0 steps)")
    if ep.state.shape[0] != t:
        raise DataError(w, f"state has {ep.state.shape[0]} steps, actions {t}")
    for name, arr in (("state", ep.state), ("actions", ep.actions)):
        bad = ~np.isfinite(arr)
        if bad.any():
            step, dim = np.argwhere(bad)[0]
            raise DataError(
                w, f"{name} has {int(bad.sum())} non-finite values (first at step {step}, dim {dim})"
            )
    if state_dim is not None and ep.state.shape[1] != state_dim:
        raise DataError(w, f"state dim: expected {state_dim} for {ep.embodiment!r}, got {ep.state.shape[1]}")
    if action_dim is not None and ep.actions.shape[1] != action_dim:
        raise DataError(
            w, f"action dim: expected {action_dim} for {ep.embodiment!r}, got {ep.actions.shape[1]}"
        )
    for cam in cameras or ():
        if cam not in ep.images:
            raise DataError(w, f"missing camera {cam!r}; has {sorted(ep.images)}")
    for cam, img in ep.images.items():
        if img.ndim != 4 or img.shape[0] != t or img.shape[-1] != 3:
            raise DataError(w, f"camera {cam!r}: expected [{t}, H, W, 3] images, got {img.shape}")
        if img.dtype != np.uint8:
            raise DataError(w, f"camera {cam!r}: expected uint8 images, got {img.dtype}")
    if ep.subtasks is not None and len(ep.subtasks) != t:
        raise DataError(w, f"subtasks: expected {t} labels (one per step), got {len(ep.subtasks)}")
    return ep


# -- our on-disk format -----------------------------------------------------------------------------


def write_episodes(root: str | os.PathLike, episodes: Iterable[Episode]) -> Path:
    """Write episodes (all of one embodiment / control mode / rate) in our format."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    eps = list(episodes)
    if not eps:
        raise DataError(str(root), "write_episodes: no episodes to write")
    first = eps[0]
    rows = []
    for i, ep in enumerate(eps):
        validate(
            ep,
            cameras=sorted(first.images),
            state_dim=first.state.shape[1],
            action_dim=first.actions.shape[1],
        )
        arrays = {"state": ep.state, "actions": ep.actions}
        arrays.update({f"images/{k}": v for k, v in ep.images.items()})
        if ep.subtasks is not None:
            arrays["subtasks"] = np.asarray(ep.subtasks, dtype=str)
        name = f"episode_{i:06d}.npz"
        np.savez(root / name, **arrays)
        rows.append({"file": name, "length": ep.length, "prompt": ep.prompt})
    meta = {
        "format": FORMAT,
        "version": 1,
        "embodiment": first.embodiment,
        "control_mode": first.control_mode,
        "fps": first.fps,
        "cameras": sorted(first.images),
        "state_dim": int(first.state.shape[1]),
        "action_dim": int(first.actions.shape[1]),
        "episodes": rows,
    }
    (root / "meta.json").write_text(json.dumps(meta, indent=1))
    return root


class EpisodeDir:
    """Reads our format lazily: ``len(d)`` episodes, ``d[i]`` loads and validates one."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        path = self.root / "meta.json"
        if not path.exists():
            raise DataError(str(self.root), "no meta.json: not a pi05 episode directory")
        self.meta = json.loads(path.read_text())
        if self.meta.get("format") != FORMAT:
            raise DataError(str(path), f"format: expected {FORMAT!r}, got {self.meta.get('format')!r}")
        if not self.meta["episodes"]:
            raise DataError(str(self.root), "empty dataset (no episodes)")
        self.cameras = tuple(self.meta["cameras"])
        self.lengths = np.asarray([r["length"] for r in self.meta["episodes"]], np.int64)

    def __len__(self) -> int:
        return len(self.meta["episodes"])

    def __getitem__(self, i: int) -> Episode:
        row = self.meta["episodes"][i]
        where = f"{self.root / row['file']}"
        with np.load(self.root / row["file"]) as z:
            images = {k.split("/", 1)[1]: z[k] for k in z.files if k.startswith("images/")}
            ep = Episode(
                images=images,
                state=z["state"].astype(np.float32),
                actions=z["actions"].astype(np.float32),
                prompt=row["prompt"],
                embodiment=self.meta["embodiment"],
                control_mode=self.meta["control_mode"],
                fps=float(self.meta["fps"]),
                subtasks=[str(s) for s in z["subtasks"]] if "subtasks" in z.files else None,
                where=where,
            )
        return validate(
            ep, cameras=self.cameras, state_dim=self.meta["state_dim"], action_dim=self.meta["action_dim"]
        )


class EpisodeCache:
    """Loaded episodes kept in memory up to ``max_bytes`` (arrays' sizes), shared by `CachedEpisodes`.

    Reading an episode file costs ~3 ms (`EpisodeDir`: open, read, validate). A training mixture draws
    each example from a random episode, so with more episodes than a per-source cache holds nearly every
    example paid that (the `small` main job: 3 072 robot episode files, a 64-episode cache per source). Robot
    data at 32 px is small (the whole `small` dataset is about 1 GB), so one cache for all the sources of a
    run keeps all of it; past ``max_bytes`` new episodes are read, not kept. Thread-safe.
    """

    def __init__(self, max_bytes: int = 8 << 30):
        if max_bytes < 0:
            raise ValueError(f"EpisodeCache.max_bytes: expected >= 0, got {max_bytes}")
        self.max_bytes, self.bytes = max_bytes, 0
        self._items: dict[tuple[Any, int], Episode] = {}
        self._owners: dict[Any, Any] = {}  # key -> episodes: an id key is never reused while we live
        self._lock = threading.Lock()
        self.hits = self.misses = 0
        self._absorbed = {"episodes": 0, "bytes": 0}  # held by worker processes (`absorb`)

    def key(self, episodes: Any) -> Any:
        """The cache key of a sequence of episodes: its folder (`EpisodeDir.root`), else its identity."""
        root = getattr(episodes, "root", None)
        k = ("dir", str(Path(root).resolve())) if root is not None else ("id", id(episodes))
        with self._lock:
            self._owners.setdefault(k, episodes)
        return k

    def get(self, owner: Any, i: int, load: Any) -> Episode:
        ep = self._items.get((owner, i))
        if ep is not None:
            self.hits += 1
            return ep
        self.misses += 1
        ep = load(i)
        size = sum(a.nbytes for a in ep.images.values()) + ep.state.nbytes + ep.actions.nbytes
        with self._lock:
            if (owner, i) not in self._items and self.bytes + size <= self.max_bytes:
                self._items[(owner, i)] = ep
                self.bytes += size
        return ep

    def stats(self) -> dict[str, int]:
        """With a loader's worker processes, totals over them all (each worker holds its own copy)."""
        return {
            "hits": self.hits,
            "misses": self.misses,
            "episodes": len(self._items) + self._absorbed["episodes"],
            "bytes": self.bytes + self._absorbed["bytes"],
        }

    def counters(self) -> dict[str, int]:  # `pi05.data.mixture.Counted`
        return {"hits": self.hits, "misses": self.misses, "episodes": len(self._items), "bytes": self.bytes}

    def absorb(self, delta) -> None:
        with self._lock:
            self.hits += delta.get("hits", 0)
            self.misses += delta.get("misses", 0)
            for k in ("episodes", "bytes"):
                self._absorbed[k] += delta.get(k, 0)


class CachedEpisodes:
    """A sequence of episodes (an `EpisodeDir`, a list, a LeRobot reader) read through an `EpisodeCache`.

    The robot and the HL source of one folder, and the sources of every stage, share the loaded episodes
    (the key is the folder) instead of each reading and holding its own copy.
    """

    def __init__(self, episodes: Any, cache: EpisodeCache):
        self.episodes, self.cache = episodes, cache
        self.lengths = getattr(episodes, "lengths", None)
        # one folder, one key: the sources of later stages (new objects) find what earlier ones loaded
        self._key = cache.key(episodes)

    def __len__(self) -> int:
        return len(self.episodes)

    def __getitem__(self, i: int) -> Episode:
        n = len(self.episodes)
        if not -n <= i < n:
            raise IndexError(f"CachedEpisodes: index {i} out of range for {n} episodes")
        return self.cache.get(self._key, int(i) % n, self.episodes.__getitem__)


def chunk_actions(actions: np.ndarray, t: int, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """``actions[t : t + horizon]``, repeating the last action past the end; and the mask of real steps."""
    idx = np.arange(t, t + horizon)
    real = idx < actions.shape[0]
    return actions[np.minimum(idx, actions.shape[0] - 1)], real


def frame(ep: Episode, t: int, horizon: int) -> dict[str, Any]:
    """One training example from step ``t``: images and state at ``t``, the action chunk from ``t``."""
    chunk, real = chunk_actions(ep.actions, t, horizon)
    return {
        "images": {k: v[t] for k, v in ep.images.items()},
        "state": ep.state[t],
        "actions": chunk,
        "action_is_real": real,
        "prompt": ep.prompt,
        "subtask": None if ep.subtasks is None else ep.subtasks[t],
        "embodiment": ep.embodiment,
        "control_mode": ep.control_mode,
        "where": f"{ep.where}#t={t}",
    }
