"""Path names for pytree leaves and the freeze filters built on them.

A leaf's path is a dotted string such as ``llm.layers.attn.q.w`` (attribute names, dict keys and
sequence indices joined by dots). Freeze rules are regular expressions matched against that string
with ``re.search``, so a stage recipe can say ``freeze=("img\\.",)`` without touching model code.
The trainable mask is a pytree of bools with the model's structure (Equinox filter spec), fed to
``eqx.partition``.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Sequence
from typing import Any

import equinox as eqx
import jax

PyTree = Any


def key_name(k: Any) -> str:
    if isinstance(k, jax.tree_util.GetAttrKey):
        return k.name
    if isinstance(k, jax.tree_util.DictKey):
        return str(k.key)
    if isinstance(k, jax.tree_util.SequenceKey):
        return str(k.idx)
    if isinstance(k, jax.tree_util.FlattenedIndexKey):
        return str(k.key)
    return str(k)


def path_str(path: Sequence[Any]) -> str:
    """The dotted name of a leaf from its ``tree_flatten_with_path`` key path."""
    return ".".join(key_name(k) for k in path)


def leaf_paths(tree: PyTree) -> list[str]:
    """Dotted names of every array leaf, in flatten order."""
    return [path_str(p) for p, x in jax.tree_util.tree_flatten_with_path(tree)[0] if eqx.is_array(x)]


def path_mask(tree: PyTree, predicate: Callable[[str, Any], bool]) -> PyTree:
    """A bool pytree: ``predicate(path, leaf)`` for array leaves, False for everything else."""

    def f(path, x):
        return bool(eqx.is_array(x) and predicate(path_str(path), x))

    return jax.tree_util.tree_map_with_path(f, tree)


def compile_patterns(field: str, patterns: Sequence[str]) -> list[re.Pattern[str]]:
    out = []
    for p in patterns:
        try:
            out.append(re.compile(p))
        except re.error as e:
            raise ValueError(f"{field}: invalid regular expression {p!r}: {e}") from e
    return out


def trainable_mask(
    tree: PyTree,
    *,
    freeze: Sequence[str] = (),
    train_only: Sequence[str] | None = None,
    floating_only: bool = True,
) -> PyTree:
    """Which array leaves the optimizer updates.

    Args:
        tree: the model (or any pytree).
        freeze: regexes; a leaf whose path matches any of them is frozen.
        train_only: if given, only leaves matching one of these regexes are trainable (then ``freeze``
            still removes some of them).
        floating_only: integer / bool arrays (buffers, indices) are never trainable.
    """
    frozen = compile_patterns("freeze", freeze)
    only = None if train_only is None else compile_patterns("train_only", train_only)

    def pred(path: str, x: Any) -> bool:
        if floating_only and not jax.numpy.issubdtype(x.dtype, jax.numpy.inexact):
            return False
        if only is not None and not any(p.search(path) for p in only):
            return False
        return not any(p.search(path) for p in frozen)

    return path_mask(tree, pred)


def count_params(tree: PyTree, mask: PyTree | None = None) -> int:
    """Number of scalars in the (masked) array leaves."""
    if mask is not None:
        tree = eqx.filter(tree, mask)
    return int(sum(x.size for x in jax.tree.leaves(eqx.filter(tree, eqx.is_array))))


def check_patterns_match(tree: PyTree, field: str, patterns: Sequence[str]) -> None:
    """Raise if a pattern matches no leaf: a misspelt freeze rule must not silently train everything."""
    paths = leaf_paths(tree)
    for p, rx in zip(patterns, compile_patterns(field, patterns), strict=True):
        if not any(rx.search(s) for s in paths):
            sample = ", ".join(paths[:8])
            raise ValueError(f"{field}: pattern {p!r} matches no parameter; some paths are: {sample}")


def reinit(model, fresh, patterns):
    """Leaves of ``model`` whose path matches a pattern (regex on `path_str`) are taken from ``fresh``
    (same structure): a stage that re-initialises a part, e.g. the action expert for post-training."""
    rx = [re.compile(p) for p in patterns]
    flat_fresh = {path_str(p): x for p, x in jax.tree_util.tree_flatten_with_path(fresh)[0]}

    def pick(path, x):
        name = path_str(path)
        return flat_fresh[name] if any(r.search(name) for r in rx) else x

    return jax.tree_util.tree_map_with_path(pick, model)
