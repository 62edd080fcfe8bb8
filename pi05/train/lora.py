"""LoRA as a tree transform over weight arrays: no model-side support needed.

``add_lora(model, rules, key=...)`` wraps a model in ``LoRA``: the base weights stay as they are and
each weight whose dotted path matches a rule gets a pair of factors ``a [..., in, r]`` (random) and
``b [..., r, out]`` (zeros, so the wrapped model starts equal to the base). ``materialize`` returns
the base model with every matched weight replaced by ``W + (alpha / r) · a @ b`` (for inference and
export). The train step instead calls ``lazy``: every matched weight becomes a ``LoRAWeight`` that the
model reads like the array it replaces (``.astype``, ``.shape``) and that merges only when read. A
stacked weight is read inside the layer scan, one layer at a time, so neither the merged stack nor
its cotangent (each the size of the frozen base: 4 GB for Gemma 2B's blocks in bfloat16) is ever
held whole; the gradient reaches the factors and the frozen ``W`` stays untouched. Leading axes
(stacked / scanned layers, heads) are batch axes of the product; the two axes that form the matrix
are given per rule (default the last two; stored negative, so slicing a leading axis keeps them).

Rank and alpha are per rule, so each token stream (``llm`` vs ``expert``) gets its own.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr

from pi05.train.filters import path_str

PyTree = Any


@dataclasses.dataclass(frozen=True, kw_only=True)
class LoRARule:
    """Add rank-``rank`` factors to the weights whose path matches ``pattern`` (``re.search``)."""

    pattern: str
    rank: int
    alpha: float
    axes: tuple[int, int] = (-2, -1)
    min_ndim: int = 2

    def __post_init__(self):
        if self.rank < 1:
            raise ValueError(f"LoRARule.rank: expected >= 1, got {self.rank}")
        if self.alpha <= 0:
            raise ValueError(f"LoRARule.alpha: expected > 0, got {self.alpha}")
        re.compile(self.pattern)

    @property
    def scale(self) -> float:
        return self.alpha / self.rank


class LoRA(eqx.Module):
    """A model plus low-rank factors for some of its weights."""

    base: PyTree
    a: tuple[jax.Array, ...]
    b: tuple[jax.Array, ...]
    paths: tuple[str, ...] = eqx.field(static=True)
    scales: tuple[float, ...] = eqx.field(static=True)
    axes: tuple[tuple[int, int], ...] = eqx.field(static=True)

    def lazy(self) -> PyTree:
        """The base model with each wrapped weight replaced by its ``LoRAWeight`` (merged when read)."""
        index = {p: i for i, p in enumerate(self.paths)}

        def f(path, w):
            i = index.get(path_str(path))
            if i is None:
                return w
            return LoRAWeight(w, self.a[i], self.b[i], self.scales[i], _negative(self.axes[i], w.ndim))

        return jax.tree_util.tree_map_with_path(f, self.base)

    def merged(self) -> PyTree:
        index = {p: i for i, p in enumerate(self.paths)}

        def f(path, w):
            i = index.get(path_str(path))
            if i is None:
                return w
            ax_in, ax_out = self.axes[i]
            wm = jnp.moveaxis(w, (ax_in, ax_out), (-2, -1))
            delta = jnp.matmul(self.a[i], self.b[i]).astype(w.dtype) * jnp.asarray(self.scales[i], w.dtype)
            return jnp.moveaxis(wm + delta, (-2, -1), (ax_in, ax_out))

        return jax.tree_util.tree_map_with_path(f, self.base)

    def frozen_patterns(self) -> tuple[str, ...]:
        """Regexes (over the wrapper's paths) that freeze exactly the wrapped base weights."""
        return tuple("^base\\." + re.escape(p) + "$" for p in self.paths)


def _negative(axes: tuple[int, int], ndim: int) -> tuple[int, int]:
    return (axes[0] - ndim if axes[0] >= 0 else axes[0], axes[1] - ndim if axes[1] >= 0 else axes[1])


class LoRAWeight(eqx.Module):
    """A frozen weight and its factors, standing in for the weight: ``astype`` returns the merged array.

    Model code reads weights as ``w.astype(activation_dtype)`` (see ``pi05.nn.layers``), so this is the
    one point where the merge happens: inside whatever scan / remat region reads the weight.
    """

    w: jax.Array
    a: jax.Array
    b: jax.Array
    scale: float = eqx.field(static=True)
    axes: tuple[int, int] = eqx.field(static=True)

    @property
    def shape(self) -> tuple[int, ...]:
        return self.w.shape

    @property
    def ndim(self) -> int:
        return self.w.ndim

    @property
    def dtype(self):
        return self.w.dtype

    def astype(self, dtype) -> jax.Array:
        # The product accumulates in float32 and is rounded once, to the compute dtype.
        delta = jnp.matmul(self.a, self.b, preferred_element_type=jnp.float32)
        delta = jnp.moveaxis(delta * jnp.float32(self.scale), (-2, -1), self.axes)
        return (self.w.astype(jnp.float32) + delta).astype(dtype)

    def __jax_array__(self) -> jax.Array:
        # Any other use as an array (``x @ w``, ``jnp.einsum``) sees the merged weight in its own dtype.
        return self.astype(self.w.dtype)


def add_lora(model: PyTree, rules: Sequence[LoRARule], *, key: jax.Array) -> LoRA:
    """Wrap ``model``; the first rule that matches a weight's path decides its rank and alpha."""
    compiled = [(r, re.compile(r.pattern)) for r in rules]
    flat = jax.tree_util.tree_flatten_with_path(model)[0]
    picked: list[tuple[str, jax.Array, LoRARule]] = []
    for path, x in flat:
        if not (eqx.is_array(x) and jnp.issubdtype(x.dtype, jnp.floating)):
            continue
        name = path_str(path)
        for rule, rx in compiled:
            if x.ndim >= rule.min_ndim and rx.search(name):
                picked.append((name, x, rule))
                break
    for rule, rx in compiled:
        if not any(rx.search(n) for n, _, r in picked if r is rule):
            raise ValueError(
                f"LoRARule.pattern: {rule.pattern!r} matches no floating weight of ndim >= {rule.min_ndim}"
            )
    keys = jr.split(key, max(len(picked), 1))
    a, b = [], []
    for k, (_, w, rule) in zip(keys, picked, strict=False):
        wm = jnp.moveaxis(w, rule.axes, (-2, -1))
        *lead, d_in, d_out = wm.shape
        # Adapters train in float32 even over a half-precision (frozen) base.
        a.append(jr.normal(k, (*lead, d_in, rule.rank), jnp.float32) / math.sqrt(d_in))
        b.append(jnp.zeros((*lead, rule.rank, d_out), jnp.float32))
    return LoRA(
        base=model,
        a=tuple(a),
        b=tuple(b),
        paths=tuple(n for n, _, _ in picked),
        scales=tuple(r.scale for _, _, r in picked),
        axes=tuple(r.axes for _, _, r in picked),
    )


def materialize(model: PyTree) -> PyTree:
    """The model with LoRA merged into plain arrays where present (inference, export), else itself."""
    return model.merged() if isinstance(model, LoRA) else model


def lazy(model: PyTree) -> PyTree:
    """The model the train step's loss sees: ``LoRAWeight`` leaves (merged when read) where LoRA is."""
    return model.lazy() if isinstance(model, LoRA) else model
