"""Basic layers: Linear, LayerNorm, GeGLU MLP, token embedder.

Parameters are stored in float32 (or whatever dtype the caller casts the tree to); every matmul casts the
weight to the activation dtype, so a bfloat16 activation stream computes in bfloat16 with float32 master
weights. Shapes follow openpi / big_vision so weight import is a renaming, not a reshaping:
`Linear.kernel` is (in, out) like flax `Dense`; `GeGLU.gating` is (2, D, F) and `GeGLU.linear` (F, D).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
from jax.ad_checkpoint import checkpoint_name
from jaxtyping import Array, Float, Int, PRNGKeyArray


def expand_to(v: Array, ndim: int) -> Array:
    """Prepend unit axes so `v` has rank `ndim` (the tests forbid implicit rank promotion)."""
    return v.reshape((1,) * (ndim - v.ndim) + v.shape)


def dense_init(key: PRNGKeyArray, shape: tuple[int, ...], fan_in: int, scale: float = 1.0) -> Array:
    """Truncated-normal-free LeCun normal: std = scale / sqrt(fan_in)."""
    return jr.normal(key, shape, jnp.float32) * (scale / math.sqrt(fan_in))


class Linear(eqx.Module):
    """y = x @ kernel + bias over the last axis; kernel (in, out)."""

    kernel: Float[Array, "i o"]
    bias: Float[Array, " o"] | None

    def __init__(
        self, in_dim: int, out_dim: int, *, key: PRNGKeyArray, use_bias: bool = True, zero: bool = False
    ):
        self.kernel = (
            jnp.zeros((in_dim, out_dim), jnp.float32) if zero else dense_init(key, (in_dim, out_dim), in_dim)
        )
        self.bias = jnp.zeros((out_dim,), jnp.float32) if use_bias else None

    def __call__(self, x: Float[Array, "*b i"]) -> Float[Array, "*b o"]:
        y = jnp.einsum("...i,io->...o", x, self.kernel.astype(x.dtype))
        if self.bias is not None:
            y = y + expand_to(self.bias.astype(x.dtype), y.ndim)
        return y


class LayerNorm(eqx.Module):
    """LayerNorm with learned scale and bias (big_vision: plain `scale`, not `1 + scale`), eps 1e-6."""

    scale: Float[Array, " d"]
    bias: Float[Array, " d"]
    eps: float = eqx.field(static=True, default=1e-6)

    def __init__(self, dim: int, eps: float = 1e-6):
        self.scale = jnp.ones((dim,), jnp.float32)
        self.bias = jnp.zeros((dim,), jnp.float32)
        self.eps = eps

    def __call__(self, x: Float[Array, "*b d"]) -> Float[Array, "*b d"]:
        xf = x.astype(jnp.float32)
        mean = jnp.mean(xf, axis=-1, keepdims=True)
        var = jnp.mean(jnp.square(xf - mean), axis=-1, keepdims=True)
        y = (xf - mean) * jax.lax.rsqrt(var + self.eps)
        # Statistics and the affine in float32 whatever the parameter dtype (bf16 inference casts them).
        scale, bias = self.scale.astype(jnp.float32), self.bias.astype(jnp.float32)
        return (y * expand_to(scale, y.ndim) + expand_to(bias, y.ndim)).astype(x.dtype)


class GeGLU(eqx.Module):
    """Gemma feed-forward: (gelu_tanh(x @ g[0]) * (x @ g[1])) @ linear."""

    gating: Float[Array, "2 d f"]
    linear: Float[Array, "f d"]

    def __init__(self, dim: int, hidden: int, *, key: PRNGKeyArray):
        kg, kl = jr.split(key)
        self.gating = dense_init(kg, (2, dim, hidden), dim)
        self.linear = dense_init(kl, (hidden, dim), hidden)

    def __call__(self, x: Float[Array, "*b d"]) -> Float[Array, "*b d"]:
        g = self.gating.astype(x.dtype)
        # Named for the "mlp" remat policy (`pi05.gemma`): saving these two skips the replay of the
        # feed-forward's two widest GEMMs in the backward pass.
        pre = checkpoint_name(jnp.einsum("...d,df->...f", x, g[0]), "mlp_gate")
        up = checkpoint_name(jnp.einsum("...d,df->...f", x, g[1]), "mlp_up")
        gate = jax.nn.gelu(pre, approximate=True)
        return jnp.einsum("...f,fd->...d", gate * up, self.linear.astype(x.dtype))


class FusedGeGLU(eqx.Module):
    """`GeGLU` with gate and up as one `(D, 2F)` matrix (`pi05.unstack_layers` makes it): one GEMM.

    The same maths; for inference only. `GeGLU.gating[0]` is a slice of one (2, D, F) array, which XLA
    copies out before a library GEMM on every call; one contiguous `[gate | up]` matrix feeds a single
    GEMM in place, which at a flow step's few rows also fills twice as many SMs as two GEMMs of width F.
    """

    gate_up: Float[Array, "d f2"]
    linear: Float[Array, "f d"]

    @classmethod
    def from_gating(cls, gating: Float[Array, "2 d f"], linear: Float[Array, "f d"]) -> FusedGeGLU:
        return cls(gate_up=jnp.concatenate([gating[0], gating[1]], axis=1), linear=linear)

    def gating(self) -> Float[Array, "2 d f"]:
        """Back to `GeGLU.gating`'s (2, D, F)."""
        f = self.linear.shape[0]
        return jnp.stack([self.gate_up[:, :f], self.gate_up[:, f:]])

    def __call__(self, x: Float[Array, "*b d"]) -> Float[Array, "*b d"]:
        f = self.linear.shape[0]
        y = jnp.einsum("...d,df->...f", x, self.gate_up.astype(x.dtype))
        gate = jax.nn.gelu(y[..., :f], approximate=True)
        return jnp.einsum("...f,fd->...d", gate * y[..., f:], self.linear.astype(x.dtype))


