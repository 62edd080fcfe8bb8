"""The π0.5 experiment in a box: one command runs the paper's pipeline in simulation and writes a report.

    pi05 run                                  # preset tiny, CPU, writes runs/tiny/report.md
    pi05 run --preset small --out runs/small --compare pi0 pi0-fast+flow implicit-HL no-HL no-WD
    python -m recipes.experiment --preset tiny --steps-scale 0.05   # CI's shortened run

Stages, each resumable (a finished stage leaves its result file; re-running skips it, and training
resumes from its last checkpoint), all under one run directory:

1. ``data/``: scripted-expert demos per preset task (static Panda as ``ME`` / ``CE``, mobile TIAGo as
   ``MM``) with subtask labels (``HL``), verbal-instruction segments (``VI``) and web-style items
   rendered from the scenes (``WD``), see `recipes.experiment_data`;
2. ``tokenizers/``: normalisation stats per embodiment and FAST fitted on the actions;
3. ``train/<variant>/``: pre-training (FAST + text, α = 0) then post-training (expert re-initialised,
   α = 10) of a small π0.5 (`recipes.experiment_train`); baselines train one stage of the same length;
4. ``eval/<variant>.json``: batched rollouts on unseen scenes with hierarchical inference, and a random
   policy; ``report.md`` + ``figures/comparison.png`` + a rollout video (`recipes.experiment_eval`).

Variants (``--compare``): ``pi0``, ``pi0-fast+flow``, ``implicit-HL`` (the π0.5 model, no subtask
decoded), ``no-HL`` (trained without HL, flat inference), ``no-WD``, ``no-ME``, ``no-CE``, ``no-ME-CE``,
``expert-HL`` (the π0.5 model's low level under the scripted expert's subtasks: the paper's human HL),
``expert`` (the scripted expert, an upper bound); ``pi05`` and ``random`` always run.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path
from typing import Any

from recipes import stages as stage_recipes
from recipes.experiment_preset import PRESETS, ModelSize, Preset, preset  # noqa: F401 (the API)


@dataclasses.dataclass(frozen=True, kw_only=True)
class Variant:
    """A comparison entry: which training (a list of stage recipes) and which inference."""

    name: str
    train: tuple[str, ...] = ()  # stage names of `recipes.stages`, run in order; () for no training
    train_id: str | None = None  # share the trained model of another variant
    inference: str = "hierarchical"  # hierarchical | flat | expert_hl | random | expert
    drop: tuple[str, ...] = ()  # kinds removed from every stage


def _pi05(name: str, drop=(), inference="hierarchical", train_id=None) -> Variant:
    return Variant(
        name=name, train=("pretrain", "posttrain"), drop=drop, inference=inference, train_id=train_id
    )


VARIANTS = {
    v.name: v
    for v in (
        _pi05("pi05"),
        Variant(name="random", inference="random"),
        Variant(name="expert", inference="expert"),
        Variant(name="pi0", train=("pi0",), inference="flat"),
        Variant(name="pi0-fast+flow", train=("pi0-fast+flow",), inference="flat"),
        _pi05("implicit-HL", inference="flat", train_id="pi05"),
        _pi05("expert-HL", inference="expert_hl", train_id="pi05"),
        _pi05("no-HL", drop=("HL",), inference="flat"),
        _pi05("no-WD", drop=("WD",)),
        _pi05("no-ME", drop=("ME",)),
        _pi05("no-CE", drop=("CE",)),
        _pi05("no-ME-CE", drop=("ME", "CE")),
    )
}


def variant(name: str) -> Variant:
    if name not in VARIANTS:
        import difflib

        near = difflib.get_close_matches(name, list(VARIANTS), n=3)
        raise ValueError(f"--compare: unknown variant {name!r}; nearest {near}; all: {sorted(VARIANTS)}")
    return VARIANTS[name]


def _stage_for(v: Variant, stage_name: str, p: Preset | None = None) -> stage_recipes.Stage:
    st = stage_recipes.get(stage_name)
    kinds = tuple(k for k in st.kinds if k not in v.drop)
    if stage_name == "posttrain":
        # The paper drops CE in post-training; our CE task keeps its HL frames (which carry actions).
        kinds = tuple(k for k in kinds if k != "CE")
    if not kinds:
        raise ValueError(f"variant {v.name!r}: stage {stage_name!r} has no data left after dropping {v.drop}")
    weights = {**dict(st.weights), **(p.weights if p is not None else {})}
    if p is not None and stage_name == "pretrain":
        weights.update(p.pretrain_weights)
    st = dataclasses.replace(st, kinds=kinds, weights=tuple(weights.items()))
    if p is not None and not p.proprio:
        # π0's stage never writes the state into the prompt (it takes a state vector), whatever the task
        keep = tuple(p.proprio_tasks) if st.state_in_prompt else ()
        st = dataclasses.replace(st, state_in_prompt=False, state_tasks=keep)
    if p is not None and p.prompt_state_dims is not None:
        st = dataclasses.replace(st, prompt_state_dims=p.prompt_state_dims)
    return st


def evaluated_without_training(variants: list[Variant], eval_dir: Path) -> list[str]:
    """Variants whose ``eval/<name>.json`` exists and whose model no other variant of this run shares
    (`Variant.train_id`): the run reads their results back and trains them not at all. A comparison can
    then be added to a finished run, or run on a GPU call of its own with the finished variants' JSON
    copied in, without training those again."""
    shared = {v.train_id for v in variants if v.train_id and not (eval_dir / f"{v.name}.json").exists()}
    return [v.name for v in variants if (eval_dir / f"{v.name}.json").exists() and v.name not in shared]


class Timer:
    """Stage timings for the report (persisted, so a resumed run keeps the first run's numbers)."""

    def __init__(self, path: Path):
        self.path = path
        self.data: dict[str, dict[str, Any]] = json.loads(path.read_text()) if path.exists() else {}

    def record(self, name: str, seconds: float, notes: str = "") -> None:
        if name not in self.data:  # a skipped (already done) stage keeps its measured time
            self.data[name] = {"seconds": seconds, "notes": notes}
            self.path.write_text(json.dumps(self.data, indent=1))


def run(
    preset_or_name: Preset | str = "tiny",
    out: str | os.PathLike | None = None,
    compare: tuple[str, ...] = (),
    *,
    progress: bool = True,
    video: bool = True,
) -> dict:
    """The whole main job; returns ``{"results", "checks", "report"}``. Re-running resumes."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    from recipes import experiment_data, experiment_eval, experiment_train

    p = preset(preset_or_name) if isinstance(preset_or_name, str) else preset_or_name
    run_dir = Path(out if out is not None else f"runs/{p.name}")
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "figures").mkdir(exist_ok=True)
    (run_dir / "preset.json").write_text(json.dumps(dataclasses.asdict(p), indent=1))
    names = ["pi05", "random", *[c for c in compare if c not in ("pi05", "random")]]
    variants = [variant(n) for n in names]
    timer = Timer(run_dir / "timings.json")
    t_all = time.perf_counter()

    def say(msg: str) -> None:
        if progress:
            print(f"[pi05 run {time.perf_counter() - t_all:6.0f}s] {msg}", flush=True)

    # 1. data ------------------------------------------------------------------------------------
    n_demos = "+".join(str(p.demos_for(t)) for t, _ in p.tasks)
    say(f"1/4 demonstrations: {len(p.tasks)} tasks, {n_demos} episodes -> {run_dir / 'data'}")
    t0 = time.perf_counter()
    meta = experiment_data.generate(p, run_dir / "data", progress=progress)
    frames = sum(t["frames"] for t in meta["tasks"].values())
    timer.record(
        "1 demonstrations",
        time.perf_counter() - t0,
        f"{frames} frames, "
        f"{sum(t['vi_segments'] for t in meta['tasks'].values())} VI segments, "
        f"{sum(t['web_items'] for t in meta['tasks'].values())} WD items",
    )

    # 2. tokenizers ------------------------------------------------------------------------------
    say("2/4 normalisation stats and FAST")
    t0 = time.perf_counter()
    tok_dir = run_dir / "tokenizers"
    if (tok_dir / "stats.json").exists() and (tok_dir / "fast").exists():
        stats = json.loads((tok_dir / "stats.json").read_text())
    else:
        stats = experiment_data.fit_tokenizers(
            run_dir / "data", meta, tok_dir, horizon=p.action_horizon, fast_vocab=p.fast_vocab
        )
    from pi05 import fast as fast_mod
    from pi05.data.episodes import EpisodeCache
    from pi05.fast_memo import MemoFast

    fast = fast_mod.load(tok_dir / "fast")
    # One FAST memo and one episode cache for every stage and variant: the loaders would otherwise
    # encode each drawn chunk again and re-read most episode files for every example.
    train_fast = MemoFast(fast)
    episode_cache = EpisodeCache()
    timer.record("2 stats + FAST", time.perf_counter() - t0)

    # 3. + 4. training and evaluation, one variant after the other: a run stopped by a time limit
    # (a GPU call) has π0.5's and the random policy's numbers before the comparisons train ----------
    trained: dict[str, Path] = {}
    from recipes import evaluate, experiment_control

    results: dict[str, dict[str, dict]] = {}
    subtasks: dict[str, list[str]] = {}
    video_path = None
    layout = experiment_train.prompt_layout(p)
    tasks = {t: p.make_task(t, split=p.eval_split) for t in p.eval_tasks}

    def train(v: Variant) -> None:
        if not v.train or v.train_id is not None:
            return
        prev = None
        for i, stage_name in enumerate(v.train):
            st = _stage_for(v, stage_name, p)
            steps = p.pretrain_steps if stage_name == "pretrain" else p.posttrain_steps
            if len(v.train) == 1:
                steps = p.pretrain_steps + p.posttrain_steps  # a one-stage baseline gets the same budget
            out_dir = run_dir / "train" / v.name / stage_name
            say(
                f"3/4 train {v.name}: {stage_name} ({steps} steps, kinds {'+'.join(st.kinds)}, "
                f"α = {st.flow_weight:g}, CE weight {st.ce_weight:g})"
            )
            t0 = time.perf_counter()
            summary = experiment_train.train_stage(
                p,
                st,
                out_dir=out_dir,
                data_dir=run_dir / "data",
                data_meta=meta,
                stats=stats,
                fast=train_fast,
                steps=steps,
                init_from=prev if i else None,
                progress=progress,
                episode_cache=episode_cache,
            )
            fin = summary.get("final", {})
            timer.record(
                f"3 train {v.name}/{stage_name}",
                time.perf_counter() - t0,
                f"{steps} steps, final loss {fin.get('loss', float('nan')):.3f} "
                f"(ce {fin.get('ce', float('nan')):.3f}, flow {fin.get('flow', float('nan')):.3f})",
            )
            if v.name == "pi05" and (out_dir / "loss.png").exists():
                (run_dir / "figures" / f"loss_{stage_name}.png").write_bytes(
                    (out_dir / "loss.png").read_bytes()
                )
            prev = out_dir
        trained[v.name] = prev  # type: ignore[assignment]

    def evaluate_variant(v: Variant) -> None:
        nonlocal video_path
        path = run_dir / "eval" / f"{v.name}.json"
        if path.exists():
            results[v.name] = json.loads(path.read_text())
            return
        say(f"4/4 evaluate {v.name} ({v.inference}) on {len(tasks)} tasks x {p.eval_episodes} unseen scenes")
        t0 = time.perf_counter()
        model = None
        if v.train:
            head = "pi0" if v.train == ("pi0",) else "pi05"
            model = experiment_train.load_model(p, trained[v.train_id or v.name], head=head)
        res = {}
        for j, (name, task) in enumerate(tasks.items()):
            if v.inference == "random":
                pol = experiment_control.random_policy(task, horizon=p.execute)
            elif v.inference == "expert":
                pol = experiment_control.expert_policy(task)
            else:
                pol = experiment_eval.VLAPolicy(
                    model,
                    layout,
                    stats,
                    task,
                    mode=v.inference,
                    state_in_prompt=v.train != ("pi0",) and p.state_in_prompt_for(name),
                    preset=p,
                )
            cfg_exec = 1 if v.inference == "expert" else p.execute
            want_video = video and v.name == "pi05" and j == 0
            summ, result = experiment_eval.evaluate_task(
                dataclasses.replace(p, execute=cfg_exec),
                task,
                pol,
                seed=p.seed + 12345,
                video_episodes=2 if want_video else 0,
            )
            res[name] = summ
            if isinstance(pol, experiment_eval.VLAPolicy) and pol.subtasks and v.name == "pi05":
                subtasks[name] = [calls[0] for calls in pol.subtasks[:6]]
            if want_video:
                try:
                    video_path = evaluate.video(result, run_dir / "rollout", stride=2)
                except Exception as err:  # no OpenGL on this machine: the report says so
                    say(f"no rollout video ({type(err).__name__}: {err})")
            # Only language following names one of several items; elsewhere `follow` is always true.
            follow = f", follow {summ['follow']:.2f}" if name == "language_following" else ""
            say(
                f"   {v.name} {name}: progress {summ['progress']:.2f} ± {summ['progress_ci95']:.2f}, "
                f"success {summ['success']:.2f}{follow}"
            )
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(res, indent=1))
        results[v.name] = res
        timer.record(f"4 eval {v.name}", time.perf_counter() - t0, f"{len(tasks)} tasks x {p.eval_episodes}")

    skip = evaluated_without_training(variants, run_dir / "eval")
    if skip:
        say(f"already evaluated, not trained again: {', '.join(skip)}")
    for v in variants:
        if v.name not in skip:
            train(v)
        evaluate_variant(v)

    experiment_eval.comparison_figure(results, run_dir / "figures" / "comparison.png")
    info = {
        "device": experiment_eval.device_string(),
        "stages": timer.data,
        "subtasks": subtasks,
        "video": video_path,
        "total_seconds": sum(s["seconds"] for s in timer.data.values()),
    }
    if (run_dir / "subtasks.json").exists() and not subtasks:
        info["subtasks"] = json.loads((run_dir / "subtasks.json").read_text())
    elif subtasks:
        (run_dir / "subtasks.json").write_text(json.dumps(subtasks, indent=1))
    report = experiment_eval.write_report(run_dir, p, results, info)
    say(f"done: {report} (total {info['total_seconds']:.0f}s of stage time)")
    checks = json.loads((run_dir / "results.json").read_text())["checks"]
    return {"results": results, "checks": checks, "report": str(report)}


def report(run_dir: str | Path) -> dict:
    """Rewrites a run's ``report.md``, ``results.json`` and comparison figure from what the directory
    holds: ``preset.json``, ``eval/*.json`` and the ``info`` (device, stage times, subtasks) of its
    ``results.json``. Nothing is generated, trained or evaluated and ``data/`` is not needed: for a run
    made before the report gained a section (e.g. the paired comparisons), or one whose eval JSONs
    were copied from a GPU machine. ``pi05 report RUN``."""
    from recipes import experiment_eval

    run_dir = Path(run_dir)
    preset_path = run_dir / "preset.json"
    if not preset_path.exists():
        raise FileNotFoundError(f"report: {run_dir} has no preset.json (is it a `pi05 run` directory?)")
    p = Preset.from_dict(json.loads(preset_path.read_text()))
    found = {f.stem: f for f in sorted((run_dir / "eval").glob("*.json"))}
    if not found:
        raise FileNotFoundError(f"report: {run_dir / 'eval'} holds no evaluation (eval/<variant>.json)")
    old = run_dir / "results.json"
    prev = json.loads(old.read_text()) if old.exists() else {}
    # The variants in the order the run evaluated them (its tables' rows), then any others by name.
    order = [v for v in prev.get("results", {}) if v in found]
    order += [v for v in ("pi05", "random") if v in found and v not in order]
    order += sorted(v for v in found if v not in order)
    results = {v: json.loads(found[v].read_text()) for v in order}
    info = prev.get("info") or {"device": "unknown (no results.json)", "stages": {}}
    if not info.get("subtasks") and (run_dir / "subtasks.json").exists():
        info["subtasks"] = json.loads((run_dir / "subtasks.json").read_text())
    (run_dir / "figures").mkdir(exist_ok=True)
    experiment_eval.comparison_figure(results, run_dir / "figures" / "comparison.png")
    path = experiment_eval.write_report(run_dir, p, results, info)
    checks = json.loads((run_dir / "results.json").read_text())["checks"]
    return {"results": results, "checks": checks, "report": str(path)}


def main(argv: list[str] | None = None) -> None:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m recipes.experiment", description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="tiny", choices=sorted(PRESETS))
    ap.add_argument("--out", default=None, help="run directory (default runs/<preset>)")
    ap.add_argument("--compare", nargs="*", default=[], help=f"variants: {sorted(VARIANTS)}")
    ap.add_argument("--steps-scale", type=float, default=1.0, help="scale the training steps (CI: 0.02)")
    ap.add_argument("--data-scale", type=float, default=1.0, help="scale demos and eval episodes")
    ap.add_argument("--no-video", action="store_true")
    a = ap.parse_args(argv)
    p = preset(a.preset).scaled(a.steps_scale, a.data_scale)
    run(p, a.out, tuple(a.compare), video=not a.no_video)


if __name__ == "__main__":
    main()
