"""The five-kernel expert layer (`pi05.nn.flow_layer`) against the model's own `MixtureBlock`, interpreted."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import jax.random as jr
import pytest

from pi05.gemma import GemmaConfig, MixtureBlock, StreamBlock
from pi05.nn import flow_layer
from pi05.nn.norm import Modulation

D, HEADS, KV, HD, MLP = 64, 2, 1, 32, 128
TILES = flow_layer.Tiles(
    qkv=(16, 32), attention=(16, 32, 16, 16), o=(16, 32, 2), gate_up=(16, 32), down=(16, 32, 2)
)


def _setup(b, t, s, seed=0):
    cfg = GemmaConfig(width=D, depth=1, mlp_dim=MLP, num_heads=HEADS, num_kv_heads=KV, head_dim=HD)
    ks = jr.split(jr.key(seed), 8)
    block = StreamBlock(cfg, 16, key=ks[0]).fused()
    x = jr.normal(ks[1], (b, t, D))
    mods = [jr.normal(k, (b, 3 * D)) * 0.5 for k in ks[2:4]]
    ck = jr.normal(ks[4], (b, s, KV, HD))
    cv = jr.normal(ks[5], (b, s, KV, HD))
    visible = (jr.uniform(ks[6], (b, s)) > 0.3).at[:, 0].set(True)
    start = jnp.arange(b, dtype=jnp.int32) + s - 2
    return block, x, mods, (ck, cv), visible, start


def _reference(block, x, mods, cache, visible, start, self_mask):
    b, t, _ = x.shape
    s = cache[0].shape[1]
    mask = jnp.concatenate([jnp.broadcast_to(visible[:, None], (b, t, s)), self_mask], axis=-1)
    positions = start[:, None] + jnp.arange(t, dtype=jnp.int32)[None, :]
    conds = [(Modulation(mods[0]), Modulation(mods[1]))]
    out, _ = MixtureBlock((block,))([x], conds, positions, mask, cache, None)
    return out[0]


def _kernels(block, x, mods, cache, visible, start, self_mask, dtype, tp=16, sp=64, tiles=TILES):
    b, t, _ = x.shape
    s = cache[0].shape[1]
    xp = jnp.pad(x, ((0, 0), (0, tp - t), (0, 0))).astype(jnp.float32)
    positions = start[:, None] + jnp.arange(tp, dtype=jnp.int32)[None, :]
    pad_cache = tuple(jnp.pad(c, ((0, 0), (0, sp - s), (0, 0), (0, 0))).astype(dtype) for c in cache)
    mask_prefix = jnp.pad(jnp.broadcast_to(visible[:, None], (b, t, s)), ((0, 0), (0, tp - t), (0, sp - s)))
    mask_self = jnp.pad(self_mask, ((0, 0), (0, tp - t), (0, tp - t)))
    weights = {
        "qkv": block.qkv.astype(dtype),
        "o": block.o.astype(dtype),
        "gate_up": block.mlp.gate_up.astype(dtype),
        "down": block.mlp.linear.astype(dtype),
    }
    out = flow_layer.expert_layer(
        xp,
        weights,
        tuple(m.astype(dtype).astype(jnp.float32).reshape(b, 3, D) for m in mods),
        flow_layer.rope_tables(positions, HD),
        pad_cache,
        (mask_prefix.astype(jnp.int8), mask_self.astype(jnp.int8)),
        q_heads=HEADS,
        kv_heads=KV,
        tiles=tiles,
        interpret=True,
    )
    return out, out[:, :t]


@pytest.mark.parametrize("causal", [False, True])
def test_layer_equals_the_mixture_block(causal):
    b, t, s = 2, 12, 40
    block, x, mods, cache, visible, start = _setup(b, t, s)
    self_mask = jnp.broadcast_to(
        jnp.tril(jnp.ones((t, t), bool)) if causal else jnp.ones((t, t), bool), (b, t, t)
    )
    ref = _reference(block, x, mods, cache, visible, start, self_mask)
    full, got = _kernels(block, x, mods, cache, visible, start, self_mask, jnp.float32)
    assert jnp.all(jnp.isfinite(full)), "a padded row went non-finite"
    assert jnp.allclose(got, ref, atol=2e-4, rtol=2e-4), float(jnp.max(jnp.abs(got - ref)))


@pytest.mark.parametrize("one_pass", [False, True])
def test_layer_in_bf16_stays_within_bf16_tolerance(one_pass):
    b, t, s = 1, 12, 40
    block, x, mods, cache, visible, start = _setup(b, t, s, seed=3)
    self_mask = jnp.ones((b, t, t), bool)
    ref = _reference(block, x, mods, cache, visible, start, self_mask)
    tiles = dataclasses.replace(TILES, one_pass=one_pass)
    _, got = _kernels(block, x, mods, cache, visible, start, self_mask, jnp.bfloat16, tiles=tiles)
    err = jnp.max(jnp.abs(got - ref)) / jnp.max(jnp.abs(ref))
    assert err < 2e-2, float(err)


def test_padded_cache_slots_and_rows_do_not_matter():
    b, t, s = 1, 12, 40
    block, x, mods, cache, visible, start = _setup(b, t, s, seed=5)
    self_mask = jnp.ones((b, t, t), bool)
    _, a = _kernels(block, x, mods, cache, visible, start, self_mask, jnp.float32)
    # Garbage in the cache where the mask hides it (invisible keys), and in the padded rows.
    junk = tuple(c.at[:, ~visible[0]].set(1e3) for c in cache)
    _, b_ = _kernels(block, x, mods, junk, visible, start, self_mask, jnp.float32)
    assert jnp.allclose(a, b_, atol=1e-5)


def test_shape_errors_name_the_field():
    x = jnp.zeros((1, 16, D))
    mod = jnp.zeros((1, 3, D))
    with pytest.raises(ValueError, match="norm_pair_matmul: w expected"):
        flow_layer.norm_pair_matmul(x, mod, jnp.zeros((D, 24)), "geglu", interpret=True)
    with pytest.raises(ValueError, match="matmul_residual: expected a"):
        flow_layer.matmul_residual(x, jnp.zeros((1, 8, 64)), jnp.zeros((64, D)), mod, interpret=True)
    with pytest.raises(ValueError, match="flow_attend: caches expected"):
        qkv = jnp.zeros((1, HEADS + 2 * KV, 16, HD))
        cache = jnp.zeros((1, 40, KV, HD))
        flow_layer.flow_attend(
            qkv,
            cache,
            cache,
            jnp.zeros((1, 16, 40), jnp.int8),
            jnp.zeros((1, 16, 16), jnp.int8),
            q_heads=HEADS,
        )


def test_atomic_split_equals_one_slab():
    ks = jr.split(jr.key(9), 4)
    x = jr.normal(ks[0], (1, 16, D))
    a = jr.normal(ks[1], (1, 16, 128))
    w = jr.normal(ks[2], (128, D))
    mod = jr.normal(ks[3], (1, 3, D))
    one = flow_layer.matmul_residual(x, a, w, mod, block_n=16, block_k=32, split=1, interpret=True)
    four = flow_layer.matmul_residual(x, a, w, mod, block_n=16, block_k=32, split=4, interpret=True)
    ref = x + mod[:, 2:3] * jnp.einsum("btk,kd->btd", a, w, precision=jax.lax.Precision.HIGHEST)
    assert jnp.allclose(one, ref, atol=1e-3, rtol=1e-4)
    assert jnp.allclose(four, ref, atol=1e-3, rtol=1e-4)


@pytest.mark.parametrize("name", ["pi05-dummy", "pi0-dummy"])
def test_sample_actions_fused_equals_xla(name):
    """`flow_impl="fused"` through `sample_actions` (unstacked; π0's plain norms as unit-gate adaRMS)."""
    import pi05

    from .helpers import observation, small

    m = pi05.unstack_layers(small(name, head_dim=32))
    obs = observation(m, batch=2, key=5)
    noise = jr.normal(jr.key(6), (2, m.config.action_horizon, m.config.action_dim))
    ref = pi05.sample_actions(m, obs, noise=noise, num_steps=2)
    got = pi05.sample_actions(pi05.with_config(m, flow_impl="fused"), obs, noise=noise, num_steps=2)
    assert jnp.allclose(got, ref, atol=1e-4, rtol=1e-4), float(jnp.max(jnp.abs(got - ref)))


def test_fused_needs_an_unstacked_model():
    import pi05

    from .helpers import observation, small

    m = small(head_dim=32)
    obs = observation(m, batch=1, n_valid=(5,))
    with pytest.raises(ValueError, match="flow_impl='fused': expected an unstacked model"):
        pi05.sample_actions(pi05.with_config(m, flow_impl="fused"), obs, key=jr.key(0), num_steps=1)
