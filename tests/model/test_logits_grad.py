"""The tied logits' backward pass: autodiff's gradient in float32, bf16 matmuls under bf16 compute."""

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np

from pi05.nn.layers import tied_logits


def _plain(x, table):
    return jnp.einsum("...d,vd->...v", x, table.astype(x.dtype), preferred_element_type=jnp.float32)


def _loss(f):
    def loss(x, table, t):  # a softmax cross-entropy, as `pi05.vla.token_ce` takes it
        logits = f(x, table)
        return jnp.sum(jax.nn.logsumexp(logits, -1) - jnp.take_along_axis(logits, t[..., None], -1)[..., 0])

    return jax.grad(loss, argnums=(0, 1))


def _dots(jaxpr) -> list:
    """Every dot_general of a jaxpr, inside custom-vjp calls and other sub-jaxprs too."""
    out = []
    for e in jaxpr.eqns:
        if e.primitive.name == "dot_general":
            out.append(e)
        for p in e.params.values():
            sub = getattr(p, "jaxpr", p)
            if hasattr(sub, "eqns"):
                out += _dots(sub)
    return out


def _inputs(dtype):
    kx, kt, ky = jr.split(jr.key(0), 3)
    x = jr.normal(kx, (2, 5, 16)).astype(dtype)
    table = (jr.normal(kt, (97, 16)) / 4).astype(dtype)
    return x, table, jr.randint(ky, (2, 5), 0, 97)


def test_float32_gradient_is_autodiffs():
    x, table, t = _inputs(jnp.float32)
    for a, b in zip(_loss(tied_logits)(x, table, t), _loss(_plain)(x, table, t), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)


def test_bf16_gradient_runs_bf16_matmuls_and_matches_float32():
    x, table, t = _inputs(jnp.bfloat16)
    grad = _loss(tied_logits)
    dots = _dots(jax.make_jaxpr(grad)(x, table, t).jaxpr)
    assert len(dots) == 3, dots  # the forward and the two gradient matmuls
    for e in dots:  # autodiff of `_plain` takes both gradient matmuls in float32
        assert all(v.aval.dtype == jnp.bfloat16 for v in e.invars), e
    ref = _loss(_plain)(*(a.astype(jnp.float32) for a in (x, table)), t)
    for a, b in zip(grad(x, table, t), ref, strict=True):
        assert a.dtype == jnp.bfloat16
        np.testing.assert_allclose(np.asarray(a, np.float32), np.asarray(b), rtol=0.05, atol=0.02)
