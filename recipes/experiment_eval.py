"""Stage 4 of the main job: batched rollouts on unseen scenes and the report.

A trained model becomes a sim policy (`VLAPolicy`): per call it normalises the state with the
embodiment's stats, writes the prompt through the prompt layout and runs one of three inferences:

- ``hierarchical`` (π0.5): `pi05.infer` decodes the subtask after "Subtask:", then samples the chunk
  with the expert attending to the prompt and the decoded subtask (one KV cache);
- ``flat``: `pi05.sample_actions` on the action prompt with the task (what "implicit HL" and "no HL"
  use: the model may have learnt subtasks in training, but none is decoded at test time);
- ``flat`` without the state in the prompt for π0 (its state is a vector in the expert);
- ``expert_hl``: the scripted expert's subtask for the current sim state (`obs["sim"]`) stands in for
  the decoded one, and `pi05.sample_actions` samples the chunk with the expert attending to the prompt
  and that subtask, as after `pi05.infer`'s decoding: the low level alone, under a perfect high level
  (the paper's "human HL" evaluation, with the scripted expert as the human).

Chunks are un-normalised, made absolute (`experiment_data.to_absolute`) and their first ``execute``
steps run open loop. Per task the evaluator (`recipes.evaluate`) gives per-episode rubric points;
here they become mean task progress with a 95 % CI, success with a Wilson CI and the
language-following rate with a Wilson CI (chance: 1 in 5 items).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from recipes import experiment_data, experiment_paired
from recipes.evaluate import wilson
from recipes.experiment_diagnostics import (
    item_place_majority,
    place_while_empty,
    subtask_names_item_place,
    subtask_names_prompt_item,
    subtask_repeats,
)

CHANCE_FOLLOW = 0.2  # language_following: five distinct items, a random first pick is right 1 in 5


@eqx.filter_jit
def _hierarchical(model, obs, key, n_sub: int, steps: int, eos: int, guidance: float = 0.0):
    import pi05

    out = pi05.infer(
        model, obs, max_subtask_tokens=n_sub, eos_id=eos, key=key, num_steps=steps, guidance=guidance
    )
    return out.actions, out.subtask, out.subtask_lengths


@eqx.filter_jit
def _flat(model, obs, key, steps: int):
    import pi05

    return pi05.sample_actions(model, obs, key=key, num_steps=steps)


@eqx.filter_jit
def _hierarchical_rtc(
    model, obs, key, prev, delay, overlap, beta, dim_mask, n_sub: int, steps: int, eos: int
):
    from pi05 import rtc

    out = rtc.infer(
        model, obs, prev, delay=delay, overlap=overlap, beta=beta, max_subtask_tokens=n_sub, eos_id=eos,
        key=key, num_steps=steps, dim_mask=dim_mask,
    )  # fmt: skip
    return out.actions, out.subtask, out.subtask_lengths


@eqx.filter_jit
def _flat_rtc(model, obs, key, prev, delay, overlap, beta, dim_mask, steps: int):
    from pi05 import rtc

    return rtc.sample_actions(
        model, obs, prev, delay=delay, overlap=overlap, beta=beta, key=key, num_steps=steps, dim_mask=dim_mask
    )


MODES = ("hierarchical", "flat", "expert_hl")


class VLAPolicy:
    """A trained VLA as a `recipes.evaluate` policy for one task (host backend: prompts are strings)."""

    def __init__(
        self,
        model,
        layout,
        stats: dict,
        task,
        *,
        mode: str,
        state_in_prompt: bool,
        preset,
        chunk: int | None = None,
        beta: float = 5.0,
    ):
        """`chunk`: actions returned per call (default `preset.execute`; the whole horizon for
        `recipes.latency.DelayedPolicy`); `beta`: the RTC guidance clip when a call passes `prev`."""
        if mode not in MODES:
            raise ValueError(f"VLAPolicy.mode: expected one of {MODES}, got {mode!r}")
        horizon = model.config.action_horizon
        self.chunk = preset.execute if chunk is None else chunk
        if not 1 <= self.chunk <= horizon:
            raise ValueError(f"VLAPolicy.chunk: expected 1..{horizon} (the action horizon), got {self.chunk}")
        self.beta = beta
        self.model, self.layout, self.task, self.mode = model, layout, task, mode
        self.state_in_prompt, self.preset = state_in_prompt, preset
        st = stats[task.robot.name]
        self.s01, self.s99 = (np.asarray(st["state"][k], np.float32) for k in ("q01", "q99"))
        self.a01, self.a99 = (np.asarray(st["actions"][k], np.float32) for k in ("q01", "q99"))
        self.rel = experiment_data.relative_dims(
            task.action_dim, bool(task.robot.holonomic_base), getattr(task, "control", "joint")
        )
        self.subtasks: list[list[str]] = []  # per call: the decoded subtask of every episode
        self.subtask_ids: list[list[tuple[int, ...]]] = []  # per hierarchical call: its tokens up to EOS
        self.prompts: list[list[str]] = []  # per call: every episode's prompt
        self.places: list[list[str]] = []  # per call, with `subtask_where`: where the named item is
        self.holding: list[np.ndarray] = []  # per call with 'sim' in the observation: the hand holds an item
        self._expert = self._item_xy = None

    def _expert_subtasks(self, sim) -> list[str]:
        """`expert_hl`: the scripted expert's subtask text for every episode of the sim state."""
        from embodiments.sim import experts
        from recipes.experiment_control import task_expert

        if self._expert is None:
            self._expert = jax.jit(jax.vmap(task_expert(self.task)))
        if self._item_xy is None:  # the first call: where each item starts (what a pick subtask names)
            self._item_xy = np.asarray(sim.data.xpos)[:, self.task.item_body, :2]
        _, kind, item = jax.tree.map(np.asarray, self._expert(sim))
        out = []
        for i in range(kind.shape[0]):
            lay = jax.tree.map(lambda x, i=i: np.asarray(x[i]), sim.layout)
            out.append(experts.subtask_text(self.task, kind[i], item[i], lay, self._item_xy[i, item[i]]))
        return out

    def observation(self, images: dict, state: np.ndarray, prompts: list[str], subtasks=None):
        from pi05 import Observation
        from pi05.data.transforms import quantile_normalize, select_state_dims
        from pi05.prompt import batch

        cfg = self.model.config
        s = quantile_normalize(state, self.s01, self.s99)
        dims = self.preset.prompt_state_dims
        try:
            shown = s if dims is None else select_state_dims(s, dims)
        except ValueError as err:
            raise ValueError(f"Preset.prompt_state_dims ({self.task.config.name}): {err}") from err
        text = [None if not self.state_in_prompt else shown[i] for i in range(len(prompts))]
        if self.mode == "hierarchical":
            toks = [self.layout.subtask(p, state=t) for p, t in zip(prompts, text, strict=True)]
        elif self.mode == "expert_hl":  # the subtask as the text the expert attends to (`infer`'s layout)
            toks = [
                self.layout.subtask(p, subtask=u, state=t)
                for p, u, t in zip(prompts, subtasks, text, strict=True)
            ]
        else:
            toks = [self.layout.action(p, state=t) for p, t in zip(prompts, text, strict=True)]
        tb = batch(toks)
        b = state.shape[0]
        imgs = {c: jnp.asarray(images[c], jnp.float32) for c in cfg.cameras}
        return Observation.make(
            imgs,
            np.pad(s, ((0, 0), (0, cfg.state_dim - s.shape[1]))),
            tb.tokens,
            image_masks={c: np.ones(b, bool) for c in cfg.cameras},
            token_mask=tb.token_mask,
            token_ar_mask=tb.token_ar_mask,
            token_loss_mask=tb.token_loss_mask,
            token_expert_mask=tb.token_expert_mask,
        )

    def model_chunk(self, chunk: np.ndarray, state: np.ndarray) -> np.ndarray:
        """The inverse of the output path: a robot-space absolute ``[B, H, A_task]`` chunk in the model's
        normalised, state-relative, zero-padded ``[B, H, action_dim]`` space (RTC's `prev`)."""
        from pi05.data.transforms import quantile_normalize

        rel = np.array(chunk, np.float32, copy=True)
        rel[..., self.rel] -= np.asarray(state, np.float32)[:, None, self.rel]
        a = quantile_normalize(rel, self.a01, self.a99)
        pad = self.model.config.action_dim - a.shape[-1]
        return np.pad(a, ((0, 0), (0, 0), (0, pad))).astype(np.float32)

    def __call__(self, obs: dict, key, prev=None, delay: int = 0, overlap: int = 0) -> np.ndarray:
        """One chunk for the batch. With `prev` (robot space, already in this call's frame: see
        `pi05.rtc.align_previous`) the chunk is sampled by real-time chunking against it."""
        from pi05.data.transforms import quantile_unnormalize

        state = np.asarray(obs["state"], np.float32)
        self.prompts.append(list(obs["prompt"]))
        if "sim" in obs:
            self.holding.append(np.asarray(obs["sim"].held) >= 0)
        if self.task.config.subtask_where and "sim" in obs:
            from embodiments.sim.experts import where_words

            sim = obs["sim"]
            xy = np.asarray(sim.data.xpos)[:, self.task.item_body, :2]
            self.places.append([where_words(xy[i, int(t)]) for i, t in enumerate(np.asarray(sim.target))])
        subtasks = None
        if self.mode == "expert_hl":
            if "sim" not in obs:
                raise ValueError(
                    "VLAPolicy(mode='expert_hl'): the observation needs 'sim' (the expert's state)"
                )
            subtasks = self._expert_subtasks(obs["sim"])
            self.subtasks.append(subtasks)
        images = {k: np.asarray(v) for k, v in obs["images"].items()}
        o = self.observation(images, state, list(obs["prompt"]), subtasks)
        p = self.preset
        if prev is not None:
            mp = jnp.asarray(self.model_chunk(np.asarray(prev), state))
            dims = jnp.arange(self.model.config.action_dim) < self.task.action_dim
            rtc_args = (mp, jnp.int32(delay), jnp.int32(overlap), jnp.float32(self.beta), dims)
        if self.mode == "hierarchical":
            eos = self.layout.text.eos_id
            if prev is None:
                actions, sub, lengths = _hierarchical(
                    self.model, o, key, p.max_subtask_tokens, p.flow_steps, eos, p.guidance
                )
            else:
                if p.guidance:
                    raise ValueError(f"Preset.guidance: expected 0 with real-time chunking, got {p.guidance}")
                actions, sub, lengths = _hierarchical_rtc(
                    self.model, o, key, *rtc_args, p.max_subtask_tokens, p.flow_steps, eos
                )
            sub, lengths = np.asarray(sub), np.asarray(lengths)
            text = self.layout.text
            raw = [tuple(int(t) for t in row[:n]) for row, n in zip(sub, lengths, strict=True)]
            self.subtask_ids.append(raw)  # up to and including EOS
            self.subtasks.append(
                [text.decode([t for t in r if t != eos and t < text.vocab_size]) for r in raw]
            )
        elif prev is None:  # flat, or expert_hl (its subtask is in the prefix)
            actions = _flat(self.model, o, key, p.flow_steps)
        else:
            actions = _flat_rtc(self.model, o, key, *rtc_args, p.flow_steps)
        a = np.asarray(actions)[..., : self.task.action_dim]
        if not np.isfinite(a).all():
            raise FloatingPointError(f"{self.task.config.name}: the model produced non-finite actions")
        chunk = experiment_data.to_absolute(quantile_unnormalize(a, self.a01, self.a99), state, self.rel)
        return chunk[:, : self.chunk]


