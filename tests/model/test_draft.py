"""Greedy speculative decoding (`draft=`): the tokens, the cache and the actions of plain greedy
decoding for any draft, in one backbone pass when the draft is right."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

import pi05
from tests.model.helpers import observation, small

N = 5
generate = eqx.filter_jit(pi05.generate, donate="none")
infer = eqx.filter_jit(pi05.infer)


def _same(got, want):
    np.testing.assert_array_equal(got.tokens, want.tokens)
    np.testing.assert_array_equal(got.lengths, want.lengths)
    np.testing.assert_array_equal(got.cache_mask, want.cache_mask)
    np.testing.assert_array_equal(got.next_position, want.next_position)
    valid = np.asarray(want.cache_mask)[None, :, :, None, None]  # [L, B, S, K, H]: the slots anyone reads
    for a, b in ((got.cache.k, want.cache.k), (got.cache.v, want.cache.v)):
        np.testing.assert_allclose(np.where(valid, a, 0), np.where(valid, b, 0), rtol=1e-5, atol=1e-5)


def varied():
    """`small()` with its backbone layers' weights x3: greedy decoding then varies its tokens (the random
    model's residual stream otherwise keeps the input token on top of the tied logits)."""
    m = small()
    scaled = jax.tree.map(lambda x: 3.0 * x if eqx.is_inexact_array(x) else x, m.llm.blocks)
    return eqx.tree_at(lambda t: t.llm.blocks, m, scaled)


@pytest.fixture(scope="module")
def setup():
    m = varied()
    obs = observation(m, n_valid=(10, 7))  # right padding: the examples' new tokens sit at other positions
    want = generate(m, obs, max_new_tokens=N)
    return m, obs, want


def test_right_draft_takes_one_pass(setup):
    m, obs, want = setup
    assert int(want.passes) == N
    assert len(set(np.asarray(want.tokens)[0].tolist())) > 2  # the tokens vary: a test that can fail
    got = generate(m, obs, max_new_tokens=N, draft=want.tokens)
    _same(got, want)
    assert int(got.passes) == 1


@pytest.mark.parametrize("right", [0, 1, 3, N - 1])
def test_partly_right_draft_goes_on_from_the_first_wrong_token(setup, right):
    m, obs, want = setup
    tokens = np.asarray(want.tokens)
    draft = tokens.copy()
    draft[:, right] = (tokens[:, right] + 1) % m.config.vocab_size  # wrong from token `right` on
    draft[:, right + 1 :] = np.asarray(jr.randint(jr.key(9), draft[:, right + 1 :].shape, 0, 50))
    got = generate(m, obs, max_new_tokens=N, draft=jnp.asarray(draft))
    _same(got, want)
    assert int(got.passes) == 1 + N - right


def test_each_example_its_own_draft_the_batch_goes_on_from_the_earliest_miss(setup):
    m, obs, want = setup
    draft = np.asarray(want.tokens).copy()
    draft[1, 2] += 1  # example 0 right, example 1 wrong at token 2
    got = generate(m, obs, max_new_tokens=N, draft=jnp.asarray(draft))
    _same(got, want)
    assert int(got.passes) == 1 + N - 2


def test_eos_ends_the_draft_and_the_loop(setup):
    m, obs, want = setup
    tokens = np.asarray(want.tokens)
    eos = int(
        tokens[1, 1]
    )  # example 1 stops after 2 tokens; example 0 wherever this id first comes, if at all
    stopped = generate(m, obs, max_new_tokens=N, eos_id=eos)
    assert int(stopped.lengths[1]) == 2
    draft = np.asarray(stopped.tokens).copy()
    draft[1, 2:] = 3  # after EOS the draft is free
    got = generate(m, obs, max_new_tokens=N, eos_id=eos, draft=jnp.asarray(draft))
    _same(got, stopped)
    assert int(got.passes) == 1
    # A draft without the EOS: the model's EOS ends the loop once every example has emitted one.
    both = generate(m, obs, max_new_tokens=N, eos_id=eos, draft=jnp.zeros_like(want.tokens) + 3)
    _same(both, stopped)


def test_draft_ids_outside_the_vocabulary_are_only_wrong_guesses(setup):
    m, obs, want = setup
    draft = jnp.full_like(want.tokens, m.config.vocab_size + 5).at[0, 0].set(-3)
    _same(generate(m, obs, max_new_tokens=N, draft=draft), want)


@pytest.mark.parametrize("layout", ["stacked", "unrolled"])
def test_infer_with_a_draft_is_infer(layout):
    m = varied()
    if layout == "unrolled":  # per-layer cache buffers (`pi05.unstack_layers`), the flow steps unrolled
        m = pi05.with_config(pi05.unstack_layers(m), unroll=True)
    obs = observation(m)
    kw = dict(max_subtask_tokens=3, eos_id=7, num_steps=4, key=jr.key(4))
    want = infer(m, obs, **kw)
    for draft in (want.subtask, jnp.zeros_like(want.subtask)):
        got = infer(m, obs, draft=draft, **kw)
        np.testing.assert_array_equal(got.subtask, want.subtask)
        np.testing.assert_array_equal(got.subtask_lengths, want.subtask_lengths)
        np.testing.assert_allclose(got.actions, want.actions, rtol=1e-5, atol=1e-5)
    assert np.abs(np.asarray(want.actions)).max() > 0.1


def test_draft_errors_name_the_field(setup):
    m, obs, want = setup
    with pytest.raises(ValueError, match=r"draft: speculative decoding is greedy only"):
        pi05.generate(m, obs, max_new_tokens=N, temperature=1.0, key=jr.key(0), draft=want.tokens)
    with pytest.raises(
        ValueError, match=r"draft: expected integer token ids of shape \(2, 5\), got int32 \(2, 4\)"
    ):
        pi05.generate(m, obs, max_new_tokens=N, draft=want.tokens[:, :4])
    with pytest.raises(ValueError, match=r"draft: expected integer .* got float32"):
        pi05.generate(m, obs, max_new_tokens=N, draft=want.tokens.astype(jnp.float32))
