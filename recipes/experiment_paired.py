"""Paired comparisons of two variants evaluated on the same unseen scenes.

Every variant of a `pi05 run` is evaluated on the same scenes (one seed per run, episode ``i`` of a
task is the same scene for every variant), so the difference of two variants' task progress can be
taken scene by scene. Its spread is then that of the per-scene differences, not the sum of both
variants' spreads: two policies that each score 0.30 ± 0.10 but agree on most scenes can still be told
apart. `paired_difference` gives, per task and for the mean over tasks, the mean difference with a
percentile-bootstrap 95 % CI over the scenes and the scenes each variant wins; `verdict` reads it:
``"ahead"`` (the CI above 0), ``"behind"`` (below 0) or ``"tie"``.

The report's "Paired comparisons" section compares π0.5 with every other variant but random this way
(README "main job": π0.5 ≥ π0 on the `small` preset).
"""

from __future__ import annotations

from typing import Any

import numpy as np


def _per_episode(results: dict[str, dict], task: str, name: str) -> np.ndarray:
    if task not in results:
        raise ValueError(f"paired_difference: variant {name!r} has no results for task {task!r}")
    per = results[task].get("progress_per_episode")
    if per is None:
        raise ValueError(
            f"paired_difference: {name!r} {task!r} has no 'progress_per_episode' (an eval JSON written "
            "by `recipes.experiment_eval.summarise`); got keys " + str(sorted(results[task]))
        )
    x = np.asarray(per, dtype=np.float64)
    if x.ndim != 1 or x.size == 0 or not np.all(np.isfinite(x)):
        raise ValueError(
            f"paired_difference: {name!r} {task!r} progress_per_episode must be a non-empty list of "
            f"finite numbers, got shape {x.shape}"
        )
    return x


def paired_difference(
    a: dict[str, dict],
    b: dict[str, dict],
    *,
    tasks: list[str] | None = None,
    n_boot: int = 10_000,
    seed: int = 0,
    names: tuple[str, str] = ("a", "b"),
) -> dict[str, Any]:
    """Scene-by-scene difference ``a - b`` of task progress, per task and averaged over tasks.

    ``a`` and ``b`` map task -> an evaluation summary with ``progress_per_episode`` (the same scenes in
    the same order). ``tasks`` defaults to the tasks both have. The mean over tasks is bootstrapped by
    resampling each task's scenes independently (tasks may have different episode counts)."""
    if n_boot < 100:
        raise ValueError(f"paired_difference: n_boot must be >= 100, got {n_boot}")
    tasks = sorted(set(a) & set(b)) if tasks is None else list(tasks)
    if not tasks:
        raise ValueError(
            f"paired_difference: {names[0]!r} and {names[1]!r} share no task "
            f"({sorted(a)} against {sorted(b)})"
        )
    rng = np.random.default_rng(seed)
    out: dict[str, Any] = {"tasks": {}}
    boots = []
    for t in tasks:
        x, y = _per_episode(a, t, names[0]), _per_episode(b, t, names[1])
        if x.shape != y.shape:
            raise ValueError(
                f"paired_difference: task {t!r}: {names[0]!r} has {x.size} episodes, {names[1]!r} "
                f"{y.size}; a paired comparison needs the same scenes"
            )
        d = x - y
        idx = rng.integers(0, d.size, size=(n_boot, d.size))
        boot = d[idx].mean(axis=1)
        boots.append(boot)
        lo, hi = np.percentile(boot, [2.5, 97.5])
        out["tasks"][t] = {
            "diff": float(d.mean()),
            "ci95": [float(lo), float(hi)],
            "wins": int((d > 0).sum()),
            "losses": int((d < 0).sum()),
            "n": int(d.size),
        }
    mean_boot = np.mean(boots, axis=0)
    lo, hi = np.percentile(mean_boot, [2.5, 97.5])
    out["mean"] = {
        "diff": float(np.mean([out["tasks"][t]["diff"] for t in tasks])),
        "ci95": [float(lo), float(hi)],
    }
    out["verdict"] = verdict(out["mean"]["ci95"])
    return out


def verdict(ci95: list[float]) -> str:
    """``"ahead"`` when the whole CI is above 0, ``"behind"`` when below, else ``"tie"``."""
    lo, hi = ci95
    return "ahead" if lo > 0 else "behind" if hi < 0 else "tie"


def _fmt(s: dict, digits: int = 2) -> str:
    return f"{s['diff']:+.{digits}f} [{s['ci95'][0]:+.{digits}f}, {s['ci95'][1]:+.{digits}f}]"


def paired_lines(results: dict[str, dict[str, dict]], tasks: list[str], main: str = "pi05") -> tuple:
    """The report's section: ``main`` against every other variant but random, and the comparisons as
    a dict (variant -> `paired_difference`'s result) for results.json. Empty when there is none."""
    if main not in results:
        return [], {}
    others = [v for v in results if v not in (main, "random")]
    comps: dict[str, Any] = {}
    lines: list[str] = []
    for v in others:
        shared = [t for t in tasks if t in results[main] and t in results[v]]
        if not shared:
            continue
        comps[v] = paired_difference(results[main], results[v], tasks=shared, names=(main, v))
    if not comps:
        return [], {}
    lines += [
        "",
        f"## Paired comparisons ({main} minus each variant, scene by scene on the same unseen scenes; "
        "bootstrap 95 % CI)",
        "",
        "| variant | " + " | ".join(tasks) + " | mean over tasks | verdict |",
        "|---|" + "---|" * (len(tasks) + 2),
    ]
    for v, c in comps.items():
        cells = [
            f"{_fmt(c['tasks'][t])} ({c['tasks'][t]['wins']}:{c['tasks'][t]['losses']})"
            if t in c["tasks"]
            else "–"
            for t in tasks
        ]
        word = {"ahead": f"{main} ahead", "behind": f"{main} behind", "tie": "tie (the CI spans 0)"}
        lines.append(f"| {v} | " + " | ".join(cells) + f" | {_fmt(c['mean'], 3)} | {word[c['verdict']]} |")
    lines += ["", "(n:m): scenes where the first variant scores more : less."]
    return lines, comps