class Embedder(eqx.Module):
    """Token embedding table, tied with the output logits (Gemma).

    `embed` multiplies by sqrt(width) (Gemma's convention; image tokens are not scaled). `logits` are computed
    in float32: they feed a softmax over a 257k vocabulary.
    """

    table: Float[Array, "v d"]

    def __init__(self, vocab_size: int, dim: int, *, key: PRNGKeyArray):
        self.table = jr.normal(key, (vocab_size, dim), jnp.float32) / math.sqrt(dim)

    @property
    def vocab_size(self) -> int:
        return self.table.shape[0]

    def embed(self, tokens: Int[Array, "*b"], dtype=jnp.float32) -> Float[Array, "*b d"]:
        x = jnp.take(self.table, tokens, axis=0).astype(dtype)
        return x * jnp.asarray(math.sqrt(self.table.shape[1]), dtype)

    def logits(self, x: Float[Array, "*b d"]) -> Float[Array, "*b v"]:
        return tied_logits(x, self.table)


@jax.custom_vjp
def tied_logits(x: Float[Array, "*b d"], table: Float[Array, "v d"]) -> Float[Array, "*b v"]:
    """``x @ table.T`` in x's dtype, accumulated and returned in float32 (the softmax wants float32).

    The backward pass rounds the float32 logits' cotangent to x's dtype before its two matmuls, as the
    backward of any other bf16 layer runs: left to autodiff, a float32 cotangent promotes both
    gradient matmuls of the 257k-row table to float32 (TF32 kernels on a GPU: 77 of the 1 202 ms of
    π0.5's bf16 train step at batch 32 on an H200; in bf16 the step is 3.8 % faster on an H100). In
    float32 this is exactly autodiff's gradient.
    """
    return jnp.einsum("...d,vd->...v", x, table.astype(x.dtype), preferred_element_type=jnp.float32)


def _tied_logits_fwd(x, table):
    return tied_logits(x, table), (x, table)


def _tied_logits_bwd(res, g):
    x, table = res
    g = g.astype(x.dtype)
    dx = jnp.einsum("...v,vd->...d", g, table.astype(x.dtype), preferred_element_type=jnp.float32)
    dt = jnp.einsum("...v,...d->vd", g, x, preferred_element_type=jnp.float32)
    return dx.astype(x.dtype), dt.astype(table.dtype)


tied_logits.defvjp(_tied_logits_fwd, _tied_logits_bwd)
