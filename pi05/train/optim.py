"""Optimizer: AdamW (b1 0.9, b2 0.95), global-norm clipping at 1.0, warmup + cosine decay.

Defaults follow openpi's π0.5 fine-tuning configuration (peak 2.5e-5, 1k warmup steps, cosine to
2.5e-6 over 30k steps). Weight decay is applied to trainable arrays with at least ``decay_min_ndim``
dimensions: matrices and stacked matrices, not norm scales or biases (the usual AdamW practice; the
paper does not say).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import optax

PyTree = Any


@dataclasses.dataclass(frozen=True, kw_only=True)
class OptimConfig:
    peak_lr: float = 2.5e-5
    end_lr: float = 2.5e-6
    warmup_steps: int = 1_000
    decay_steps: int = 30_000
    b1: float = 0.9
    b2: float = 0.95
    eps: float = 1e-8
    weight_decay: float = 1e-10
    decay_min_ndim: int = 2
    clip_norm: float = 1.0
    ema_decay: float | None = 0.99
    mu_dtype: str | None = None  # e.g. "bfloat16": Adam's first moment in half precision (saves 2 B/param)
    # Adam's second moment stored in this dtype (computed in float32 each step, then rounded): "bfloat16"
    # saves 2 B/param. With b2 = 0.95 each step moves nu by 5 %, well above bf16's 0.4 % resolution.
    nu_dtype: str | None = None

    def __post_init__(self):
        if self.peak_lr <= 0:
            raise ValueError(f"OptimConfig.peak_lr: expected > 0, got {self.peak_lr}")
        if self.warmup_steps < 0:
            raise ValueError(f"OptimConfig.warmup_steps: expected >= 0, got {self.warmup_steps}")
        if self.decay_steps <= self.warmup_steps:
            raise ValueError(
                f"OptimConfig.decay_steps: expected > warmup_steps ({self.warmup_steps}), "
                f"got {self.decay_steps}"
            )
        if not 0 <= self.b1 < 1 or not 0 <= self.b2 < 1:
            raise ValueError(f"OptimConfig.b1/b2: expected in [0, 1), got {self.b1}, {self.b2}")
        if self.clip_norm <= 0:
            raise ValueError(f"OptimConfig.clip_norm: expected > 0, got {self.clip_norm}")
        for f in ("mu_dtype", "nu_dtype"):
            v = getattr(self, f)
            if v not in (None, "float32", "bfloat16", "float16"):
                raise ValueError(
                    f"OptimConfig.{f}: expected None, 'float32', 'bfloat16' or 'float16', got {v!r}"
                )
        if self.ema_decay is not None and not 0 < self.ema_decay < 1:
            raise ValueError(f"OptimConfig.ema_decay: expected in (0, 1) or None, got {self.ema_decay}")


def schedule(config: OptimConfig) -> optax.Schedule:
    """Linear warmup from ``peak / (warmup + 1)`` to ``peak``, then cosine to ``end_lr``."""
    return optax.warmup_cosine_decay_schedule(
        init_value=config.peak_lr / (config.warmup_steps + 1),
        peak_value=config.peak_lr,
        warmup_steps=config.warmup_steps,
        decay_steps=config.decay_steps,
        end_value=config.end_lr,
    )


def decay_mask(params: PyTree, min_ndim: int) -> PyTree:
    return jax.tree.map(lambda x: x.ndim >= min_ndim, params)


def _stored_nu(inner: optax.GradientTransformation, dtype: str) -> optax.GradientTransformation:
    """``scale_by_adam`` whose second moment is kept in ``dtype`` between steps (float32 maths inside)."""
    dt = jnp.dtype(dtype)

    def cast(state):
        return state._replace(nu=jax.tree.map(lambda x: x.astype(dt), state.nu))

    def init(params):
        return cast(inner.init(params))

    def update(updates, state, params=None):
        up = jax.tree.map(lambda x: x.astype(jnp.float32), state.nu)
        updates, new = inner.update(updates, state._replace(nu=up), params)
        return updates, cast(new)

    return optax.GradientTransformation(init, update)


def optimizer(config: OptimConfig) -> optax.GradientTransformation:
    """The gradient transformation; ``params`` passed to ``init`` are the trainable arrays only."""
    if config.nu_dtype is not None:
        # optax.adamw spelt out (same chain, same state layout inside) with the second moment's dtype.
        adam = optax.scale_by_adam(b1=config.b1, b2=config.b2, eps=config.eps, mu_dtype=config.mu_dtype)
        return optax.chain(
            optax.clip_by_global_norm(config.clip_norm),
            optax.chain(
                _stored_nu(adam, config.nu_dtype),
                optax.add_decayed_weights(
                    config.weight_decay, mask=lambda p: decay_mask(p, config.decay_min_ndim)
                ),
                optax.scale_by_learning_rate(schedule(config)),
            ),
        )
    return optax.chain(
        optax.clip_by_global_norm(config.clip_norm),
        optax.adamw(
            schedule(config),
            b1=config.b1,
            b2=config.b2,
            eps=config.eps,
            weight_decay=config.weight_decay,
            mu_dtype=config.mu_dtype,
            mask=lambda p: decay_mask(p, config.decay_min_ndim),
        ),
    )
