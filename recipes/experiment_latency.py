"""Latency-aware evaluation of a trained main-job run: synchronous vs naive async vs real-time chunking.

    pi05 latency --run runs/tiny                     # delay = horizon // 3, execute = delay
    pi05 latency --run runs/tiny --delay 3 --execute 5 --episodes 32 --tasks dishes_in_sink

The π0.5 model trained by `pi05 run` (its post-training checkpoint, stats, prompt layout and preset
are read from the run directory) drives the main job's end-effector tasks on the same unseen scenes
as its report, with an injected inference delay of `delay` control steps (`recipes.latency`):

- ``no delay``: the reference, synchronous at delay 0 (what the report's eval does, at this `execute`);
- ``sync``:  the robot stops for `delay` steps every call (stalls), then runs the new chunk;
- ``naive``: the robot runs the old chunk during the delay, then jumps to the new one;
- ``rtc``:   as naive, with the new chunk sampled by real-time chunking (`pi05.rtc.infer`,
  hierarchical: the subtask is decoded, then the chunk is guided toward the old one's remainder).

Every mode runs the same number of control steps, so a stalled step is one the task does not get.
Writes ``<run>/latency/latency.json``, a table in ``latency.md`` and a bar chart ``latency.png``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np

MODES = ("sync", "naive", "rtc")


def load_run(run_dir: Path):
    """(preset, model, layout, stats) of a finished `pi05 run` directory."""
    from recipes import experiment, experiment_train

    meta = run_dir / "preset.json"
    if not meta.exists():
        raise FileNotFoundError(f"--run: {run_dir} has no preset.json; is it a `pi05 run` directory?")
    p = experiment.Preset.from_dict(json.loads(meta.read_text()))
    ckpt = run_dir / "train" / "pi05" / "posttrain"
    if not ckpt.exists():
        raise FileNotFoundError(f"--run: no post-training checkpoint at {ckpt}; run `pi05 run` first")
    stats = json.loads((run_dir / "tokenizers" / "stats.json").read_text())
    model = experiment_train.load_model(p, ckpt, head="pi05")
    return p, model, experiment_train.prompt_layout(p), stats


def run(
    run_dir: str | Path,
    *,
    tasks: tuple[str, ...] | None = None,
    delay: int | None = None,
    execute: int | None = None,
    episodes: int | None = None,
    beta: float = 5.0,
    modes: tuple[str, ...] = MODES,
    progress: bool = True,
) -> dict[str, Any]:
    """Evaluate every mode (and the no-delay reference) on each task; returns and writes the rows."""
    from recipes import experiment_eval, latency

    run_dir = Path(run_dir)
    p, model, layout, stats = load_run(run_dir)
    h = p.action_horizon
    d = h // 3 if delay is None else delay
    s = max(d, 1) if execute is None else execute  # back-to-back inference: the next starts as one ends
    if s + d > h:
        raise ValueError(f"--execute + --delay: expected <= the action horizon {h}, got {s} + {d}")
    n = p.eval_episodes if episodes is None else episodes
    unknown = sorted(set(tasks or ()) - {t for t, _ in p.tasks})
    if unknown:
        raise ValueError(f"--tasks: {unknown} are not tasks of this run ({', '.join(t for t, _ in p.tasks)})")
    t_all = time.perf_counter()
    rows: list[dict[str, Any]] = []
    for name in tasks or p.eval_tasks:
        task = p.make_task(name, split=p.eval_split)

        def make_inner(task=task):
            return experiment_eval.VLAPolicy(
                model, layout, stats, task, mode="hierarchical", preset=p, chunk=h, beta=beta,
                state_in_prompt=p.state_in_prompt_for(task.config.name),
            )  # fmt: skip

        common = dict(task=task, execute=s, n_episodes=n, seed=p.seed + 12345, split=p.eval_split,
                      image_size=p.image_size, horizon=p.eval_horizon.get(name))  # fmt: skip
        for label, md, dd in [("no delay", "sync", 0)] + [(m, m, d) for m in modes]:
            t0 = time.perf_counter()
            (row,) = latency.compare(make_inner, delay=dd, modes=(md,), **common)  # type: ignore[arg-type]
            row = {"label": label, "seconds": time.perf_counter() - t0, **row}
            rows.append(row)
            if progress:
                print(
                    f"[pi05 latency {time.perf_counter() - t_all:5.0f}s] {name} {label:8s} (d={dd}, s={s}): "
                    f"progress {row['progress']:.2f} ± {row['progress_ci95']:.2f}, stalls "
                    f"{row['stall_steps']}/episode, jump {row['boundary_jump']:.4f}",
                    flush=True,
                )
    paired = paired_differences(rows)
    out = run_dir / "latency"
    out.mkdir(parents=True, exist_ok=True)
    info = {"delay": d, "execute": s, "horizon": h, "beta": beta, "episodes": n,
            "device": experiment_eval.device_string()}  # fmt: skip
    (out / "latency.json").write_text(
        json.dumps({"info": info, "rows": rows, "paired": paired}, indent=1, default=float)
    )
    (out / "latency.md").write_text(table(rows, info, paired))
    figure(rows, out / "latency.png")
    return {"info": info, "rows": rows, "paired": paired, "dir": str(out)}


def paired_differences(rows: list[dict], base: str = "sync", others=("naive", "rtc")) -> list[dict]:
    """Per task, mode − `base` progress on the same scenes: mean and 95 % CI of the paired differences
    (a tighter test of "at least as high" than two overlapping CIs)."""
    out = []
    for task in dict.fromkeys(r["task"] for r in rows):
        by = {r["label"]: np.asarray(r["progress_per_episode"]) for r in rows if r["task"] == task}
        if base not in by:
            continue
        for m in others:
            if m not in by:
                continue
            d = by[m] - by[base]
            half = float(1.96 * d.std(ddof=1) / np.sqrt(d.size)) if d.size > 1 else float("nan")
            out.append({"task": task, "mode": m, "base": base, "mean": float(d.mean()), "ci95": half,
                        "better": int((d > 0).sum()), "worse": int((d < 0).sum()),
                        "n": int(d.size)})  # fmt: skip
    return out


def table(rows: list[dict], info: dict, paired: list[dict] = ()) -> str:  # type: ignore[assignment]
    lines = [
        f"# Latency: delay {info['delay']} of a {info['horizon']}-step chunk, {info['execute']} executed per "
        f"inference, β = {info['beta']:g}, {info['episodes']} episodes per task ({info['device']})",
        "",
        "| task | mode | delay | progress (± 95 % CI) | success | stalled steps / episode | boundary jump |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['task']} | {r['label']} | {r['delay']} | {r['progress']:.2f} ± {r['progress_ci95']:.2f} | "
            f"{r['success']:.2f} | {r['stall_steps']} ({100 * r['stall_fraction']:.0f} %) | "
            f"{r['boundary_jump']:.4f} |"
        )
    if paired:
        lines += ["", "Paired on the same scenes (mode − sync progress, 95 % CI; scenes better / worse):", ""]
        lines += [
            f"- {d['task']} {d['mode']}: {d['mean']:+.3f} ± {d['ci95']:.3f} "
            f"({d['better']} / {d['worse']} of {d['n']})"
            for d in paired
        ]
    return "\n".join(lines) + "\n"


def figure(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(dict.fromkeys(r["task"] for r in rows))
    labels = list(dict.fromkeys(r["label"] for r in rows))
    fig, ax = plt.subplots(figsize=(2.5 + 1.8 * len(tasks), 3.4))
    w = 0.8 / len(labels)
    for j, lab in enumerate(labels):
        sel = [next((r for r in rows if r["task"] == t and r["label"] == lab), None) for t in tasks]
        xs = np.arange(len(tasks)) + (j - (len(labels) - 1) / 2) * w
        ax.bar(xs, [r["progress"] if r else np.nan for r in sel], w,
               yerr=[r["progress_ci95"] if r else 0 for r in sel], capsize=2, label=lab)  # fmt: skip
    ax.set_xticks(np.arange(len(tasks)), [t.replace("_", "\n") for t in tasks], fontsize=8)
    ax.set_ylabel("task progress (95% CI)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
