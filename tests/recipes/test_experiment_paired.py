"""Paired comparisons over the same unseen scenes (`recipes.experiment_paired`)."""

from __future__ import annotations

import numpy as np
import pytest

from recipes import experiment_paired as ep


def _res(**per_task):
    return {t: {"progress_per_episode": list(map(float, v))} for t, v in per_task.items()}


def test_identical_variants_tie_with_a_zero_interval():
    a = _res(x=[0.0, 0.5, 1.0, 0.25], y=[1.0, 0.0])
    c = ep.paired_difference(a, a)
    assert c["mean"] == {"diff": 0.0, "ci95": [0.0, 0.0]} and c["verdict"] == "tie"
    assert c["tasks"]["x"]["wins"] == c["tasks"]["x"]["losses"] == 0 and c["tasks"]["y"]["n"] == 2


def test_a_constant_lead_is_ahead_and_the_reverse_behind():
    rng = np.random.default_rng(1)
    base = rng.uniform(0, 0.5, size=32)
    a, b = _res(x=base + 0.25), _res(x=base)
    ab, ba = ep.paired_difference(a, b), ep.paired_difference(b, a)
    assert ab["tasks"]["x"]["diff"] == pytest.approx(0.25) and ab["verdict"] == "ahead"
    assert ab["tasks"]["x"]["ci95"] == pytest.approx([0.25, 0.25]) and ab["tasks"]["x"]["wins"] == 32
    assert ba["verdict"] == "behind" and ba["mean"]["diff"] == pytest.approx(-0.25)


def test_pairing_beats_the_unpaired_intervals():
    # Two variants with wide per-episode spreads that differ by a little on every scene: their own CIs
    # overlap, the paired difference does not straddle zero.
    rng = np.random.default_rng(0)
    base = rng.uniform(0, 1, size=64)
    lead = np.clip(base + rng.uniform(0.02, 0.08, size=64), 0, 1)
    c = ep.paired_difference(_res(x=lead), _res(x=base))
    assert c["verdict"] == "ahead"
    half = 1.96 * base.std(ddof=1) / np.sqrt(base.size)
    assert lead.mean() - half < base.mean() + half  # the unpaired intervals overlap
    lo, hi = c["mean"]["ci95"]
    assert lo <= c["mean"]["diff"] <= hi


def test_mixed_results_give_a_tie_and_the_mean_averages_tasks():
    a, b = _res(x=[1, 0, 1, 0, 1, 0], y=[0.5] * 6), _res(x=[0, 1, 0, 1, 0, 1], y=[0.0] * 6)
    c = ep.paired_difference(a, b)
    assert c["tasks"]["x"]["diff"] == 0.0 and c["tasks"]["x"]["wins"] == c["tasks"]["x"]["losses"] == 3
    # The mean over tasks averages x's 0 and y's +0.5; x's ±1 per scene keeps its CI across 0.
    assert c["mean"]["diff"] == pytest.approx(0.25) and c["verdict"] == "tie"
    assert c["tasks"]["y"]["ci95"] == pytest.approx([0.5, 0.5])
    only_y = ep.paired_difference(a, b, tasks=["y"])
    assert only_y["verdict"] == "ahead" and set(only_y["tasks"]) == {"y"}


def test_bad_inputs_name_the_field():
    a = _res(x=[0.0, 1.0])
    with pytest.raises(ValueError, match="same scenes"):
        ep.paired_difference(a, _res(x=[0.0, 1.0, 0.5]))
    with pytest.raises(ValueError, match="progress_per_episode"):
        ep.paired_difference(a, {"x": {"progress": 0.5}})
    with pytest.raises(ValueError, match="finite"):
        ep.paired_difference(a, _res(x=[0.0, float("nan")]))
    with pytest.raises(ValueError, match="share no task"):
        ep.paired_difference(a, _res(y=[0.0, 1.0]))
    with pytest.raises(ValueError, match="no results for task 'y'"):
        ep.paired_difference(a, a, tasks=["y"])
    with pytest.raises(ValueError, match="n_boot"):
        ep.paired_difference(a, a, n_boot=10)


def test_report_section_skips_random_and_the_main_variant():
    res = {
        "pi05": _res(x=[1.0, 1.0], y=[0.5, 0.5]),
        "random": _res(x=[0.0, 0.0], y=[0.0, 0.0]),
        "pi0": _res(x=[0.0, 0.0], y=[0.5, 0.5]),
    }
    lines, comps = ep.paired_lines(res, ["x", "y"])
    assert set(comps) == {"pi0"} and comps["pi0"]["mean"]["diff"] == pytest.approx(0.5)
    row = next(line for line in lines if line.startswith("| pi0 |"))
    assert "+1.00 [+1.00, +1.00] (2:0)" in row and row.endswith("pi05 ahead |")
    assert ep.paired_lines({"random": res["random"]}, ["x"]) == ([], {})
    assert ep.paired_lines({"pi05": res["pi05"], "random": res["random"]}, ["x"]) == ([], {})


def _run(root, name, **per_task):
    import json

    d = root / name / "eval"
    d.mkdir(parents=True)
    (d / "pi05.json").write_text(json.dumps(_res(**per_task)))
    return str(root / name)


def test_compare_runs_pools_the_pairs_and_prints_a_table(tmp_path, capsys):
    a1, b1 = _run(tmp_path, "a1", x=[1.0, 0.5]), _run(tmp_path, "b1", x=[0.5, 0.5])
    a2, b2 = _run(tmp_path, "a2", x=[0.0, 1.0, 1.0]), _run(tmp_path, "b2", x=[0.0, 0.5, 0.5])
    got = ep.compare_runs([(a1, b1), (a2, b2)])
    assert got["pairs"][f"{a1} - {b1}"]["tasks"]["x"]["diff"] == pytest.approx(0.25)
    pooled = got["pooled"]["tasks"]["x"]
    assert pooled["n"] == 5 and pooled["diff"] == pytest.approx(1.5 / 5) and pooled["wins"] == 3
    assert "pooled" not in ep.compare_runs([(a1, b1)])
    ep.main([f"{a1}:{b1}", f"{a2}:{b2}"])
    out = capsys.readouterr().out
    assert out.count("\n") == 5 and "| pooled | +0.30" in out
    with pytest.raises(FileNotFoundError, match=r"pi0\.json"):
        ep.compare_runs([(a1, b1)], variant="pi0")
    with pytest.raises(SystemExit):
        ep.main([a1])  # not A:B
