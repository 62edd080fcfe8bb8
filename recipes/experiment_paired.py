"""Paired comparisons of two variants evaluated on the same unseen scenes.

Every variant of a `pi05 run` is evaluated on the same scenes (one seed per run, episode ``i`` of a
task is the same scene for every variant), so the difference of two variants' task progress can be
taken scene by scene. Its spread is then that of the per-scene differences, not the sum of both
variants' spreads: two policies that each score 0.30 ± 0.10 but agree on most scenes can still be told
apart. `paired_difference` gives, per task and for the mean over tasks, the mean difference with a
percentile-bootstrap 95 % CI over the scenes and the scenes each variant wins; `verdict` reads it:
``"ahead"`` (the CI above 0), ``"behind"`` (below 0) or ``"tie"``.

The report's "Paired comparisons" section compares π0.5 with every other variant but random this way
(README "main job": π0.5 ≥ π0 on the `small` preset). `compare_runs` / ``python -m
recipes.experiment_paired A:B ...`` compares one variant across runs evaluated on the same scenes
(e.g. a run's EMA weights against a copy evaluated with its last step's), pooled over the pairs.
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


def compare_runs(pairs: list[tuple[str, str]], variant: str = "pi05") -> dict[str, Any]:
    """``variant`` of run A minus that of run B, for each (A, B) pair of run directories evaluated on
    the same scenes (e.g. a run and a copy evaluated with other weights), the pairs' scenes pooled
    per task. Pooling treats the pairs' scenes as one sample: it leaves out the spread between
    training runs (seeds), which the per-pair rows show."""
    import json
    from pathlib import Path

    if not pairs:
        raise ValueError("compare_runs: expected at least one (run A, run B) pair")
    pooled_a: dict[str, list[float]] = {}
    pooled_b: dict[str, list[float]] = {}
    rows = {}
    for a, b in pairs:
        res = []
        for run in (a, b):
            path = Path(run) / "eval" / f"{variant}.json"
            if not path.exists():
                raise FileNotFoundError(f"compare_runs: {path} does not exist (variant {variant!r})")
            res.append(json.loads(path.read_text()))
        rows[f"{a} - {b}"] = paired_difference(res[0], res[1], names=(a, b))
        for t in sorted(set(res[0]) & set(res[1])):
            pooled_a.setdefault(t, []).extend(res[0][t]["progress_per_episode"])
            pooled_b.setdefault(t, []).extend(res[1][t]["progress_per_episode"])
    out: dict[str, Any] = {"pairs": rows}
    if len(pairs) > 1:
        pa, pb = ({t: {"progress_per_episode": v} for t, v in d.items()} for d in (pooled_a, pooled_b))
        out["pooled"] = paired_difference(pa, pb, names=("A", "B"))
    return out


def main(argv: list[str] | None = None) -> None:
    """``python -m recipes.experiment_paired A:B [A2:B2 ...] [--variant pi05]``: the paired table."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m recipes.experiment_paired", description=main.__doc__)
    ap.add_argument("pairs", nargs="+", metavar="RUN_A:RUN_B")
    ap.add_argument("--variant", default="pi05")
    a = ap.parse_args(argv)
    bad = [p for p in a.pairs if p.count(":") != 1]
    if bad:
        ap.error(f"pairs: expected RUN_A:RUN_B, got {bad}")
    got = compare_runs([tuple(p.split(":")) for p in a.pairs], a.variant)  # type: ignore[misc]
    rows = {**got["pairs"], **({"pooled": got["pooled"]} if "pooled" in got else {})}
    tasks = sorted({t for c in rows.values() for t in c["tasks"]})
    print("| A - B | " + " | ".join(tasks) + " | mean over tasks | verdict |")
    print("|---|" + "---|" * (len(tasks) + 2))
    for name, c in rows.items():
        cells = [_fmt(c["tasks"][t]) if t in c["tasks"] else "–" for t in tasks]
        print(f"| {name} | " + " | ".join(cells) + f" | {_fmt(c['mean'], 3)} | {c['verdict']} |")


if __name__ == "__main__":
    main()
