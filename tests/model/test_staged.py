"""`StagedSampler`: `sample_actions` as compiled stages gives its actions, for every way of cutting the
Euler loop, stacked and unstacked, π0.5 and π0."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

import pi05
from pi05 import flow
from pi05.staged import StagedSampler, spans
from pi05.vla import with_config
from tests.model.helpers import observation, small


def test_spans_cover_the_steps_in_order():
    for n in (1, 4, 10):
        for k in range(1, n + 1):
            s = spans(n, k)
            assert len(s) == k and s[0][0] == 0 and s[-1][1] == n
            assert all(a < b for a, b in s) and all(s[i][1] == s[i + 1][0] for i in range(k - 1))
    with pytest.raises(ValueError, match="flow_segments: expected 1 to num_steps=4, got 5"):
        spans(4, 5)


def test_chained_spans_are_integrate():
    """`integrate_span` over consecutive spans, carrying x and the state, is `integrate`."""

    def velocity(x, t, extra, s):
        return jnp.sin(3 * x) * t + extra + s, s + 1.0

    noise = jr.normal(jr.key(0), (2, 3, 2))
    per_step = jnp.arange(7.0) / 7
    want = flow.integrate(velocity, noise, 7, per_step=per_step, state=jnp.float32(0.5))
    x, s = noise, jnp.float32(0.5)
    for a, b in spans(7, 3):
        x, s = flow.integrate_span(velocity, x, 7, a, b, per_step=per_step, state=s)
    np.testing.assert_array_equal(x, want)
    assert float(s) == 7.5
    with pytest.raises(ValueError, match="expected 0 <= start < stop <= num_steps=7, got 3, 3"):
        flow.integrate_span(velocity, noise, 7, 3, 3, per_step=per_step, state=s)


@pytest.mark.parametrize(
    ("name", "layout", "cuts"),
    [
        # Uneven spans (2, 1, 2); one span and the unrolled layout: `tests/test_benchmarks.py`.
        ("pi05-dummy", "unstacked", (3,)),
        ("pi05-dummy", "stacked", (2,)),  # the cache read-only, not donated
        ("pi0-dummy", "unstacked", (2,)),
    ],
)
def test_staged_sampler_is_sample_actions(name, layout, cuts):
    m = small(name)
    if layout != "stacked":
        m = pi05.unstack_layers(m)
    if layout == "unrolled":
        m = with_config(m, unroll=True)
    obs = observation(m)
    noise = jr.normal(jr.key(3), (obs.batch_size, m.config.action_horizon, m.config.action_dim))
    want = jax.jit(lambda m, o, n: pi05.sample_actions(m, o, noise=n, num_steps=5))(m, obs, noise)
    assert np.abs(np.asarray(want)).max() > 0.1
    for segments in cuts:
        sampler = StagedSampler(m, obs, num_steps=5, flow_segments=segments)
        assert set(sampler.compile_s) == {
            "vision",
            "prefix",
            *(f"flow {a}-{b}" for a, b in spans(5, segments)),
        }
        got = sampler(obs, noise=noise)
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
        again = sampler(obs, noise=noise)  # the donated buffer is remade by every call's prefix stage
        np.testing.assert_array_equal(again, got)


def test_staged_sampler_checks_its_inputs():
    m = small()
    obs = observation(m)
    sampler = StagedSampler(m, obs, num_steps=2, flow_segments=2)
    with pytest.raises(ValueError, match="noise"):
        sampler(obs, noise=jnp.zeros((2, 3, 3)))
    with pytest.raises(ValueError, match="pass `key` or `noise`"):
        sampler(obs)
    bad = dataclasses.replace(obs, state=obs.state[:, :1])
    with pytest.raises(ValueError, match="state"):
        sampler(bad, key=jr.key(0))
    with pytest.raises(ValueError, match=r"observation\.\S+: compiled for \(2, .* got \(1, .*StagedSampler"):
        sampler(observation(m, batch=1, n_valid=(5,)), key=jr.key(0))
    assert sampler(obs, key=jr.key(0)).shape == (2, m.config.action_horizon, m.config.action_dim)


@pytest.mark.parametrize(("layout", "temperature"), [("unrolled", 0.0), ("stacked", 0.7)])
def test_staged_infer_is_infer(layout, temperature):
    from pi05.staged import StagedInfer

    m = small()
    if layout != "stacked":
        m = with_config(pi05.unstack_layers(m), unroll=True)
    obs = observation(m)
    key = jr.key(4)
    # eos_id 7 with a sampled decode: examples may stop early, the slots after EOS masked for the expert.
    kw = dict(max_subtask_tokens=3, eos_id=7, num_steps=4, temperature=temperature)
    want = jax.jit(lambda m, o, k: pi05.infer(m, o, key=k, **kw))(m, obs, key)
    staged = StagedInfer(m, obs, flow_segments=2, **kw)
    assert set(staged.compile_s) == {"vision", "prefill", "decode", "flow 0-2", "flow 2-4"}
    got = staged(obs, key=key)
    np.testing.assert_array_equal(got.subtask, want.subtask)
    np.testing.assert_array_equal(got.subtask_lengths, want.subtask_lengths)
    np.testing.assert_allclose(got.actions, want.actions, rtol=1e-5, atol=1e-5)
    assert np.abs(np.asarray(want.actions)).max() > 0.1
    if temperature > 0:
        with pytest.raises(ValueError, match="temperature > 0 needs a `key`"):
            staged(obs, noise=jnp.zeros_like(want.actions))


def test_drafted_staged_infer_is_infer():
    from pi05.staged import StagedInfer

    m = small()
    obs = observation(m)
    kw = dict(max_subtask_tokens=3, eos_id=7, num_steps=4)
    want = jax.jit(lambda m, o, k: pi05.infer(m, o, key=k, **kw))(m, obs, jr.key(4))
    staged = StagedInfer(m, obs, flow_segments=2, drafted=True, **kw)
    for draft in (want.subtask, None, jnp.full_like(want.subtask, 99)):
        got = staged(obs, key=jr.key(4), draft=draft)
        np.testing.assert_array_equal(got.subtask, want.subtask)
        np.testing.assert_allclose(got.actions, want.actions, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match=r"draft: expected integer token ids of shape \(2, 3\)"):
        staged(obs, key=jr.key(4), draft=want.subtask[:1])
    with pytest.raises(ValueError, match="draft: this StagedInfer was compiled without one"):
        StagedInfer(m, obs, flow_segments=1, **kw)(obs, key=jr.key(4), draft=want.subtask)
    with pytest.raises(ValueError, match="draft: speculative decoding is greedy only"):
        StagedInfer(m, obs, drafted=True, temperature=0.5, **kw)
