"""The evaluation's policy diagnostics (`recipes.experiment_diagnostics`) on recorded calls."""

from __future__ import annotations

from types import SimpleNamespace

from recipes import experiment_diagnostics


def test_subtask_names_prompt_item():
    pol = SimpleNamespace(
        subtasks=[["pick up the red cup", "pick up the blue plate", "open the drawer"], ["later call"] * 3],
        prompts=[["put the red cup in the sink", "put the red plate in the sink", "put the blue plate in x"]]
        * 2,
    )
    assert experiment_diagnostics.subtask_names_prompt_item(pol) == 1 / 3  # type: ignore[arg-type]
    assert experiment_diagnostics.subtask_names_prompt_item(SimpleNamespace(subtasks=[], prompts=[])) is None  # type: ignore[arg-type]


def test_subtask_repeats_counts_calls_that_repeat_the_previous_subtask():
    ids = [[(1, 2), (5,)], [(1, 2), (6,)], [(1, 3), (6,)]]  # per call, per episode
    assert experiment_diagnostics.subtask_repeats(SimpleNamespace(subtask_ids=ids)) == 2 / 4  # type: ignore[arg-type]
    assert experiment_diagnostics.subtask_repeats(SimpleNamespace(subtask_ids=ids[:1])) is None  # type: ignore[arg-type]