def summarise(rubric: dict) -> dict[str, Any]:
    """Progress (mean ± 95 % CI half-width), success and language following (Wilson 95 % CIs)."""
    progress = np.asarray(rubric["points"]) / np.asarray(rubric["max_points"])
    n = progress.shape[0]
    half = float(1.96 * progress.std(ddof=1) / np.sqrt(n)) if n > 1 else float("nan")
    succ, follow = np.asarray(rubric["success"], bool), np.asarray(rubric["follow"], bool)
    return {
        "n": int(n),
        "progress": float(progress.mean()),
        "progress_ci95": half,
        "progress_per_episode": progress.tolist(),
        "success": float(succ.mean()),
        "success_ci95": wilson(int(succ.sum()), n),
        "follow": float(follow.mean()),
        "follow_ci95": wilson(int(follow.sum()), n),
        **_follow_given_pick(rubric, follow),
        **_missed_grasps(rubric),
    }


def _missed_grasps(rubric: dict) -> dict[str, Any]:
    """Grasps on nothing (`embodiments.sim.tasks.State.missed_grasps`): per episode, and the share of
    episodes that closed the gripper on nothing before their first pick (Wilson 95 % CI)."""
    if "missed_grasps" not in rubric:
        return {}
    before = np.asarray(rubric["missed_before_pick"]) > 0
    k, n = int(before.sum()), before.shape[0]
    return {
        "missed_grasps": float(np.mean(rubric["missed_grasps"])),
        "missed_before_pick": k / n,
        "missed_before_pick_ci95": wilson(k, n),
    }


