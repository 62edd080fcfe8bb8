"""Real-time chunking (RTC): inpaint the next action chunk onto the one still executing.

Black, Galliker & Levine (2025), "Real-Time Execution of Action Chunking Flow Policies", Algorithm 1.
While the robot executes the previous chunk, the next one is sampled from the observation taken when
inference started. By the time it is ready, `delay` (d) more actions of the previous chunk have run,
so those are frozen; the rest of the overlap with the previous chunk's remainder is guided toward it
with weights that decay over the overlap (soft mask), and the tail beyond the previous chunk is free.

Guidance (ΠGDM with a clipped weight), written in this library's flow convention (t = 1 noise,
t = 0 data, v = noise − actions, Euler with dt = −1/n). The paper's τ is 1 − t, its velocity is −v:

    Â(x_t)  = x_t − t·v(x_t, t)                         the denoised estimate
    g       = (∂Â/∂x_t)ᵀ · [W ⊙ (A_prev − Â)]           one `jax.vjp` through the velocity
    c(t)    = min(β, (t² + (1 − t)²) / (t·(1 − t)))     the paper's min(β, (1−τ)/(τ·r_τ²)); β at t ∈ {0, 1}
    x_{t+dt} = x_t + dt·(v − c(t)·g)

Soft mask over the new chunk's steps i (H = horizon, d = delay, K = overlap = steps of the previous
chunk left, the paper's H − s):

    W_i = 1 (i < d),   c_i·(e^{c_i} − 1)/(e − 1) with c_i = (K − i)/(K − d + 1) (d ≤ i < K),   0 (i ≥ K)

Departure from the paper: the first d actions of the result are *set* to the previous chunk's (not
only guided), so what the robot executes during the delay is exactly what the stitched chunk says.
With β = 0 the integration is plain Euler sampling (the guidance term is multiplied by zero).

Axis letters: B batch, H horizon, A action dim.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float, Int, PRNGKeyArray

from pi05 import decode as _decode
from pi05 import flow
from pi05 import vla as _vla

__all__ = [
    "RTCConfig",
    "align_previous",
    "guidance_weight",
    "guided_integrate",
    "infer",
    "sample_actions",
    "soft_mask",
]


@dataclasses.dataclass(frozen=True, kw_only=True)
class RTCConfig:
    """Static RTC settings. `delay` and `overlap` may also be given per call (traced, no recompile)."""

    beta: float = 5.0  # the paper's maximum guidance weight
    num_steps: int = 10

    def __post_init__(self):
        if self.beta < 0:
            raise ValueError(f"RTCConfig.beta: expected >= 0, got {self.beta}")
        if self.num_steps < 1:
            raise ValueError(f"RTCConfig.num_steps: expected >= 1, got {self.num_steps}")


def soft_mask(horizon: int, delay: Int[ArrayLike, ""], overlap: Int[ArrayLike, ""]) -> Float[Array, " h"]:
    """The guidance weights W [H] (see the module docstring); `delay` and `overlap` may be traced."""
    i = jnp.arange(horizon, dtype=jnp.float32)
    d = jnp.asarray(delay, jnp.float32)
    k = jnp.asarray(overlap, jnp.float32)
    c = (k - i) / jnp.maximum(k - d + 1.0, 1.0)
    decay = c * jnp.expm1(c) / jnp.expm1(jnp.float32(1.0))
    return jnp.where(i < d, 1.0, jnp.where(i < k, decay, 0.0)).astype(jnp.float32)


def guidance_weight(t: Float[ArrayLike, ""], beta: Float[ArrayLike, ""]) -> Float[Array, ""]:
    """min(β, (t² + (1 − t)²)/(t(1 − t))): the ΠGDM weight, clipped; β where it is unbounded."""
    t = jnp.asarray(t, jnp.float32)
    beta = jnp.asarray(beta, jnp.float32)
    den = t * (1.0 - t)
    safe = jnp.where(den > 0, den, 1.0)
    return jnp.where(den > 0, jnp.minimum(beta, (t * t + (1.0 - t) ** 2) / safe), beta)


def guided_integrate(
    velocity: Callable[[Float[Array, "b h a"], Float[Array, ""]], Float[Array, "b h a"]],
    noise: Float[Array, "b h a"],
    prev: Float[Array, "b h a"],
    weights: Float[Array, " h"],
    *,
    beta: Float[ArrayLike, ""],
    num_steps: int,
    dim_mask: Bool[Array, " a"] | None = None,
) -> Float[Array, "b h a"]:
    """Euler from noise (t = 1) to actions (t = 0) with guidance toward `prev` under `weights`.

    `dim_mask` restricts the guidance to real action dims (padding dims are then free).
    """
    if num_steps < 1:
        raise ValueError(f"num_steps: expected >= 1, got {num_steps}")
    if prev.shape != noise.shape:
        raise ValueError(f"prev: expected shape {noise.shape} (as the noise), got {prev.shape}")
    if weights.shape != noise.shape[1:2]:
        raise ValueError(f"weights: expected shape {noise.shape[1:2]} (horizon), got {weights.shape}")
    w = weights[None, :, None].astype(noise.dtype)
    if dim_mask is not None:
        w = w * dim_mask[None, None, :].astype(noise.dtype)
    dt = jnp.asarray(-1.0 / num_steps, noise.dtype)

    def step(x, t):
        def denoise(x):
            v = velocity(x, t).astype(x.dtype)
            return x - t * v, v

        x1, vjp, v = jax.vjp(denoise, x, has_aux=True)
        (g,) = vjp(w * (prev - x1))
        c = guidance_weight(t, beta).astype(x.dtype)
        return x + dt * (v - c * g), None

    x, _ = jax.lax.scan(step, noise, flow.euler_times(num_steps))
    return x


def align_previous(
    chunk: Float[Array, "b h a"], executed: Int[ArrayLike, ""]
) -> tuple[Float[Array, "b h a"], Int[Array, ""]]:
    """The previous chunk in the new chunk's frame: shifted left by the `executed` steps that ran since
    it was sampled, its last action repeated past its end (weight 0 there). Returns (prev, overlap)."""
    h = chunk.shape[1]
    s = jnp.asarray(executed, jnp.int32)
    idx = jnp.minimum(jnp.arange(h, dtype=jnp.int32) + s, h - 1)
    return jnp.take(chunk, idx, axis=1), jnp.int32(h) - s


def sample_actions(
    model: _vla.VLA,
    obs: _vla.Observation,
    prev: Float[Array, "b h a"],
    *,
    delay: Int[ArrayLike, ""],
    overlap: Int[ArrayLike, ""],
    beta: Float[ArrayLike, ""] = 5.0,
    key: PRNGKeyArray | None = None,
    noise: Float[Array, "b h a"] | None = None,
    num_steps: int = 10,
    dim_mask: Bool[Array, " a"] | None = None,
) -> Float[Array, "b h a"]:
    """`pi05.sample_actions` with real-time chunking against `prev` (already in the new chunk's frame:
    see `align_previous`). The first `delay` actions of the result are exactly `prev`'s.

    `overlap` is how many leading steps of `prev` are real (the previous chunk's remainder); steps
    `delay ≤ i < overlap` are softly guided, later ones are free. Needs 0 ≤ delay ≤ overlap ≤ H (checked
    when the values are concrete).
    """
    _check_prev(model, obs, prev, delay, overlap)
    noise = _vla.initial_noise(model, obs.batch_size, key, noise, "rtc.sample_actions")
    prefix, _, cache = _vla.prefill(model, obs)
    velocity = _vla.cached_velocity(model, obs, cache, prefix.expert_mask, prefix.expert_start)
    return _guided(model, velocity, noise, prev, delay, overlap, beta, num_steps, dim_mask)


def _guided(model, velocity, noise, prev, delay, overlap, beta, num_steps, dim_mask):
    prev = prev.astype(jnp.float32)
    weights = soft_mask(model.config.action_horizon, delay, overlap)
    x = guided_integrate(velocity, noise, prev, weights, beta=beta, num_steps=num_steps, dim_mask=dim_mask)
    frozen = jnp.arange(model.config.action_horizon) < jnp.asarray(delay, jnp.int32)
    return jnp.where(frozen[None, :, None], prev, x)


def _check_prev(model: _vla.VLA, obs: _vla.Observation, prev, delay, overlap) -> None:
    cfg = model.config
    shape = (obs.batch_size, cfg.action_horizon, cfg.action_dim)
    if prev.shape != shape:
        raise ValueError(f"prev: expected shape {shape} (batch, horizon, action_dim), got {prev.shape}")
    _check_window(delay, overlap, cfg.action_horizon)


def infer(
    model: _vla.VLA,
    obs: _vla.Observation,
    prev: Float[Array, "b h a"],
    *,
    delay: Int[ArrayLike, ""],
    overlap: Int[ArrayLike, ""],
    max_subtask_tokens: int,
    eos_id: int,
    beta: Float[ArrayLike, ""] = 5.0,
    key: PRNGKeyArray | None = None,
    noise: Float[Array, "b h a"] | None = None,
    num_steps: int = 10,
    temperature: float = 0.0,
    dim_mask: Bool[Array, " a"] | None = None,
) -> _decode.Inferred:
    """Hierarchical inference (`pi05.infer`) with real-time chunking: the subtask is decoded as usual,
    then the chunk is sampled by guided integration against `prev` (see `sample_actions`)."""
    _check_prev(model, obs, prev, delay, overlap)
    kgen, knoise = (None, None) if key is None else jax.random.split(key)
    noise = _vla.initial_noise(model, obs.batch_size, knoise, noise, "rtc.infer")
    gen, velocity = _decode.subtask_velocity(
        model, obs, max_subtask_tokens=max_subtask_tokens, eos_id=eos_id, temperature=temperature, key=kgen
    )
    actions = _guided(model, velocity, noise, prev, delay, overlap, beta, num_steps, dim_mask)
    return _decode.Inferred(gen.tokens, gen.lengths, actions)


def _check_window(delay, overlap, horizon: int) -> None:
    try:
        d, k = int(delay), int(overlap)
    except (TypeError, jax.errors.ConcretizationTypeError):
        return  # traced: the caller vouches for the range
    if not 0 <= d <= k <= horizon:
        raise ValueError(
            f"rtc: expected 0 <= delay <= overlap <= horizon = {horizon}, got delay={d}, overlap={k}"
        )
