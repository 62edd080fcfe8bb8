"""Demonstrations from the scripted experts: images, state, actions, prompt and subtask per step.

Runs on the C MuJoCo backend (`host.HostSim`), the fast path on a CPU; the task logic, images and
expert are the same JAX functions the MJX loop uses.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import numpy as np
from jaxtyping import Array

from embodiments.sim import experts, host, household
from embodiments.sim.tasks import State, Task


def generate(
    task_name: str, n: int, *, seed: int = 0, split: str = "train", image_size: int = 32
) -> list[dict]:
    """`n` joint-space expert episodes of the named household task as numpy dicts (`rollout`)."""
    task = household.make(task_name, split=split, image_size=image_size)
    return rollout(task, n, seed=seed, expert=experts.expert(task))[0]


def rollout(
    task: Task,
    n: int,
    *,
    seed: int,
    expert: Callable[[State], tuple[Array, Array, Array]],
    target: np.ndarray | None = None,
    scene_repeats: int = 1,
    perturb: Callable[[int, np.ndarray, State], np.ndarray] | None = None,
) -> tuple[list[dict], State]:
    """`n` episodes of `expert` (one state -> action, subtask kind, item) and the initial states.

    The expert is a parameter because callers act in different control modes (the main job's
    end-effector Panda acts in grasp-site targets); `target` [n] replaces the named item of each
    scene (the main job names a random one in its `language_following` demos). `scene_repeats` records
    each of `n // scene_repeats` scenes that many times in a row (episodes `r * i ... r * i + r - 1`
    share one layout and start), e.g. each naming a different item through `target`.
    `perturb(t, actions, state)` (step, `[n, A]`, the state they act in -> `[n, A]`) changes what the
    simulator executes while the expert's own actions are recorded (DART-style noise injection: the
    demos then visit states off the expert's path, labelled with its correction from there).
    Each episode: `images` {camera: uint8 [T, H, W, 3]}, `state` [T, S], `actions` [T, A], `prompt`,
    `subtask` (T strings), `embodiment`, `points`, `max_points`, `success`.
    """
    sim = host.HostSim(task)
    act = jax.jit(jax.vmap(expert))
    observe = jax.jit(task.observe_batch)
    if scene_repeats < 1 or n % scene_repeats:
        raise ValueError(
            f"rollout scene_repeats: expected an integer >= 1 dividing n={n}, got {scene_repeats}"
        )
    keys = jax.random.split(jax.random.key(seed), n // scene_repeats)
    state = sim.reset(jax.numpy.repeat(keys, scene_repeats, axis=0))
    if target is not None:
        if target.shape != (n,):
            raise ValueError(f"rollout target: expected shape ({n},), got {target.shape}")
        state = dataclasses.replace(state, target=np.asarray(target, np.int32))
    initial = state
    # Where each item starts: a pick names the slot the item sits in until it is picked (also in the
    # one-step relabel after a place, when the item is already in the sink).
    item_xy = np.asarray(state.data.xpos)[:, task.item_body, :2]
    frames, states, actions, kinds, items = [], [], [], [], []
    for _ in range(task.config.horizon):
        obs = jax.tree.map(np.asarray, observe(state))
        action, kind, item = jax.tree.map(np.asarray, act(state))
        frames.append({k: ((v + 1.0) * 127.5).round().astype(np.uint8) for k, v in obs["images"].items()})
        states.append(obs["state"])
        actions.append(action)
        kinds.append(kind)
        items.append(item)
        state = sim.step(state, action if perturb is None else perturb(len(actions) - 1, action, state))
    rubric = jax.tree.map(np.asarray, jax.vmap(task.rubric)(state))
    episodes = []
    for i in range(n):
        layout = jax.tree.map(lambda x, i=i: x[i], state.layout)
        episodes.append(
            {
                "images": {c: np.stack([f[c][i] for f in frames]) for c in task.cameras},
                "state": np.stack([s[i] for s in states]),
                "actions": np.stack([a[i] for a in actions]),
                "prompt": task.prompt(layout, int(state.target[i])),
                "subtask": [
                    experts.subtask_text(task, k[i], it[i], layout, item_xy[i, it[i]])
                    for k, it in zip(kinds, items, strict=True)
                ],
                "embodiment": task.robot.name,
                "points": float(rubric["points"][i]),
                "max_points": float(rubric["max_points"][i]),
                "success": bool(rubric["success"][i]),
            }
        )
    return episodes, initial
