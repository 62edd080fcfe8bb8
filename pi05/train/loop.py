"""The training loop: resume, step, log (tqdm + JSONL), checkpoint, plot.

``fit(trainer, loader, config)`` runs ``trainer.step`` from the last checkpoint in
``config.out_dir/checkpoints`` (or from scratch) to ``config.steps``. The loader is anything with
``iterate(start_step)`` yielding ``(step, batch)`` deterministically from the step number, plus
``state()`` / ``load_state(dict)`` for the part of its state that is not a function of the step
(for the mixture: how many examples it drew per source). Because batches and keys are functions of
the step, a resumed run reproduces the uninterrupted run's losses bit for bit.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import jax
import numpy as np

from pi05.train.checkpoint import Checkpointer
from pi05.train.metrics import JsonlWriter, plot_curves, read_jsonl
from pi05.train.step import Trainer, TrainState


@runtime_checkable
class Loader(Protocol):
    def iterate(self, start_step: int) -> Iterator[tuple[int, Any]]: ...
    def state(self) -> dict[str, Any]: ...
    def load_state(self, state: dict[str, Any]) -> None: ...


@dataclasses.dataclass(frozen=True, kw_only=True)
class LoopConfig:
    out_dir: str
    steps: int
    log_every: int = 10
    save_every: int = 500
    keep: int = 3
    resume: bool = True
    progress: bool = True
    async_save: bool = True
    plot: bool = True

    def __post_init__(self):
        for name in ("steps", "log_every", "save_every", "keep"):
            if getattr(self, name) < 1:
                raise ValueError(f"LoopConfig.{name}: expected >= 1, got {getattr(self, name)}")


@dataclasses.dataclass(kw_only=True)
class FitResult:
    state: TrainState
    history: list[dict[str, Any]]
    resumed_from: int | None
    out_dir: Path


def _host(metrics: dict[str, jax.Array]) -> dict[str, float]:
    return {k: float(np.asarray(v)) for k, v in jax.device_get(metrics).items()}


def fit(
    trainer: Trainer,
    loader: Loader,
    config: LoopConfig,
    *,
    meta: dict[str, Any] | None = None,
    assets: dict[str, bytes] | None = None,
    on_step: Callable[[int, dict[str, float]], None] | None = None,
) -> FitResult:
    """Train to ``config.steps``; ``meta`` / ``assets`` (config, norm stats, tokenizers) go into every
    checkpoint. ``on_step(step, metrics)`` is called on logged steps (tests use it to stop a run)."""
    out = Path(config.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    writer = JsonlWriter(out / "metrics.jsonl")
    ckpt = Checkpointer(out / "checkpoints", keep=config.keep, async_save=config.async_save)
    resumed_from = ckpt.latest_step() if config.resume else None
    if resumed_from is not None:
        state, saved_meta, _ = ckpt.restore(trainer.abstract_state(), resumed_from)
        loader.load_state(saved_meta.get("loader", {}))
        writer.truncate_from(resumed_from)
    else:
        state = trainer.init()
        writer.truncate_from(0)
    start = int(jax.device_get(state.step))
    if start >= config.steps:
        ckpt.close()
        hist = read_jsonl(writer.path) if writer.path.exists() else []
        return FitResult(state=state, history=hist, resumed_from=resumed_from, out_dir=out)

    bar = None
    if config.progress and jax.process_index() == 0:
        from tqdm.auto import tqdm

        bar = tqdm(total=config.steps, initial=start, desc="train", dynamic_ncols=True)

    def save(step: int) -> None:
        ckpt.save(step, state, meta={**(meta or {}), "loader": loader.state(), "step": step}, assets=assets)

    t0, n0, examples = time.perf_counter(), start, 0
    waited = 0.0  # seconds spent waiting for the loader: an input-bound run shows it near wall_s
    batches = loader.iterate(start)
    try:
        while True:
            tw = time.perf_counter()
            got = next(batches, None)
            waited += time.perf_counter() - tw
            if got is None:
                break
            step, batch = got
            if step >= config.steps:
                break
            examples += int(jax.tree.leaves(batch)[0].shape[0])
            state, metrics = trainer.step(state, batch)
            done = step + 1
            if done % config.log_every == 0 or done == config.steps:
                rec = _host(metrics)
                if not math.isfinite(rec["loss"]):
                    raise FloatingPointError(f"step {step}: loss is {rec['loss']}; stopping (metrics {rec})")
                dt = time.perf_counter() - t0
                rec.update(step=step, examples_per_s=examples / max(dt, 1e-9), wall_s=dt)
                rec.update(data_wait_s=waited, data_wait_frac=waited / max(dt, 1e-9))
                rec.update({f"drawn/{k}": v for k, v in loader.state().get("drawn_fraction", {}).items()})
                if jax.process_index() == 0:
                    writer.write(rec)
                if bar is not None:
                    bar.update(done - n0)
                    n0 = done
                    bar.set_postfix(
                        loss=f"{rec['loss']:.4f}",
                        ex_s=f"{rec['examples_per_s']:.1f}",
                        data=f"{rec['data_wait_frac']:.0%}",
                    )
                if on_step is not None:
                    on_step(step, rec)
            if done % config.save_every == 0 or done == config.steps:
                save(done)
            if done >= config.steps:
                break  # without pulling (and counting) one batch too many
    finally:
        close = getattr(batches, "close", None)
        if close is not None:
            close()  # stop the loader's prefetch threads now, not at garbage collection
        if bar is not None:
            bar.close()
        ckpt.wait()
        ckpt.close()
    history = read_jsonl(writer.path)
    if config.plot and jax.process_index() == 0 and history:
        plot_curves(history, out / "loss.png", keys=[k for k in ("loss", "ce", "flow") if k in history[-1]])
    return FitResult(state=state, history=history, resumed_from=resumed_from, out_dir=out)
