"""`SceneTokenize`: a robot example whose FAST targets do not fit trains the flow loss only, counted."""

from __future__ import annotations

import dataclasses
import threading

import numpy as np
import pytest

from pi05.data.episodes import DataError
from pi05.prompt import PromptConfig, PromptLayout
from pi05.text import default
from recipes.experiment_train import FlowOnlyCounter, SceneTokenize


class _Fast:
    """A stand-in FAST tokenizer: `n` ids per chunk."""

    def __init__(self, n: int):
        self.n = n

    def encode(self, chunks):
        return [list(range(1, self.n + 1)) for _ in chunks]


def _example(kind="MM", source="MM-laundry_in_basket"):
    return {
        "kind": kind,
        "source": source,
        "where": source,
        "prompt": "put the blue towel in the laundry basket",
        "state": np.zeros(12, np.float32),
        "state_mask": np.ones(12, bool),
        "embodiment": "tiago",
        "actions": np.zeros((10, 12), np.float32),
        "action_mask": np.ones(12, bool),
    }


def _tok(n_fast: int, max_len: int = 72, counter=None):
    layout = PromptLayout(default(), PromptConfig.small(max_len=max_len, state_bins=32))
    kw = {} if counter is None else {"flow_only": counter}
    return SceneTokenize(layout, fast=_Fast(n_fast), control_in_prompt=False, **kw)


def test_fast_targets_that_fit_are_kept_and_not_counted():
    t = _tok(8, max_len=96)  # the example's TIAGo prompt and 12-dim state take ~63 tokens
    out = t(_example(), np.random.default_rng(0))
    assert out["token_loss_mask"].sum() > 8  # the FAST ids and the closing tokens
    assert t.flow_only.counts() == {}


def test_too_long_fast_targets_fall_back_to_flow_only_and_are_counted():
    t = _tok(200)
    out = t(_example(), np.random.default_rng(0))
    assert out["token_loss_mask"].sum() == 0 and out["token_mask"].sum() > 0
    t(_example(source="VI-laundry_in_basket"), np.random.default_rng(1))
    t(_example(), np.random.default_rng(2))
    assert t.flow_only.counts() == {"MM-laundry_in_basket": 2, "VI-laundry_in_basket": 1}


def test_hl_examples_that_do_not_fit_still_raise():
    t = _tok(200, max_len=8)
    ex = {**_example(kind="HL", source="HL-laundry_in_basket"), "target": "go to the blue towel"}
    with pytest.raises(DataError):
        t(ex, np.random.default_rng(0))
    assert t.flow_only.counts() == {}


