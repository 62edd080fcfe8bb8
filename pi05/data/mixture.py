"""A seeded, resumable mixture of sources and the streaming loader over it.

``Mixture.batch(step)`` is a pure function of ``(seed, step)``: the source of each example is drawn
by weight with ``default_rng([seed, step])``, and each example gets its own generator
``default_rng([seed, step, i])`` for the frame it picks and its random transforms. So batches do not
depend on thread scheduling or on where a run was resumed: the loader's state reduces to the step
plus the running tally of what was drawn (reported in metrics and kept in checkpoints).

``Loader.iterate(start)`` keeps ``prefetch`` batches in flight on a thread pool, or with
``processes=N`` on N forked worker processes, and applies an optional batch transform (the JAX image
augmentation) in the consumer thread. Threads share one interpreter lock: the per-example transforms
(tokenising, FAST encoding, padding) hold it most of the time, so on 2 cores 2 threads are no faster
than 1 (`benchmarks/main_job_loader.py --iterate t1,t2,p2`). Processes scale with the cores; each
keeps its own copy of the mixture (forked, so nothing is pickled but the batches coming back) with its
own caches.
The workers run numpy only, never JAX, which is what makes forking a process that has started JAX
safe. Both give the same batches: ``batch(step)`` depends on ``(seed, step)`` alone.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np

from pi05.data.episodes import DataError
from pi05.data.sources import Source

Example = dict[str, Any]
Transform = Callable[[Example, np.random.Generator], Example]


# Text / provenance fields that raw (untransformed) examples carry: kept as lists, not stacked.
META_KEYS = ("prompt", "subtask", "target", "embodiment", "control_mode")


def collate(examples: Sequence[Example], where: Sequence[str]) -> dict[str, Any]:
    """Stack a list of (nested) dicts of arrays; shape / key mismatches name the offending example."""
    first = examples[0]
    out: dict[str, Any] = {}
    for k in META_KEYS:
        if any(k in e for e in examples):
            out[k] = [e.get(k) for e in examples]
    for k, v in first.items():
        if k in META_KEYS:
            continue
        if isinstance(v, Mapping):
            out[k] = collate([e[k] for e in examples], where)
            continue
        try:
            out[k] = np.stack([np.asarray(e[k]) for e in examples])
        except (KeyError, ValueError) as err:
            for e, w in zip(examples, where, strict=True):
                if k not in e or np.shape(e[k]) != np.shape(v):
                    got = "missing" if k not in e else np.shape(e[k])
                    raise DataError(
                        w, f"field {k!r}: expected shape {np.shape(v)} like the batch, got {got}"
                    ) from err
            raise
    return out


class Mixture:
    """Sources sampled by weight into batches of ``batch_size`` transformed examples."""

    def __init__(
        self,
        sources: Sequence[Source],
        *,
        batch_size: int,
        seed: int = 0,
        transform: Transform | None = None,
        weights: Mapping[str, float] | None = None,
    ):
        if not sources:
            raise DataError("mixture", "no sources")
        names = [s.name for s in sources]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"Mixture.sources: source names must be unique, repeated: {dup}")
        w = {s.name: s.weight for s in sources}
        for name, value in (weights or {}).items():
            if name not in w:
                raise DataError(f"mixture weights[{name!r}]", f"unknown source name; known: {names}")
            w[name] = float(value)
        self.sources = [s for s in sources if w[s.name] > 0]
        if not self.sources:
            raise DataError("mixture", f"every source has weight 0: {w}")
        total = sum(w[s.name] for s in self.sources)
        self.probs = np.asarray([w[s.name] / total for s in self.sources])
        if batch_size < 1:
            raise ValueError(f"Mixture.batch_size: expected >= 1, got {batch_size}")
        self.batch_size, self.seed, self.transform = batch_size, seed, transform

    @property
    def names(self) -> list[str]:
        return [s.name for s in self.sources]

    def weights(self) -> dict[str, float]:
        return dict(zip(self.names, self.probs.tolist(), strict=True))

    def draw(self, step: int) -> np.ndarray:
        """Source index of each example of batch ``step``."""
        rng = np.random.default_rng([self.seed, step])
        return rng.choice(len(self.sources), size=self.batch_size, p=self.probs)

    def example(self, step: int, i: int, source: int) -> Example:
        src = self.sources[source]
        rng = np.random.default_rng([self.seed, step, i])
        ex = src.dataset.sample(rng)
        ex = {**ex, "source": src.name, "kind": str(src.kind)}
        ex.setdefault("where", src.name)
        ex["where"] = f"source {src.name!r} ({src.kind}): {ex['where']}"
        if self.transform is not None:
            try:
                ex = self.transform(ex, rng)
            except DataError:
                raise
            except (ValueError, KeyError, TypeError) as err:
                raise DataError(ex["where"], f"transform failed: {err}") from err
        return ex

    def batch(self, step: int) -> dict[str, Any]:
        drawn = self.draw(step)
        examples = [self.example(step, i, int(s)) for i, s in enumerate(drawn)]
        where = [e.pop("where") for e in examples]
        for e in examples:
            for k in ("source", "kind"):
                e.pop(k, None)
        return collate(examples, where)


@runtime_checkable
class Counted(Protocol):
    """Something the transforms count into (a memo's hits, a cache's bytes, dropped targets): in a
    worker process it counts into the worker's copy, so the loader brings the increments back."""

    def counters(self) -> dict[str, int]: ...  # cumulative counts, all additive

    def absorb(self, delta: Mapping[str, int]) -> None: ...  # add a worker's increments


