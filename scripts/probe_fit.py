"""Does a main-job model fit its own training frames, and where does it go on unseen scenes?

    python scripts/probe_fit.py RUN_DIR [--every 8] [--episodes 6]
    python scripts/probe_fit.py RUN_DIR --rollout laundry_in_basket [--steps 160] [--scenes 8]

Fit (default): for every task of a `pi05 run` directory, the post-trained π0.5 predicts the action chunk
(hierarchical inference, as at rollout) on every `--every`-th frame of the first `--episodes` demos.
It prints the mean absolute error of the first two actions per action dim next to the error of
predicting the mean chunk of those frames (in the same units: joint dims chunk-relative). A model whose
error is near the mean chunk's has not learnt the task even on its training data (a data / weight /
capacity problem); one that fits its training frames but fails on unseen scenes does not generalise.
It also prints, per subtask kind, how often the decoded subtask is the frame's label and what the high
level says instead.

Rollout (`--rollout TASK`): unseen scenes (the report's split and seed), printing every 20 control
steps the distance from the robot to what it should reach first (the TIAGo's base to the laundry item,
the Panda's hand to the drawer handle or, in `language_following`, to the named item), and the decoded
subtasks; at the end, for the episodes that closed the gripper on nothing before any pick, where the
hand was at the first such grasp (xy distance to the nearest item, height above it), and how often the
high level asked to place an item while the hand held none.
"""

from __future__ import annotations

import argparse
import collections
from pathlib import Path

import numpy as np


def _policy(p, model, layout, stats, task, chunk=None):
    from recipes import experiment_eval

    return experiment_eval.VLAPolicy(
        model,
        layout,
        stats,
        task,
        mode="hierarchical",
        state_in_prompt=p.state_in_prompt_for(task.config.name),
        preset=p,
        chunk=chunk,
    )


def fit(run: Path, every: int, episodes: int, batch: int = 32) -> None:
    import json

    import jax

    from pi05.data import EpisodeDir
    from pi05.data.episodes import chunk_actions
    from recipes import experiment_latency

    p, model, layout, stats = experiment_latency.load_run(run)
    meta = json.loads((run / "data" / "meta.json").read_text())
    np.set_printoptions(precision=3, suppress=True)
    for name, info in meta["tasks"].items():
        task = p.make_task(name)
        pol = _policy(p, model, layout, stats, task, chunk=p.action_horizon)
        eps = EpisodeDir(run / "data" / f"{info['kind']}-{name}")
        imgs, states, prompts, truth, labels = {c: [] for c in task.cameras}, [], [], [], []
        for i in range(min(episodes, len(eps))):
            ep = eps[i]
            for t in range(0, ep.length, every):
                for c in task.cameras:
                    imgs[c].append(ep.images[c][t].astype(np.float32) / 127.5 - 1.0)
                states.append(ep.state[t])
                prompts.append(ep.prompt)
                truth.append(chunk_actions(ep.actions, t, p.action_horizon)[0])
                labels.append((ep.subtasks or [""] * ep.length)[t])
        st, gt = np.stack(states).astype(np.float32), np.stack(truth).astype(np.float32)
        pred, decoded = [], []
        for s in range(0, len(st), batch):
            n = min(batch, len(st) - s)
            pad = lambda x, n=n: np.concatenate([x, np.repeat(x[-1:], batch - n, 0)])  # one compiled shape
            obs = {
                "images": {c: pad(np.stack(v[s : s + n])) for c, v in imgs.items()},
                "state": pad(st[s : s + n]),
                "prompt": prompts[s : s + n] + [prompts[s + n - 1]] * (batch - n),
            }
            pred.append(np.asarray(pol(obs, jax.random.key(s)))[:n])
            decoded += [d.strip() for d in pol.subtasks[-1][:n]]
        err = np.abs(np.concatenate(pred) - gt)[:, :2].mean((0, 1))
        rel = gt.copy()
        rel[..., pol.rel] -= st[:, None, pol.rel]
        base = np.abs(rel - rel.mean(0, keepdims=True))[:, :2].mean((0, 1))
        hits = sum(d == g for d, g in zip(decoded, labels, strict=True))
        print(f"{name}: {len(st)} frames, decoded subtask = label in {hits}")
        # Per subtask kind (the label's first words: "pick up", "put", "open the drawer", ...): how
        # often the high level decodes the label, and what it says instead.
        kind = lambda text: (
            text if "drawer" in text and not text.startswith("put") else " ".join(text.split()[:2])
        )
        for k in sorted({kind(g) for g in labels}):
            pairs = [(g, d) for g, d in zip(labels, decoded, strict=True) if kind(g) == k]
            wrong = collections.Counter(kind(d) for g, d in pairs if d != g)
            right = sum(g == d for g, d in pairs)
            print(
                f"  {k!r}: {right}/{len(pairs)} decoded as labelled; otherwise {dict(wrong.most_common(3))}"
            )
        print(f"  |model - demo| per dim: {err}")
        print(f"  |mean chunk - demo|:    {base}")


