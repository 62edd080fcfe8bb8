"""Checkpoints: exact resume after a kill, atomic saves, keep-last-N, metadata and assets."""

import os
import subprocess
import sys
from pathlib import Path

import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

from pi05.train import Checkpointer, LoopConfig, TrainConfig, Trainer, fit
from pi05.train.metrics import read_jsonl
from tests.train.run_tiny import OPT
from tests.train.tiny import Loader, Tiny, loss_fn

ROOT = Path(__file__).resolve().parents[2]


def tiny_run(mode, out, *args, expect_rc=0):
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    p = subprocess.run(
        [sys.executable, "-m", "tests.train.run_tiny", mode, str(out), *map(str, args)],
        cwd=ROOT,
        env=env,
        timeout=300,
        capture_output=True,
        text=True,
    )
    assert p.returncode == expect_rc, p.stderr[-3000:]


@pytest.mark.slow
def test_killed_run_resumes_and_reproduces_losses_exactly(tmp_path):
    tiny_run("fit", tmp_path / "full", 12)
    full = read_jsonl(tmp_path / "full" / "metrics.jsonl")
    # killed right after step 9 (0-based) is logged; the async save after 8 steps may or may not
    # have been finalised by then: either way the resumed curve must be the same
    tiny_run("fit", tmp_path / "cut", 12, 9, expect_rc=3)
    cut = read_jsonl(tmp_path / "cut" / "metrics.jsonl")
    assert [r["step"] for r in cut] == list(range(10))
    assert Checkpointer(tmp_path / "cut" / "checkpoints").latest_step() in (4, 8)
    tiny_run("fit", tmp_path / "cut", 12)
    resumed = read_jsonl(tmp_path / "cut" / "metrics.jsonl")
    assert [r["step"] for r in resumed] == list(range(12))
    for a, b in zip(full, resumed, strict=True):
        assert a["loss"] == b["loss"] and a["grad_norm"] == b["grad_norm"], (a, b)  # bit for bit


def test_in_process_interruption_resumes_exactly(tmp_path):
    def make():
        return Trainer(Tiny(jr.key(0)), loss_fn, TrainConfig(optim=OPT, seed=3))

    cfg = dict(steps=9, log_every=1, save_every=3, progress=False, plot=False, async_save=False)
    full = fit(make(), Loader(), LoopConfig(out_dir=str(tmp_path / "a"), **cfg))

    class Stop(Exception):
        pass

    def stop(step, rec):
        if step == 4:
            raise Stop

    with pytest.raises(Stop):
        fit(make(), Loader(), LoopConfig(out_dir=str(tmp_path / "b"), **cfg), on_step=stop)
    loader = Loader()
    res = fit(make(), loader, LoopConfig(out_dir=str(tmp_path / "b"), **cfg))
    assert res.resumed_from == 3
    assert loader.drawn == 9 * 16  # the loader's own state came back from the checkpoint
    assert [r["loss"] for r in full.history] == [r["loss"] for r in res.history]
    np.testing.assert_array_equal(full.state.params.w1, res.state.params.w1)
    np.testing.assert_array_equal(full.state.ema.w2, res.state.ema.w2)


@pytest.mark.slow
def test_death_during_save_keeps_last_good_checkpoint(tmp_path):
    tiny_run("die_mid_save", tmp_path / "ck", expect_rc=4)
    ck = Checkpointer(tmp_path / "ck")
    assert ck.latest_step() == 1 and ck.all_steps() == [1]
    trainer = Trainer(Tiny(jr.key(0)), loss_fn, TrainConfig(optim=OPT))
    state, meta, _ = ck.restore(trainer.abstract_state())
    assert meta["step"] == 1 and int(state.step) == 0
    np.testing.assert_array_equal(state.params.w1, Tiny(jr.key(0)).w1)
    # the next save of step 2 replaces the unfinished directory
    ck.save(2, state, meta={"step": 2})
    ck.wait()
    assert ck.all_steps() == [1, 2]


def test_keep_last_n_meta_and_assets_round_trip(tmp_path):
    trainer = Trainer(Tiny(jr.key(0)), loss_fn, TrainConfig(optim=OPT))
    state = trainer.init()
    with Checkpointer(tmp_path, keep=2, async_save=False) as ck:
        for s in (1, 2, 3):
            meta = {"config": OPT, "norm": {"mean": np.arange(3.0)}}
            ck.save(s, state, meta=meta, assets={"tok": b"\x00\xffx"})
        assert ck.all_steps() == [2, 3]
        got, meta, assets = ck.restore(trainer.abstract_state())
    assert meta["config"]["b2"] == 0.95 and meta["norm"]["mean"] == [0.0, 1.0, 2.0]
    assert assets == {"tok": b"\x00\xffx"}
    assert got.params.w1.dtype == jnp.float32
    np.testing.assert_array_equal(got.params.w1, state.params.w1)


def test_restore_from_empty_directory_raises(tmp_path):
    trainer = Trainer(Tiny(jr.key(0)), loss_fn, TrainConfig(optim=OPT))
    with pytest.raises(FileNotFoundError, match="no finalised checkpoint"):
        Checkpointer(tmp_path).restore(trainer.abstract_state())


def test_logged_data_wait_shows_an_input_bound_run_and_the_loader_is_closed(tmp_path):
    import time

    closed = []

    class SlowLoader(Loader):
        def iterate(self, start):
            try:
                for step, batch in super().iterate(start):
                    time.sleep(0.05)  # far slower than the tiny model's step
                    yield step, batch
            finally:
                closed.append(True)

    cfg = dict(steps=6, log_every=3, save_every=100, progress=False, plot=False, async_save=False)
    trainer = Trainer(Tiny(jr.key(0)), loss_fn, TrainConfig(optim=OPT, seed=3))
    fit(trainer, Loader(), LoopConfig(out_dir=str(tmp_path / "fast"), **cfg))  # compiles the step
    res = fit(trainer, SlowLoader(), LoopConfig(out_dir=str(tmp_path / "slow"), **cfg))
    last = res.history[-1]
    assert 0.3 <= last["data_wait_s"] <= last["wall_s"] and last["data_wait_frac"] > 0.5, last
    fast = read_jsonl(tmp_path / "fast" / "metrics.jsonl")[-1]
    assert fast["data_wait_frac"] < last["data_wait_frac"]
    assert closed == [True]  # fit stops the loader's generator itself