def test_counter_is_thread_safe():
    c = FlowOnlyCounter()
    threads = [threading.Thread(target=lambda: [c.add("a") for _ in range(2000)]) for _ in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert c.counts() == {"a": 8000}


def test_state_dropout_leaves_the_state_out_of_that_share_of_prompts():
    base = _tok(8, max_len=96)
    ex = _example()
    ex["state"] = np.linspace(-0.9, 0.9, 12).astype(np.float32)  # 12 distinct state bins
    with_state = base(ex, np.random.default_rng(0))["token_mask"].sum()
    without = dataclasses.replace(base, state_in_prompt=False)(ex, np.random.default_rng(0))[
        "token_mask"
    ].sum()
    assert with_state > without
    half = dataclasses.replace(base, state_dropout=0.5)
    lengths = [half(ex, np.random.default_rng(i))["token_mask"].sum() for i in range(400)]
    dropped = np.mean([n == without for n in lengths])
    assert set(lengths) == {with_state, without} and 0.4 < dropped < 0.6
    with pytest.raises(ValueError, match="state_dropout"):
        dataclasses.replace(base, state_dropout=1.0)


def test_state_tasks_keep_their_state_when_the_prompt_leaves_it_out():
    from recipes import experiment
    from recipes.experiment_data import source_task

    off = dataclasses.replace(_tok(8, max_len=96), state_in_prompt=False, state_tasks=("items_in_drawer",))
    lengths = {}
    for source in (
        "CE-items_in_drawer",
        "HL-items_in_drawer",
        "ME-dishes_in_sink-open",
        "VI-items_in_drawer",
    ):
        ex = _example(kind=source.split("-")[0], source=source)
        ex["state"] = np.linspace(-0.9, 0.9, 12).astype(np.float32)
        if ex["kind"] == "HL":
            ex["target"] = "open the drawer"
        lengths[source] = int(off(ex, np.random.default_rng(0))["token_mask"].sum())
    on = dataclasses.replace(off, state_in_prompt=True, state_tasks=())
    ex = _example(kind="CE", source="CE-items_in_drawer")
    ex["state"] = np.linspace(-0.9, 0.9, 12).astype(np.float32)
    assert lengths["CE-items_in_drawer"] == int(on(ex, np.random.default_rng(0))["token_mask"].sum())
    ex["source"] = "CE-dishes_in_sink"
    assert int(off(ex, np.random.default_rng(0))["token_mask"].sum()) < lengths["CE-items_in_drawer"]
    hl = _example(kind="HL", source="HL-dishes_in_sink")
    hl["state"], hl["target"] = np.linspace(-0.9, 0.9, 12).astype(np.float32), "open the drawer"
    assert int(off(hl, np.random.default_rng(0))["token_mask"].sum()) < lengths["HL-items_in_drawer"]
    assert source_task("ME-dishes_in_sink-open") == "dishes_in_sink" and source_task(None) is None
    # the preset: π0.5's stages keep the drawer's state, π0's never writes state into a prompt
    p = dataclasses.replace(experiment.preset("tiny"), proprio=False, proprio_tasks=("items_in_drawer",))
    post = experiment._stage_for(experiment.variant("pi05"), "posttrain", p)
    assert post.state_in_prompt is False and post.state_tasks == ("items_in_drawer",)
    assert experiment._stage_for(experiment.variant("pi0"), "pi0", p).state_tasks == ()
    assert p.state_in_prompt_for("items_in_drawer") and not p.state_in_prompt_for("dishes_in_sink")
    with pytest.raises(ValueError, match=r"Preset\.proprio_tasks"):
        dataclasses.replace(p, proprio_tasks=("no_such_task",))


def test_state_dims_show_only_the_chosen_dims_in_the_prompt():
    from pi05.prompt import discretize_state

    base = _tok(8, max_len=96)
    ex = _example()
    ex["state"] = np.linspace(-0.9, 0.9, 12).astype(np.float32)  # 12 distinct state bins
    bins = discretize_state(ex["state"], 32)

    def text(tok):
        out = tok(ex, np.random.default_rng(0))
        prompt = out["token_mask"] & ~out["token_ar_mask"]  # the prefix: no FAST ids
        return base.layout.text.decode(out["tokens"][prompt].tolist())

    full, last = text(base), text(dataclasses.replace(base, state_dims=(-1,)))
    assert f"State: {' '.join(map(str, bins))};" in full
    assert f"State: {bins[-1]};" in last  # the last real dim (the gripper in the simulated robots) alone
    assert f"State: {bins[0]} {bins[-1]};" in text(dataclasses.replace(base, state_dims=(0, -1)))
    with pytest.raises(DataError, match=r"state_dims.*out of range for a state of 12 dims"):
        dataclasses.replace(base, state_dims=(12,))(ex, np.random.default_rng(0))
    for bad in [(), (1, 1), (0.5,), [0], (True,), 3]:
        with pytest.raises(ValueError, match=r"Tokenize\.state_dims"):
            dataclasses.replace(base, state_dims=bad)


def test_text_dropout_hides_the_text_from_the_expert_only():
    layout = PromptLayout(default(), PromptConfig.small(max_len=96, state_bins=32))
    keep = SceneTokenize(layout, fast=_Fast(8), control_in_prompt=False)
    always = dataclasses.replace(keep, text_dropout=0.999)
    a = keep(_example(), np.random.default_rng(0))
    b = always(_example(), np.random.default_rng(0))
    assert a["token_expert_mask"].any() and not b["token_expert_mask"].any()
    for k in ("tokens", "token_mask", "token_loss_mask"):  # the backbone's view and targets unchanged
        np.testing.assert_array_equal(a[k], b[k])
    rng = np.random.default_rng(1)
    some = dataclasses.replace(keep, text_dropout=0.3)
    share = np.mean([not some(_example(), rng)["token_expert_mask"].any() for _ in range(400)])
    assert 0.22 < share < 0.38  # drawn once per example, not twice