def rollout(run: Path, name: str, steps: int, scenes: int) -> None:
    import jax

    from embodiments.sim import host
    from recipes import experiment_eval, experiment_latency

    p, model, layout, stats = experiment_latency.load_run(run)
    task = p.make_task(name, split=p.eval_split)
    pol = _policy(p, model, layout, stats, task)
    keys = jax.random.split(jax.random.key(p.seed + 12345), scenes)
    sim = host.HostSim(task)
    state = sim.reset(keys)
    lay, _, target = jax.vmap(task.initial)(keys)
    prompts = [
        task.prompt(jax.tree.map(lambda x, i=i: np.asarray(x[i]), lay), int(target[i])) for i in range(scenes)
    ]
    observe = jax.jit(task.observe_batch)
    np.set_printoptions(precision=2, suppress=True)
    miss_xy, miss_z, miss_step = (np.full(scenes, np.nan) for _ in range(3))
    for c in range(-(-steps // p.execute)):
        chunk = np.asarray(pol({**observe(state), "prompt": prompts, "sim": state}, jax.random.key(c)))
        for j in range(p.execute):
            before = np.asarray(state.missed_before_pick)
            site = np.asarray(state.data.site_xpos)[:, task.site]
            items = np.asarray(state.data.xpos)[:, task.item_body]
            state = sim.step(state, chunk[:, j])
            first = (np.asarray(state.missed_before_pick) > before) & np.isnan(miss_step)
            if first.any() and items.shape[1]:  # where the hand was when it first grasped on nothing
                xy = np.linalg.norm(items[..., :2] - site[:, None, :2], axis=-1)
                near = xy.argmin(-1)
                rows = np.arange(scenes)
                miss_xy[first] = xy[rows, near][first]
                miss_z[first] = (site[:, 2] - items[rows, near, 2])[first]
                miss_step[first] = c * p.execute + j
        if (c * p.execute) % 20 == 0:
            d = state.data
            if task.robot.holonomic_base:
                item = np.asarray(d.xpos)[:, task.item_body[0], :2]
                what, dist = (
                    "base-item",
                    np.linalg.norm(item - np.asarray(d.qpos)[:, task.base_qadr[:2]], axis=-1),
                )
            elif task.drawer:
                what = "hand-handle"
                dist = np.linalg.norm(
                    np.asarray(d.site_xpos)[:, task.site] - np.asarray(d.site_xpos)[:, task.handle_site],
                    axis=-1,
                )
            else:
                item = np.asarray(d.xpos)[:, task.item_body]
                per_item = np.linalg.norm(item - np.asarray(d.site_xpos)[:, task.site][:, None], axis=-1)
                dist, what = per_item.min(-1), "hand-nearest item"
                if name == "language_following":  # the named item, and whether it is the nearest one
                    tgt = np.asarray(target)
                    dist = per_item[np.arange(scenes), tgt]
                    what = f"hand-named item (nearest is named: {(per_item.argmin(-1) == tgt).astype(int)})"
            print(f"step {(c + 1) * p.execute:4d} {what} (m): {dist}  subtasks: {pol.subtasks[-1][:3]}")
    print("picked:", np.asarray(state.picked).any(-1), "opened:", np.asarray(state.opened))
    missed = ~np.isnan(miss_step)
    print(f"grasped on nothing before any pick: {int(missed.sum())} / {scenes} episodes")
    if missed.any():
        print("  at control step", miss_step[missed].astype(int))
        print("  hand to the nearest item in xy (cm)", np.round(100 * miss_xy[missed]).astype(int))
        print("  hand above that item (cm)", np.round(100 * miss_z[missed]).astype(int))
        print(
            f"  median: {100 * np.median(miss_xy[missed]):.0f} cm off in xy, "
            f"{100 * np.median(miss_z[missed]):.0f} cm above; within the grasp's 4 cm in xy: "
            f"{int((miss_xy[missed] < 0.04).sum())}"
        )
    empty = experiment_eval.place_while_empty(pol)
    if empty is not None:
        print(
            f"high level asked to place an item while the hand held none: in "
            f"{empty['place_while_empty_episodes']:.2f} of the episodes, "
            f"{empty['place_while_empty_calls']:.2f} of the calls"
        )
    if name == "language_following":
        print("first pick is the named item:", np.asarray(state.first_picked) == np.asarray(target))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("run", type=Path)
    ap.add_argument("--every", type=int, default=8, help="fit: every n-th frame of a demo")
    ap.add_argument("--episodes", type=int, default=6, help="fit: demos per task")
    ap.add_argument("--rollout", default=None, help="a task: roll out on unseen scenes instead")
    ap.add_argument("--steps", type=int, default=160)
    ap.add_argument("--scenes", type=int, default=8)
    a = ap.parse_args()
    if a.rollout:
        rollout(a.run, a.rollout, a.steps, a.scenes)
    else:
        fit(a.run, a.every, a.episodes)


if __name__ == "__main__":
    main()
