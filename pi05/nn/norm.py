"""RMSNorm `x·(1+scale)` and adaptive RMSNorm (scale, shift and a residual gate from a conditioning vector).

Both share one call signature, `norm(x, cond) -> (y, gate)`, so a transformer stream chooses its norm by
composition: the plain norm takes `cond=None` and returns `gate=None`; the adaptive one requires `cond`.
The statistics are computed in float32 whatever the activation dtype.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
from jaxtyping import Array, Float, PRNGKeyArray

from pi05.nn.layers import Linear, expand_to

EPS = 1e-6


def rms_normalize(x: Float[Array, "*b d"]) -> Float[Array, "*b d"]:
    """x / sqrt(mean(x²) + eps), statistics in float32, result in float32."""
    xf = x.astype(jnp.float32)
    var = jnp.mean(jnp.square(xf), axis=-1, keepdims=True)
    return xf * jax.lax.rsqrt(var + EPS)


class RMSNorm(eqx.Module):
    scale: Float[Array, " d"]

    def __init__(self, dim: int):
        self.scale = jnp.zeros((dim,), jnp.float32)

    def __call__(
        self, x: Float[Array, "*b t d"], cond: Array | None = None
    ) -> tuple[Float[Array, "*b t d"], None]:
        if cond is not None:
            raise ValueError("RMSNorm takes no conditioning; use AdaRMSNorm for an adaptive stream")
        return (rms_normalize(x) * expand_to(1.0 + self.scale.astype(jnp.float32), x.ndim)).astype(
            x.dtype
        ), None


class Modulation(eqx.Module):
    """An AdaRMSNorm's (scale, shift, gate) computed ahead, `[b, 3d]`.

    The flow time of every Euler step is known before sampling starts, so the modulations of all steps can
    be computed in one batched matmul instead of re-reading the modulation weights (a quarter of π0.5's
    expert bytes) at every step. Passing one in place of the conditioning vector skips the Dense.
    """

    value: Float[Array, "b m"]


class AdaRMSNorm(eqx.Module):
    """rms(x)·(1+scale)+shift with (scale, shift, gate) = Dense(cond); the Dense is zero-initialised."""

    modulation: Linear

    def __init__(self, dim: int, cond_dim: int, *, key: PRNGKeyArray | None = None):
        self.modulation = Linear(cond_dim, 3 * dim, key=jr.key(0) if key is None else key, zero=True)

    def __call__(
        self, x: Float[Array, "b t d"], cond: Float[Array, "b c"] | Modulation | None
    ) -> tuple[Float[Array, "b t d"], Float[Array, "b 1 d"]]:
        if cond is None:
            raise ValueError("AdaRMSNorm needs a conditioning vector (the flow-time embedding); got None")
        if isinstance(cond, Modulation):
            if cond.value.shape != (x.shape[0], self.modulation.kernel.shape[1]):
                raise ValueError(
                    f"Modulation: expected shape {(x.shape[0], self.modulation.kernel.shape[1])}, "
                    f"got {cond.value.shape}"
                )
            mod = cond.value.astype(x.dtype)[:, None, :]
        else:
            mod = self.modulation(cond.astype(x.dtype))[:, None, :]
        scale, shift, gate = jnp.split(mod, 3, axis=-1)
        y = rms_normalize(x) * (1.0 + scale.astype(jnp.float32)) + shift.astype(jnp.float32)
        return y.astype(x.dtype), gate
