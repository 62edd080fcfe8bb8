"""The GPU benchmark scripts run end to end on the dummy model (CPU), so a change that breaks them shows
here rather than in a scarce device call (a per-layer KV cache once broke `inference.py`'s byte count)."""

from __future__ import annotations

import json
import sys

import pytest


@pytest.mark.slow
def test_inference_benchmark_runs_on_the_dummy(tmp_path, monkeypatch):
    from benchmarks import common, inference

    monkeypatch.setattr(common, "RESULTS", tmp_path)
    argv = ["inference.py", "--config", "pi05-dummy", "--image-size", "28", "--batches", "1", "--iters", "2"]
    # `--staged-infer` (the drafted one too) is left out for time: `StagedInfer` against `infer` is
    # tests/model/test_staged.py's, and its timing goes through `time_staged` as `--staged` does here.
    staged = ["--staged", "1", "--draft"]
    monkeypatch.setattr(
        sys,
        "argv",
        [*argv, "--unroll", "--subtask-tokens", "2", *staged, "--tag", "_t"],
    )
    inference.main()
    out = json.loads((tmp_path / "inference_cpu_t.json").read_text())
    b1 = out["batch_1"]
    assert out["layers"] == "unstacked"
    assert b1["sample_actions"]["median_ms"] > 0 and b1["infer"]["median_ms"] > 0
    assert b1["kv_gb"] > 0 and b1["floor_ms"] > 0
    staged = out["batch_1_staged"]["1"]
    assert staged["median_ms"] > 0 and staged["max_abs_diff"] < 1e-5
    right, wrong = b1["infer_draft_right"], b1["infer_draft_wrong"]
    assert (right["passes"], wrong["passes"]) == (1, 3) and right["same_subtask"] and wrong["same_subtask"]
    assert right["max_abs_diff"] < 1e-5


def test_timeline_finds_the_gaps_inside_each_call():
    from benchmarks import profile

    # Two calls of three kernels (start ns, duration ns): 1 µs then 42 µs of idle device in each.
    ev = [(0, 5000, "a"), (6000, 2000, "b"), (50000, 1000, "c")]
    ev += [(s + 10**6, d, n) for s, d, n in ev]
    tl = profile.timeline(ev, calls=2)
    assert tl["span_ms"] == pytest.approx(0.051)
    assert tl["idle_ms_by_gap"] == {"<2us": pytest.approx(0.001), "10-100us": pytest.approx(0.042)}
    assert tl["largest_gaps"][0] == {"us": 42.0, "after": "b", "before": "c"}
    # Overlapping kernels (two streams) leave no idle time between them.
    assert profile.timeline([(0, 5000, "a"), (1000, 2000, "b"), (5000, 100, "c")], 1)["idle_ms_by_gap"] == {}
    assert profile.timeline([], 1) == {}


@pytest.mark.slow
def test_flow_kernels_benchmark_runs_interpreted(tmp_path, monkeypatch):
    from benchmarks import common, flow_kernels

    monkeypatch.setattr(common, "RESULTS", tmp_path)
    monkeypatch.setattr(flow_kernels, "ROWS", 16)
    monkeypatch.setattr(flow_kernels, "PREFIX", 16)
    monkeypatch.setattr(
        flow_kernels,
        "SHAPES",
        # Shapes the quick config fits (n % 64, (k / 2) % 128), so the kernel's flow step runs too.
        {"qkv": (256, 10 * 64), "o": (8 * 64, 256), "gate_up": (256, 512), "down": (256, 256)},
    )
    monkeypatch.setattr(flow_kernels, "WIDTH", 256)
    monkeypatch.setattr(flow_kernels, "MLP", 256)
    monkeypatch.setattr(flow_kernels, "HEAD_DIM", 64)
    monkeypatch.setattr(sys, "argv", ["flow_kernels.py", "--quick", "--iters", "1", "--tag", "_test"])
    flow_kernels.main()
    out = json.loads((tmp_path / "flow_kernels_cpu_test.json").read_text())
    assert set(out["gemm"]) == {"qkv", "o", "gate_up", "down"}
    assert out["step"]["max_abs_diff"] < 0.05 * out["step"]["ref_max_abs"]
    assert out["step"]["max_abs_diff_pallas_attention"] < 0.05 * out["step"]["ref_max_abs"]


@pytest.mark.slow
def test_flow_parts_benchmark_runs_interpreted(tmp_path, monkeypatch):
    from benchmarks import common, flow_parts

    monkeypatch.setattr(common, "RESULTS", tmp_path)
    monkeypatch.setattr(flow_parts, "ROWS", 20)
    monkeypatch.setattr(flow_parts, "PREFIX", 100)
    monkeypatch.setattr(flow_parts, "HD", 64)
    monkeypatch.setattr(sys, "argv", ["flow_parts.py", "--quick", "--tag", "_test"])
    flow_parts.main()
    out = json.loads((tmp_path / "flow_parts_cpu_test.json").read_text())
    att = out["attention"]
    assert set(att) == {"xla attend", "64 rows, 128 keys"}
    assert att["64 rows, 128 keys"]["max_abs_diff"] < 0.05  # the kernel against XLA's attend
