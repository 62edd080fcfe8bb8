"""Latency-aware execution: stitching, stalls and the evaluator's policy interface."""

import numpy as np
import pytest

from recipes.latency import DelayedPolicy, LatencyConfig


class Counter:
    """Chunk k (0-based) is 100·k + step index on every dim; records what RTC was given."""

    def __init__(self, h=10):
        self.h, self.k, self.seen = h, 0, []

    def __call__(self, obs, key, prev=None, delay=0, overlap=0):
        self.seen.append(None if prev is None else (np.asarray(prev), int(delay), int(overlap)))
        chunk = 100.0 * self.k + np.arange(self.h, dtype=np.float32)
        self.k += 1
        return np.broadcast_to(chunk[None, :, None], (2, self.h, 3)).copy()


OBS = {"state": np.full((2, 3), -1.0, np.float32)}


def test_sync_stalls_then_runs_the_chunk():
    p = DelayedPolicy(Counter(), LatencyConfig(mode="sync", delay=2, execute=4), hold_dims=[0])
    a = p(OBS, None)
    assert a.shape == (2, 6, 3)
    np.testing.assert_array_equal(a[0, :2], [[0, -1, -1]] * 2)  # hold the state, base dim zeroed
    np.testing.assert_array_equal(a[0, 2:, 1], [0, 1, 2, 3])
    b = p(OBS, None)
    np.testing.assert_array_equal(b[0, :2, 1], [3, 3])  # hold the last executed action
    np.testing.assert_array_equal(b[0, 2:, 1], [100, 101, 102, 103])
    assert (
        p.metrics()["stall_steps"] == 4 and LatencyConfig(mode="sync", delay=2, execute=4).eval_execute == 6
    )


@pytest.mark.parametrize("mode", ["naive", "rtc"])
def test_async_keeps_executing_the_old_chunk_during_the_delay(mode):
    inner = Counter()
    p = DelayedPolicy(inner, LatencyConfig(mode=mode, delay=2, execute=4))
    a = p(OBS, None)
    np.testing.assert_array_equal(a[0, :, 1], [-1, -1, 2, 3])  # first call: nothing to run yet
    b = p(OBS, None)
    np.testing.assert_array_equal(b[0, :, 1], [4, 5, 102, 103])  # old chunk [s, s+d), then new [d, s)
    assert p.metrics()["stall_steps"] == 2 and p.metrics()["boundary_jump"] == 102 - 5
    if mode == "rtc":
        prev, d, overlap = inner.seen[1]
        np.testing.assert_array_equal(prev[0, :, 0], [4, 5, 6, 7, 8, 9, 9, 9, 9, 9])
        assert (d, overlap) == (2, 6)
    else:
        assert inner.seen[1] is None


def test_delay_equal_to_execute_switches_at_the_call_boundary():
    p = DelayedPolicy(Counter(), LatencyConfig(mode="naive", delay=3, execute=3))
    outs = [p(OBS, None)[0, :, 1] for _ in range(4)]
    np.testing.assert_array_equal(outs[0], [-1, -1, -1])  # first call: hold
    np.testing.assert_array_equal(outs[1], [3, 4, 5])  # chunk 0 [s, s+d)
    np.testing.assert_array_equal(outs[2], [103, 104, 105])  # chunk 1 [s, s+d)
    np.testing.assert_array_equal(outs[3], [203, 204, 205])
    assert p.metrics()["boundary_jump"] == 103 - 5  # both switches (2 -> 3) measure 98
    assert p.metrics()["stall_steps"] == 3 and p.metrics()["stall_fraction"] == 3 / 12


def test_config_validation():
    with pytest.raises(ValueError, match="delay <= execute"):
        LatencyConfig(mode="rtc", delay=5, execute=4)
    with pytest.raises(ValueError, match="mode"):
        LatencyConfig(mode="later")  # type: ignore[arg-type]
    p = DelayedPolicy(Counter(h=5), LatencyConfig(mode="naive", delay=2, execute=4))
    p(OBS, None)
    with pytest.raises(ValueError, match="needs 6"):
        p(OBS, None)


@pytest.mark.slow
def test_with_the_sim_evaluator():
    """The wrapper through `recipes.evaluate.run` (host backend) with the scripted expert as chunks."""
    jax = pytest.importorskip("jax")
    from embodiments.sim import experts, household
    from recipes import latency

    task = household.make("dishes_in_sink")
    fn = jax.jit(lambda state: jax.vmap(experts.expert(task))(state)[0])

    def make_inner():
        return lambda obs, key, **_: np.repeat(np.asarray(fn(obs["sim"]))[:, None], 8, axis=1)

    rows = latency.compare(make_inner, delay=2, execute=4, n_episodes=2, horizon=12, modes=("sync", "naive"))
    sync, naive = rows
    assert sync["calls"] == 2 and sync["stall_steps"] == 4  # 12 steps in chunks of 4 + 2 stalls
    assert naive["calls"] == 3 and naive["stall_steps"] == 2  # only the first call waits