# A forked worker's copies of the loader's mixture and counted objects, and their last counts.
_WORKER: dict[str, Any] = {}


def _init_worker(mixture: Mixture, counted: Sequence[Counted]) -> None:
    _WORKER.update(mixture=mixture, counted=list(counted), last=[dict(c.counters()) for c in counted])


def _produce_in_worker(step: int) -> tuple[dict[str, Any], np.ndarray, list[dict[str, int]]]:
    mixture = _WORKER["mixture"]
    batch, drawn = mixture.batch(step), mixture.draw(step)
    deltas = []
    for i, c in enumerate(_WORKER["counted"]):
        now, last = c.counters(), _WORKER["last"][i]
        deltas.append({k: v - last.get(k, 0) for k, v in now.items() if v != last.get(k, 0)})
        _WORKER["last"][i] = dict(now)
    return batch, drawn, deltas


def auto_processes(cores: int | None = None) -> int:
    """Worker processes for a machine with ``cores`` usable cores (default: this process's): none
    below 8 cores (the training step needs them; threads do), else half of them, at most 8."""
    if cores is None:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return 0 if cores < 8 else min(8, cores // 2)


class Loader:
    """Streams ``mixture.batch(step)`` for step = start, start + 1, ... with prefetch on ``workers``
    threads, or on ``processes`` forked worker processes when > 0 (module docstring).

    Implements the ``pi05.train.loop.Loader`` protocol. ``batch_transform(batch, step)`` runs on the
    consumer side (JAX augmentation). ``state()`` holds the per-source tally of consumed examples.
    ``counted``: the `Counted` objects the transforms count into; with processes, each batch brings
    back its worker's increments, so their counts are the totals over all workers.
    """

    def __init__(
        self,
        mixture: Mixture,
        *,
        prefetch: int = 4,
        workers: int = 2,
        processes: int = 0,
        counted: Sequence[Counted] = (),
        batch_transform: Callable[[dict[str, Any], int], dict[str, Any]] | None = None,
    ):
        if processes < 0:
            raise ValueError(f"Loader.processes: expected >= 0 (0: threads), got {processes}")
        if processes and "fork" not in multiprocessing.get_all_start_methods():
            raise ValueError(
                f"Loader.processes={processes}: worker processes are forked, and this platform has no "
                "fork start method; use processes=0 (threads)"
            )
        self.mixture, self.prefetch, self.workers = mixture, max(prefetch, 1), max(workers, 1)
        self.processes, self.counted = processes, list(counted)
        # Processes only pay off with a batch per worker in flight.
        self.prefetch = max(self.prefetch, 2 * processes)
        self.batch_transform = batch_transform
        self.counts = dict.fromkeys(mixture.names, 0)

    def state(self) -> dict[str, Any]:
        total = max(sum(self.counts.values()), 1)
        return {
            "counts": dict(self.counts),
            "drawn_fraction": {k: v / total for k, v in self.counts.items()},
            "weights": self.mixture.weights(),
        }

    def load_state(self, state: dict[str, Any]) -> None:
        counts = state.get("counts", {})
        unknown = sorted(set(counts) - set(self.counts))
        if unknown:
            raise DataError(
                "checkpoint loader state", f"unknown source names {unknown}; known {self.mixture.names}"
            )
        self.counts = {k: int(counts.get(k, 0)) for k in self.counts}

    def _produce(self, step: int) -> tuple[dict[str, Any], np.ndarray, list[dict[str, int]]]:
        return self.mixture.batch(step), self.mixture.draw(step), []  # threads count in place

    def _pool(self) -> tuple[cf.Executor, Callable[[int], tuple]]:
        if not self.processes:
            return cf.ThreadPoolExecutor(self.workers, thread_name_prefix="pi05-data"), self._produce
        pool = cf.ProcessPoolExecutor(
            self.processes,
            mp_context=multiprocessing.get_context("fork"),
            initializer=_init_worker,
            initargs=(self.mixture, self.counted),  # inherited by the fork, not pickled
        )
        return pool, _produce_in_worker

    def iterate(self, start_step: int) -> Iterator[tuple[int, dict[str, Any]]]:
        pool, produce = self._pool()
        with pool:
            pending: dict[int, cf.Future] = {}
            step = start_step
            try:
                while True:
                    with warnings.catch_warnings():
                        # The fork happens at the first submit; JAX and Python warn about forking a
                        # threaded process. The workers never touch JAX (module docstring).
                        warnings.filterwarnings("ignore", message=r".*fork\(\).*")
                        for s in range(step, step + self.prefetch):
                            if s not in pending:
                                pending[s] = pool.submit(produce, s)
                    batch, drawn, deltas = pending.pop(step).result()
                    for c, d in zip(self.counted, deltas, strict=False):
                        if d:
                            c.absorb(d)
                    if self.batch_transform is not None:
                        batch = self.batch_transform(batch, step)
                    for idx in drawn:
                        self.counts[self.mixture.names[int(idx)]] += 1
                    yield step, batch
                    step += 1
            finally:
                for f in pending.values():
                    f.cancel()
