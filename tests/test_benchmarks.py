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
    monkeypatch.setattr(sys, "argv", [*argv, "--unroll", "--subtask-tokens", "2", "--tag", "_test"])
    inference.main()
    out = json.loads((tmp_path / "inference_cpu_test.json").read_text())
    b1 = out["batch_1"]
    assert out["layers"] == "unstacked"
    assert b1["sample_actions"]["median_ms"] > 0 and b1["infer"]["median_ms"] > 0
    assert b1["kv_gb"] > 0 and b1["floor_ms"] > 0
