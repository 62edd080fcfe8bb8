"""Pick subtasks that name the item's counter slot (`Preset.subtask_where`): labels, WD, metrics."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest

from embodiments.sim import experts
from embodiments.sim.tasks import SLOT_X, SLOT_Y, _slots
from recipes import experiment, experiment_control, experiment_data, experiment_eval


def test_where_words_name_every_slot_once():
    words = [experts.where_words(xy) for xy in _slots()]
    assert len(set(words)) == 9  # nine slots, nine names
    assert experts.where_words((SLOT_X[0], SLOT_Y[0])) == "front right"  # nearest the robot, its right
    assert experts.where_words((SLOT_X[2], SLOT_Y[2])) == "back left"
    # The scene jitters items by at most 1.5 cm: the words stay the slot's.
    rng = np.random.default_rng(0)
    for xy, w in zip(_slots(), words, strict=True):
        for d in rng.uniform(-0.015, 0.015, (20, 2)):
            assert experts.where_words(xy + d) == w
    with pytest.raises(ValueError, match="finite"):
        experts.where_words((np.nan, 0.0))


def test_pick_item_strips_the_place():
    assert experts.pick_item("pick up the red cup back left") == "red cup"
    assert experts.pick_item("pick up the red cup") == "red cup"
    assert experts.pick_item("pick up the left") == "left"  # too short to carry a place
    assert experts.pick_item("put the red cup in the sink") is None


def test_demo_labels_name_the_picked_items_start_slot():
    p = dataclasses.replace(experiment.preset("tiny"), subtask_where=("language_following",))
    task = p.make_task("language_following")
    assert task.config.subtask_where
    eps, initial = experiment_control.generate_demos(task, 2, seed=3)
    xy0 = np.asarray(initial.data.xpos)[:, task.item_body, :2]
    for i, ep in enumerate(eps):
        picks = [s for s in ep["subtask"] if s.startswith(experts.PICK_TEXT)]
        assert picks, "the expert picks the named item"
        target = int(np.asarray(initial.target)[i])
        place = experts.where_words(xy0[i, target])
        name = task.describe(initial.layout.item_category[i, target], initial.layout.item_colour[i, target])
        assert picks[0] == f"{experts.PICK_TEXT}{name} {place}"
    # Without the option the labels are as before.
    plain = experiment.preset("tiny").make_task("language_following")
    eps, _ = experiment_control.generate_demos(plain, 1, seed=3)
    assert all(experts.pick_item(s) == s[len(experts.PICK_TEXT) :] for s in eps[0]["subtask"] if "pick" in s)


def test_subtask_text_needs_the_items_place():
    task = dataclasses.replace(experiment.preset("tiny"), subtask_where=("dishes_in_sink",)).make_task(
        "dishes_in_sink"
    )
    layout = SimpleNamespace(item_category=np.array([0]), item_colour=np.array([0]))
    with pytest.raises(ValueError, match="item_xy"):
        experts.subtask_text(task, experts.PICK, 0, layout)
    # Places only on picks.
    assert experts.subtask_text(task, experts.PLACE, 0, layout, (0.6, 0.12)).endswith("in the sink")


def test_web_items_ask_where_unique_visible_items_are():
    img = np.zeros((16, 16, 3), np.uint8)
    names = ["red cup", "blue bowl", "red cup", "green plate"]
    boxes = np.array([[0.1, 0.6, 0.3, 0.8], [0.5, 0.1, 0.7, 0.3], [0.2, 0.2, 0.3, 0.3], [np.nan] * 4])
    places = ["back left", "front right", "middle middle", "front left"]
    items = experiment_data.web_items(img, names, boxes, "x", places)
    where = {it["prompt"]: it["target"] for it in items if it["prompt"].startswith("where")}
    # The two red cups are ambiguous, the plate is out of view: only the bowl is asked about.
    assert where == {"where is the blue bowl?": "front right"}
    plain = experiment_data.web_items(img, names, boxes, "x")
    assert not any(it["prompt"].startswith("where") for it in plain)


def test_place_metric_and_preset_checks():
    pol = SimpleNamespace(
        subtasks=[["pick up the red cup back left", "pick up the red cup front left", "done"]],
        places=[["back left", "back left", "middle right"]],
    )
    assert experiment_eval.subtask_names_item_place(pol) == pytest.approx(1 / 3)  # type: ignore[arg-type]
    assert experiment_eval.item_place_majority(pol) == pytest.approx(2 / 3)  # type: ignore[arg-type]
    assert experiment_eval.subtask_names_item_place(SimpleNamespace(subtasks=[["a"]], places=[])) is None  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="subtask_where"):
        dataclasses.replace(experiment.preset("tiny"), subtask_where=("laundry_in_basket",))
    p = dataclasses.replace(experiment.preset("tiny"), subtask_where=("dishes_in_sink",))
    assert experiment.Preset.from_dict(dataclasses.asdict(p)) == p