def _follow_given_pick(rubric: dict, follow: np.ndarray) -> dict[str, Any]:
    """The follow rate among episodes whose robot picked anything: the quantity a random *pick* gets
    right 1 in 5 times (the unconditional rate also counts episodes with no pick as not following)."""
    if "picked" not in rubric:
        return {}
    picked = np.asarray(rubric["picked"], bool)
    k, m = int((follow & picked).sum()), int(picked.sum())
    return {
        "picked": float(picked.mean()),
        "follow_given_pick": k / m if m else float("nan"),
        "follow_given_pick_counts": [k, m],
        "follow_given_pick_ci95": wilson(k, m) if m else (0.0, 1.0),
    }


def evaluate_task(preset, task, policy, *, seed: int, video_episodes: int = 0) -> tuple[dict, dict]:
    from recipes import evaluate

    cfg = evaluate.EvalConfig(
        task=task.config.name,
        n_episodes=preset.eval_episodes,
        split=preset.eval_split,
        execute=preset.execute,
        backend="host",
        seed=seed,
        image_size=preset.image_size,
        horizon=preset.eval_horizon.get(task.config.name),
        video_episodes=video_episodes,
    )
    result = evaluate.run(cfg, policy, task=task)
    summary = summarise(result["rubric"])
    hl = subtask_names_prompt_item(policy) if isinstance(policy, VLAPolicy) else None
    if hl is not None:
        summary["subtask_names_prompt_item"] = hl
    place = subtask_names_item_place(policy) if isinstance(policy, VLAPolicy) else None
    if place is not None:
        summary["subtask_names_item_place"] = place
        summary["item_place_majority"] = item_place_majority(policy)  # type: ignore[arg-type]
    empty = place_while_empty(policy) if isinstance(policy, VLAPolicy) else None
    if empty is not None:
        summary.update(empty)
    repeats = subtask_repeats(policy) if isinstance(policy, VLAPolicy) else None
    if repeats is not None:
        summary["subtask_repeats"] = repeats
    return summary, result


