"""Diagnostics of a trained policy's evaluation calls (`experiment_eval.VLAPolicy`'s records): does the
high level follow the prompt, name the item's slot, ask to place with an empty hand, repeat its subtask
from call to call. Each returns None when the policy did not record what it needs."""

from __future__ import annotations

import itertools
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from recipes.experiment_eval import VLAPolicy


def subtask_names_prompt_item(policy: VLAPolicy) -> float | None:
    """Share of episodes whose first decoded subtask ("pick up the red cup") names an item that their
    prompt names ("put the red cup in the sink"): how often the high level follows the prompt, apart
    from the low level. None without hierarchical calls."""
    from embodiments.sim.experts import pick_item

    if not policy.subtasks:
        return None
    hits = []
    for sub, prompt in zip(policy.subtasks[0], policy.prompts[0], strict=True):
        item = pick_item(sub.strip())
        hits.append(bool(item) and item in prompt)
    return float(np.mean(hits))


def subtask_names_item_place(policy: VLAPolicy) -> float | None:
    """With `subtask_where`: share of episodes whose first decoded subtask ends in the words of the
    slot where the prompt's item is ("... back left"), i.e. the high level found the item in the
    image. None without hierarchical calls or without `subtask_where`."""
    if not policy.subtasks or not policy.places:
        return None
    pairs = zip(policy.subtasks[0], policy.places[0], strict=True)
    hits = [sub.strip().endswith(" " + place) for sub, place in pairs]
    return float(np.mean(hits))


def item_place_majority(policy: VLAPolicy) -> float | None:
    """With `subtask_where`: the share of episodes whose named item sits in this evaluation's most
    common slot, i.e. what a high level that always names that slot would get against
    `subtask_names_item_place` (the eval scenes name the farthest item, so the back row dominates)."""
    if not policy.places:
        return None
    _, counts = np.unique(np.asarray(policy.places[0]), return_counts=True)
    return float(counts.max() / counts.sum())


def place_while_empty(policy: VLAPolicy) -> dict[str, float] | None:
    """How often the high level asks to place an item ("put the ... in ...") while the hand holds
    nothing: the share of (episode, call) pairs and of episodes with at least one such call. The low level
    then carries nothing to the goal. None without decoded subtasks recorded with the sim state."""
    if policy.mode != "hierarchical" or not policy.subtasks or len(policy.holding) != len(policy.subtasks):
        return None
    place = np.array([[s.startswith("put ") for s in call] for call in policy.subtasks])  # (calls, b)
    empty = place & ~np.stack(policy.holding)
    return {
        "place_while_empty_calls": float(empty.mean()),
        "place_while_empty_episodes": float(empty.any(0).mean()),
    }


def subtask_repeats(policy: VLAPolicy) -> float | None:
    """Share of an episode's decoding calls after its first whose subtask tokens (up to EOS) are the
    previous call's: how often the previous subtask as a draft (`pi05.infer(draft=...)`) would be right,
    one backbone pass instead of one per token. None without two hierarchical calls."""
    if len(policy.subtask_ids) < 2:
        return None
    ids = policy.subtask_ids
    same = [a == b for prev, cur in itertools.pairwise(ids) for a, b in zip(prev, cur, strict=True)]
    return float(np.mean(same))
