"""Small helpers shared across the package."""

from __future__ import annotations

import dataclasses
import difflib
from collections.abc import Mapping


def lookup[V](table: Mapping[str, V], name: str, what: str) -> V:
    """`table[name]`, or a KeyError that names the nearest known names."""
    try:
        return table[name]
    except KeyError:
        near = difflib.get_close_matches(name, list(table), n=3, cutoff=0.4)
        hint = f"; did you mean {', '.join(repr(n) for n in near)}?" if near else ""
        raise KeyError(f"unknown {what} {name!r}{hint} Known: {', '.join(sorted(table))}") from None


def assemble[T](cls: type[T], **fields) -> T:
    """An instance of the (frozen dataclass / Equinox module) `cls` with exactly these field values,
    without running its `__init__` (which, for the model's modules, draws random weights)."""
    names = {f.name for f in dataclasses.fields(cls)}  # pyright: ignore[reportArgumentType]
    if set(fields) != names:
        raise TypeError(f"assemble({cls.__name__}): expected fields {sorted(names)}, got {sorted(fields)}")
    out = object.__new__(cls)
    for name, value in fields.items():
        object.__setattr__(out, name, value)
    return out