# -- report -------------------------------------------------------------------------------------------


def comparison_figure(results: dict[str, dict[str, dict]], path: Path) -> None:
    """One figure: task progress per task (grouped bars, one per variant, 95 % CIs) and the
    language-following rate with the 20 % chance line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    variants = list(results)
    tasks = sorted({t for r in results.values() for t in r})
    fig, axes = plt.subplots(
        1,
        2,
        figsize=(3 + 1.6 * len(tasks) + 0.4 * len(variants), 3.6),
        gridspec_kw={"width_ratios": [len(tasks) + 1, 2]},
    )
    ax = axes[0]
    w = 0.8 / max(len(variants), 1)
    for j, v in enumerate(variants):
        xs = np.arange(len(tasks)) + (j - (len(variants) - 1) / 2) * w
        ys = [results[v].get(t, {}).get("progress", np.nan) for t in tasks]
        es = [results[v].get(t, {}).get("progress_ci95", 0.0) for t in tasks]
        ax.bar(xs, ys, w, yerr=es, capsize=2, label=v)
    ax.set_xticks(np.arange(len(tasks)), [t.replace("_", "\n") for t in tasks], fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("task progress (95% CI)")
    ax.legend(fontsize=7, ncol=2)
    ax = axes[1]
    follow = [results[v].get("language_following", {}) for v in variants]
    ys = [f.get("follow", np.nan) for f in follow]
    lo = [f.get("follow", 0) - f.get("follow_ci95", (0, 0))[0] for f in follow]
    hi = [f.get("follow_ci95", (0, 0))[1] - f.get("follow", 0) for f in follow]
    ax.bar(
        np.arange(len(variants)), ys, yerr=[lo, hi], capsize=3, color=[f"C{j}" for j in range(len(variants))]
    )
    ax.axhline(CHANCE_FOLLOW, color="k", ls="--", lw=1, label="chance")
    ax.set_xticks(np.arange(len(variants)), variants, rotation=30, ha="right", fontsize=7)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("language following (95% CI)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _fmt_ci(s: dict) -> str:
    return f"{s['progress']:.2f} ± {s['progress_ci95']:.2f}"


def beats(a: dict, b: dict) -> bool:
    """`a` beats `b` by more than the CIs: the intervals do not overlap."""
    return a["progress"] - a["progress_ci95"] > b["progress"] + b["progress_ci95"]


def write_report(run_dir: Path, preset, results: dict[str, dict[str, dict]], info: dict) -> Path:
    """report.md with the tables, the checks against random / chance, timings and the figures."""
    tasks = sorted({t for r in results.values() for t in r})
    lines = [
        f"# π0.5 in a box: preset `{preset.name}`",
        "",
        f"Run directory `{run_dir}`; {preset.eval_episodes} episodes per task on unseen scenes "
        f"(split `{preset.eval_split}`); {info.get('device', '')}.",
        "",
        "## Task progress (mean of points / max points, ± 95 % CI half-width)",
        "",
        "| variant | " + " | ".join(tasks) + " | language following (95 % CI) |",
        "|---|" + "---|" * (len(tasks) + 1),
    ]
    for v, r in results.items():
        lf = r.get("language_following")
        lf_s = (
            "–"
            if lf is None
            else f"{lf['follow']:.2f} [{lf['follow_ci95'][0]:.2f}, {lf['follow_ci95'][1]:.2f}]"
        )
        lines.append(
            f"| {v} | " + " | ".join(_fmt_ci(r[t]) if t in r else "–" for t in tasks) + f" | {lf_s} |"
        )
    lines += [
        "",
        "Success rate (Wilson 95 % CI):",
        "",
        "| variant | " + " | ".join(tasks) + " |",
        "|---|" + "---|" * len(tasks),
    ]
    for v, r in results.items():
        lines.append(
            f"| {v} | "
            + " | ".join(
                f"{r[t]['success']:.2f} [{r[t]['success_ci95'][0]:.2f}, {r[t]['success_ci95'][1]:.2f}]"
                if t in r
                else "–"
                for t in tasks
            )
            + " |"
        )
    main, rnd = results.get("pi05"), results.get("random")
    checks = {}
    if main and rnd:
        lines += ["", "## Checks", ""]
        for t in tasks:
            if t in main and t in rnd:
                ok = beats(main[t], rnd[t])
                checks[t] = ok
                lines.append(
                    f"- {t}: π0.5 {_fmt_ci(main[t])} vs random {_fmt_ci(rnd[t])}: "
                    f"{'beats random beyond the CIs' if ok else 'does NOT beat random beyond the CIs'}"
                )
        lf = main.get("language_following")
        if lf is not None and lf.get("subtask_names_prompt_item") is not None:
            lines.append(
                f"- language following, high level alone: the first decoded subtask names the prompt's "
                f"item in {lf['subtask_names_prompt_item']:.2f} of the episodes (the low level's first "
                f"pick: {lf['follow']:.2f})"
            )
        if lf is not None and lf.get("subtask_names_item_place") is not None:
            lines.append(
                f"- language following, high level grounding: the first decoded subtask names the slot "
                f"of the prompt's item in {lf['subtask_names_item_place']:.2f} of the episodes"
                + (
                    f" (always naming the most common slot: {lf['item_place_majority']:.2f})"
                    if lf.get("item_place_majority") is not None
                    else ""
                )
            )
        if lf is not None and "follow_given_pick_counts" in lf:
            k, m = lf["follow_given_pick_counts"]
            lo, hi = lf["follow_given_pick_ci95"]
            lines.append(
                f"- language following among the {m} episodes with a pick: {k} / {m} first picks are the "
                f"named item (95 % CI [{lo:.2f}, {hi:.2f}]; a random pick: {CHANCE_FOLLOW:.2f}); "
                f"{lf['picked']:.2f} of the episodes picked anything"
            )
        repeats = {t: main[t]["subtask_repeats"] for t in tasks if "subtask_repeats" in main.get(t, {})}
        if repeats:
            lines.append(
                "- decoded subtasks the same as the call before (a draft from it is right: "
                "`pi05.infer(draft=...)`, one backbone pass): "
                + ", ".join(f"{t} {v:.2f}" for t, v in repeats.items())
            )
        if lf is not None:
            ok = lf["follow_ci95"][0] > CHANCE_FOLLOW
            checks["language_following_above_chance"] = ok
            lines.append(
                f"- language following {lf['follow']:.2f} (95 % CI [{lf['follow_ci95'][0]:.2f}, "
                f"{lf['follow_ci95'][1]:.2f}]) vs chance {CHANCE_FOLLOW:.2f}: "
                f"{'above' if ok else 'NOT above'} chance"
            )
    paired, comps = experiment_paired.paired_lines(results, tasks)
    lines += paired
    lines += grasp_lines(results, tasks)
    if info.get("subtasks"):
        lines += ["", "## Decoded subtasks (hierarchical inference, first episodes, first calls)", ""]
        for t, subs in info["subtasks"].items():
            lines.append(f"- {t}: " + " → ".join(f"“{s}”" for s in subs))
    lines += ["", "## Stages", "", "| stage | seconds | notes |", "|---|---|---|"]
    for name, st in info.get("stages", {}).items():
        lines.append(f"| {name} | {st.get('seconds', float('nan')):.0f} | {st.get('notes', '')} |")
    lines += ["", "![comparison](figures/comparison.png)", ""]
    for name in ("pretrain", "posttrain"):
        if (run_dir / "figures" / f"loss_{name}.png").exists():
            lines.append(f"![{name} loss](figures/loss_{name}.png)")
    if info.get("video"):
        lines += ["", f"Rollout video: [{Path(info['video']).name}]({Path(info['video']).name})"]
    path = run_dir / "report.md"
    path.write_text("\n".join(lines) + "\n")
    (run_dir / "results.json").write_text(
        json.dumps(
            {"results": results, "checks": checks, "paired": comps, "info": info}, indent=1, default=str
        )
    )
    return path


def grasp_lines(results: dict[str, dict[str, dict]], tasks: list[str]) -> list[str]:
    """The report's diagnostics table: per variant and task, the share of episodes that picked
    anything, grasps on nothing per episode, the share of episodes that grasped on nothing before their
    first pick and (hierarchical inference) the share of calls whose decoded subtask asked to place an
    item while the hand held none."""
    rows = []
    for v, r in results.items():
        cells = []
        for t in tasks:
            m = r.get(t, {})
            if "missed_grasps" not in m:
                cells.append("–")
                continue
            cell = f"{m['picked']:.2f} / {m['missed_grasps']:.1f} / {m['missed_before_pick']:.2f}"
            if "place_while_empty_calls" in m:
                cell += f" / {m['place_while_empty_calls']:.2f}"
            cells.append(cell)
        if any(c != "–" for c in cells):
            rows.append(f"| {v} | " + " | ".join(cells) + " |")
    if not rows:
        return []
    return [
        "",
        "## Grasps and subtasks (diagnostics)",
        "",
        "Per task: episodes that picked anything / grasps on nothing per episode / episodes that grasped "
        "on nothing before their first pick / (hierarchical inference) calls whose decoded subtask asked to "
        "place an item while the hand held none.",
        "",
        "| variant | " + " | ".join(tasks) + " |",
        "|---|" + "---|" * len(tasks),
        *rows,
    ]


def device_string() -> str:
    import os
    import platform

    d = jax.devices()[0]
    return f"{d.platform.upper()} ({d.device_kind}), {os.cpu_count()} CPU cores, {platform.machine()}"
