"""The split-KV flow-step attention (`pi05.nn.pallas_attention`) against `attend`, interpreted on a CPU."""

from __future__ import annotations

import jax.numpy as jnp
import jax.random as jr
import pytest

from pi05.nn.attention import attend
from pi05.nn.pallas_attention import flow_attention


@pytest.mark.parametrize(
    "b,t,n,kh,s,bq,bk",
    [
        (1, 50, 8, 1, 90, 64, 32),  # the flow step's shape, scaled down: 8 heads on one key head
        (2, 7, 4, 2, 33, 16, 16),  # two key heads, keys and rows not multiples of the blocks
        (1, 3, 2, 2, 16, 16, 16),  # one query head per key head, a single key block
        (1, 40, 2, 1, 70, 16, 32),  # several row blocks
    ],
)
@pytest.mark.parametrize("merge", ["pallas", "xla"])
def test_equals_attend_under_a_mask(b, t, n, kh, s, bq, bk, merge):
    h = 32
    k0, k1, k2, k3 = jr.split(jr.key(0), 4)
    q = jr.normal(k0, (b, t, n, h)) * h**-0.5
    k = jr.normal(k1, (b, s, kh, h))
    v = jr.normal(k2, (b, s, kh, h))
    # A padded prefix (the last keys invisible to all) and a random mask elsewhere; every row sees key 0.
    mask = (jr.uniform(k3, (b, t, s)) > 0.4).at[:, :, 0].set(True).at[:, :, s - 3 :].set(False)
    got = flow_attention(
        q, k, v, mask, block_t=bq, block_k=bk, merge_t=16, merge_h=16, merge=merge, interpret=True
    )
    ref = attend(q, k, v, mask)
    assert got.shape == ref.shape
    assert jnp.allclose(got, ref, atol=1e-5, rtol=1e-5)


def test_masked_keys_do_not_matter():
    b, t, n, kh, s, h = 1, 5, 2, 1, 40, 16
    q = jr.normal(jr.key(1), (b, t, n, h))
    k = jr.normal(jr.key(2), (b, s, kh, h))
    v = jr.normal(jr.key(3), (b, s, kh, h))
    mask = jnp.broadcast_to(jnp.arange(s) < 20, (b, t, s))
    a = flow_attention(q, k, v, mask, block_t=16, block_k=16, interpret=True)
    noisy = k.at[:, 20:].set(1e3), v.at[:, 20:].set(-1e3)
    b_ = flow_attention(q, *noisy, mask, block_t=16, block_k=16, interpret=True)
    assert jnp.allclose(a, b_, atol=1e-6)


def test_bad_shapes_name_what_was_expected():
    q = jnp.ones((1, 4, 4, 16))
    k = jnp.ones((1, 8, 1, 16))
    with pytest.raises(ValueError, match="mask expected shape"):
        flow_attention(q, k, k, jnp.ones((1, 4, 7), bool), interpret=True)
    with pytest.raises(ValueError, match="multiple of key heads"):
        flow_attention(
            jnp.ones((1, 4, 3, 16)),
            jnp.ones((1, 8, 2, 16)),
            jnp.ones((1, 8, 2, 16)),
            jnp.ones((1, 4, 8), bool),
            interpret=True,
        )


@pytest.mark.slow
@pytest.mark.parametrize("unstacked", [False, True])
def test_sample_actions_with_the_pallas_attention_equal_xla(unstacked):
    """`attn_impl="pallas"` through the whole model (prefix, cache, flow steps), interpreted here.

    Unstacked, the flow steps write into per-layer buffers, which the Pallas path rounds up to
    `KEY_BLOCK` keys; the prefix (more than `MAX_QUERIES` queries) runs XLA's attention."""
    import pi05

    from .helpers import observation, small

    m = pi05.unstack_layers(small()) if unstacked else small()
    obs = observation(m, batch=2, key=5)
    noise = jr.normal(jr.key(6), (2, m.config.action_horizon, m.config.action_dim))
    ref = pi05.sample_actions(m, obs, noise=noise, num_steps=2)
    got = pi05.sample_actions(pi05.with_config(m, attn_impl="pallas"), obs, noise=noise, num_steps=2)
    assert jnp.allclose(got, ref, atol=1e-4, rtol=1e-4)


def test_a_row_that_sees_nothing_is_zero_and_finite():
    q = jr.normal(jr.key(4), (1, 3, 2, 16))
    k = jr.normal(jr.key(5), (1, 20, 1, 16))
    mask = jnp.ones((1, 3, 20), bool).at[:, 1].set(False)
    out = flow_attention(q, k, k, mask, block_t=16, block_k=16, interpret=True)
    assert jnp.all(jnp.isfinite(out)) and jnp.all(out[:, 1] == 0)
    assert jnp.allclose(out[:, 0], attend(q, k, k, mask)[:, 0], atol=1e-5)


@pytest.mark.slow
def test_infer_with_the_pallas_attention_equals_xla():
    """Hierarchical inference under `attn_impl="pallas"`: the decoding cache is rounded up to
    `KEY_BLOCK` slots (masked) and each decoded token's attention runs the kernels, interpreted here."""
    import pi05

    from .helpers import observation, small

    m = pi05.unstack_layers(small())
    obs = observation(m, batch=2, key=7)
    noise = jr.normal(jr.key(8), (2, m.config.action_horizon, m.config.action_dim))
    kw = dict(max_subtask_tokens=3, eos_id=-1, noise=noise, num_steps=2)
    ref = pi05.infer(m, obs, **kw)
    got = pi05.infer(pi05.with_config(m, attn_impl="pallas"), obs, **kw)
    assert jnp.array_equal(got.subtask, ref.subtask)
    assert jnp.allclose(got.actions, ref.actions, atol=1e-4, rtol=1e-4)
