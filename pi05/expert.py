"""Action experts: the maps between noisy actions / flow time and the expert stream's tokens.

π0.5 (`Pi05ActionHead`): actions → `action_in_proj` → one token per step; the flow time goes through a
sin/cos embedding (periods 4e-3 … 4.0) and a two-layer swish MLP, and the result conditions every
expert layer through adaRMSNorm (returned as `cond`). π0 (`Pi0ActionHead`): a state token from
`state_proj`, and the time embedding concatenated to each action token and fused by a two-layer MLP; no
adaptive norm. Both project the expert's outputs back to velocities with `action_out_proj`.

Axis letters: B batch, H horizon (action steps), A action dim, S state dim, W expert width.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
from jaxtyping import Array, Bool, Float, PRNGKeyArray

from pi05.nn import Linear


def posemb_sincos(
    t: Float[Array, " b"], dim: int, min_period: float = 4e-3, max_period: float = 4.0
) -> Float[Array, "b d"]:
    """[sin, cos] of t·2π/period for `dim // 2` periods spaced geometrically in [min_period, max_period]."""
    if dim % 2:
        raise ValueError(f"time embedding dim: expected an even number, got {dim}")
    fraction = jnp.linspace(0.0, 1.0, dim // 2, dtype=jnp.float32)
    period = min_period * (max_period / min_period) ** fraction
    angle = jnp.einsum(
        "i,j->ij", t.astype(jnp.float32), 1.0 / period * 2 * jnp.pi, precision=jax.lax.Precision.HIGHEST
    )
    return jnp.concatenate([jnp.sin(angle), jnp.cos(angle)], axis=-1)


class Suffix(eqx.Module):
    """The expert stream's input: tokens, their autoregressive mask, and the adaRMS conditioning (or None)."""

    tokens: Float[Array, "b t w"]
    ar_mask: Bool[Array, " t"]
    cond: Float[Array, "b w"] | None


class Pi05ActionHead(eqx.Module):
    action_in_proj: Linear
    time_mlp_in: Linear
    time_mlp_out: Linear
    action_out_proj: Linear

    def __init__(self, action_dim: int, width: int, *, key: PRNGKeyArray):
        k1, k2, k3, k4 = jr.split(key, 4)
        self.action_in_proj = Linear(action_dim, width, key=k1)
        self.time_mlp_in = Linear(width, width, key=k2)
        self.time_mlp_out = Linear(width, width, key=k3)
        self.action_out_proj = Linear(width, action_dim, key=k4)

    @property
    def cond_dim(self) -> int | None:
        return self.action_in_proj.kernel.shape[1]

    def embed_suffix(
        self, state: Float[Array, "b s"], x_t: Float[Array, "b h a"], time: Float[Array, " b"]
    ) -> Suffix:
        del state  # π0.5 reads the state from the prompt (discretised text), not from a token.
        tokens = self.action_in_proj(x_t)
        h = x_t.shape[1]
        return Suffix(tokens, jnp.arange(h) == 0, self.time_cond(time, tokens.dtype))

    def time_cond(self, time: Float[Array, " b"], dtype) -> Float[Array, "b w"]:
        """The adaRMS conditioning vector of flow time `time`."""
        emb = posemb_sincos(time, self.time_mlp_in.kernel.shape[0]).astype(dtype)
        return jax.nn.swish(self.time_mlp_out(jax.nn.swish(self.time_mlp_in(emb))))

    def velocity(self, suffix_out: Float[Array, "b t w"], horizon: int) -> Float[Array, "b h a"]:
        return self.action_out_proj(suffix_out[:, -horizon:])


class Pi0ActionHead(eqx.Module):
    state_proj: Linear
    action_in_proj: Linear
    action_time_mlp_in: Linear
    action_time_mlp_out: Linear
    action_out_proj: Linear

    def __init__(self, action_dim: int, width: int, *, key: PRNGKeyArray, state_dim: int | None = None):
        k0, k1, k2, k3, k4 = jr.split(key, 5)
        self.state_proj = Linear(action_dim if state_dim is None else state_dim, width, key=k0)
        self.action_in_proj = Linear(action_dim, width, key=k1)
        self.action_time_mlp_in = Linear(2 * width, width, key=k2)
        self.action_time_mlp_out = Linear(width, width, key=k3)
        self.action_out_proj = Linear(width, action_dim, key=k4)

    @property
    def cond_dim(self) -> int | None:
        return None

    def embed_suffix(
        self, state: Float[Array, "b s"], x_t: Float[Array, "b h a"], time: Float[Array, " b"]
    ) -> Suffix:
        action_tokens = self.action_in_proj(x_t)
        b, h, w = action_tokens.shape
        state_token = self.state_proj(state.astype(action_tokens.dtype))[:, None, :]
        emb = posemb_sincos(time, w).astype(action_tokens.dtype)
        fused = jnp.concatenate([action_tokens, jnp.broadcast_to(emb[:, None, :], (b, h, w))], axis=-1)
        fused = self.action_time_mlp_out(jax.nn.swish(self.action_time_mlp_in(fused)))
        # The state token is its own causal block; the action tokens start the next one.
        ar = jnp.concatenate([jnp.ones((2,), bool), jnp.zeros((h - 1,), bool)])
        return Suffix(jnp.concatenate([state_token, fused], axis=1), ar, None)

    def time_cond(self, time: Float[Array, " b"], dtype) -> None:
        """π0 conditions no norm on the time (it is fused into the action tokens)."""
        del time, dtype

    def velocity(self, suffix_out: Float[Array, "b t w"], horizon: int) -> Float[Array, "b h a"]:
        return self.action_out_proj(suffix_out[:, -horizon:])


ActionHead = Pi05ActionHead | Pi0ActionHead


@dataclasses.dataclass(frozen=True, kw_only=True)
class Pi05HeadConfig:
    """π0.5's expert head: adaRMS time conditioning, state in the prompt."""

    action_dim: int

    def cond_dim(self, width: int) -> int | None:
        return width

    def build(self, width: int, *, key: PRNGKeyArray) -> Pi05ActionHead:
        return Pi05ActionHead(self.action_dim, width, key=key)

    def suffix_len(self, horizon: int) -> int:
        return horizon


@dataclasses.dataclass(frozen=True, kw_only=True)
class Pi0HeadConfig:
    """π0's expert head: a state token, the time fused into the action tokens, plain RMSNorm."""

    action_dim: int
    state_dim: int

    def cond_dim(self, width: int) -> int | None:
        return None

    def build(self, width: int, *, key: PRNGKeyArray) -> Pi0ActionHead:
        return Pi0ActionHead(self.action_dim, width, key=key, state_dim=self.state_dim)

    def suffix_len(self, horizon: int) -> int:
        return horizon + 1


HeadConfig = Pi05HeadConfig | Pi0HeadConfig
