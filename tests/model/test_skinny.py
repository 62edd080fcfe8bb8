"""The split-K matmul for few rows (`pi05.nn.skinny`), run by Pallas's interpreter on the CPU."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jax.random as jr
import pytest

from pi05.nn.skinny import skinny_matmul, skinny_partials


@pytest.mark.parametrize(
    "m,k,n,cfg",
    [
        (50, 256, 128, dict(block_n=64, block_k=64, split=2)),
        (16, 512, 64, dict(block_n=32, block_k=128, split=4)),
        (3, 128, 32, dict(block_n=32, block_k=64, split=1)),
    ],
)
def test_partials_sum_to_the_product(m, k, n, cfg):
    x = jr.normal(jr.key(0), (m, k), jnp.bfloat16)
    w = jr.normal(jr.key(1), (k, n), jnp.bfloat16)
    p = skinny_partials(x, w, interpret=True, **cfg)
    assert p.shape == (cfg["split"], m, n) and p.dtype == jnp.float32
    ref = jnp.dot(x, w, preferred_element_type=jnp.float32)
    # Float32 accumulation of bf16 products in another order: a few ulps of float32.
    assert jnp.allclose(p.sum(0), ref, rtol=1e-5, atol=1e-3 * float(jnp.abs(ref).max()))
    # Each partial is the product over its own K slab.
    ks = k // cfg["split"]
    ref0 = jnp.dot(x[:, :ks], w[:ks], preferred_element_type=jnp.float32)
    assert jnp.allclose(p[0], ref0, rtol=1e-5, atol=1e-3 * float(jnp.abs(ref0).max()))


def test_matmul_is_the_plain_product_off_the_gpu():
    x = jr.normal(jr.key(2), (50, 128), jnp.float32)
    w = jr.normal(jr.key(3), (128, 64), jnp.float32)
    if jax.devices()[0].platform != "gpu":
        assert jnp.array_equal(skinny_matmul(x, w), jnp.dot(x, w, preferred_element_type=jnp.float32))
    got = skinny_matmul(x, w, interpret=True, block_n=32, block_k=64, split=2)
    assert jnp.allclose(got, x @ w, rtol=1e-4, atol=1e-3)


@pytest.mark.parametrize(
    "shape_w,cfg,field",
    [
        ((100, 64), {}, "w expected shape"),  # K differs from x's
        ((128, 48), dict(block_n=32), "n % block_n"),
        ((128, 64), dict(split=3), "k / split"),
        ((128, 64), dict(split=2, block_k=128), "k / split"),
    ],
)
def test_bad_shapes_name_the_field(shape_w, cfg, field):
    x = jnp.ones((8, 128), jnp.bfloat16)
    with pytest.raises(ValueError, match="skinny_matmul") as e:
        skinny_partials(x, jnp.ones(shape_w, jnp.bfloat16), interpret=True, **cfg)
    assert field.split()[0] in str(e.value)
