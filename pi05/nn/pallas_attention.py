"""One-kernel masked attention for few queries over a long cache (a flow step's expert tokens).

XLA runs a flow step's attention as ~5 kernels per layer: the two GEMMs (q·kᵀ and p·v), the mask and
softmax fusions, and padding. At batch 1 each is a few µs of launch for tiny work, and there are 180
layer-steps per `sample_actions`. This Pallas (Triton) kernel does it in one: an online softmax over
key blocks (flash attention) with the boolean mask applied in the loop.

Grouped-query attention: the `g = n / k` query heads of one key head share its keys, so their rows are
stacked, `(t · g)` rows per key head, and each kernel program takes a block of those rows. Where
`block_k` does not divide the keys, they are padded to a multiple of it and masked there.

`flow_attention(q, k, v, mask)` takes the layout of `pi05.nn.attention.attend` (pre-scaled queries) and
returns its values up to float rounding; `interpret=True` runs Pallas's interpreter (the tests, on a CPU).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pltriton
from jaxtyping import Array, Bool, Float

_NEG = -1e30


def _kernel(q_ref, k_ref, v_ref, m_ref, o_ref, *, block_k: int):
    q = q_ref[0]  # [rows, h]
    rows, h = q.shape
    steps = k_ref.shape[1] // block_k

    def body(i, carry):
        acc, run_max, run_sum = carry
        ks = k_ref[0, pl.ds(i * block_k, block_k), :]
        vs = v_ref[0, pl.ds(i * block_k, block_k), :]
        keep = m_ref[0, :, pl.ds(i * block_k, block_k)]
        logits = jnp.dot(q, ks.T, preferred_element_type=jnp.float32)
        logits = jnp.where(keep != 0, logits, _NEG)
        new_max = jnp.maximum(run_max, logits.max(axis=1))
        scale = jnp.exp(run_max - new_max)
        p = jnp.exp(logits - new_max[:, None])
        p = jnp.where(keep != 0, p, 0.0)
        run_sum = run_sum * scale + p.sum(axis=1)
        acc = acc * scale[:, None] + jnp.dot(p.astype(vs.dtype), vs, preferred_element_type=jnp.float32)
        return acc, new_max, run_sum

    init = (
        jnp.zeros((rows, h), jnp.float32),
        jnp.full((rows,), _NEG, jnp.float32),
        jnp.zeros((rows,), jnp.float32),
    )
    acc, _, run_sum = jax.lax.fori_loop(0, steps, body, init)
    o_ref[0] = (acc / jnp.maximum(run_sum, 1e-30)[:, None]).astype(o_ref.dtype)


@functools.partial(jax.jit, static_argnames=("block_q", "block_k", "num_warps", "num_stages", "interpret"))
def flow_attention(
    q: Float[Array, "b t n h"],
    k: Float[Array, "b s kh h"],
    v: Float[Array, "b s kh h"],
    mask: Bool[Array, "b t sm"],
    *,
    block_q: int = 32,
    block_k: int = 64,
    num_warps: int = 4,
    num_stages: int = 2,
    interpret: bool = False,
) -> Float[Array, "b t n h"]:
    """Softmax attention of pre-scaled queries over keys under a boolean mask, in one kernel.

    A row whose mask is all false returns zeros (XLA's `attend` returns the mean of the values there).
    Only padding queries have such rows, and no valid token reads their outputs."""
    b, t, n, h = q.shape
    s, kh = k.shape[1], k.shape[2]
    if k.shape != (b, s, kh, h) or v.shape != k.shape:
        raise ValueError(f"flow_attention: k and v expected shape {(b, s, kh, h)}, got {k.shape}, {v.shape}")
    if n % kh:
        raise ValueError(f"flow_attention: query heads ({n}) must be a multiple of key heads ({kh})")
    if mask.shape != (b, t, s):
        raise ValueError(f"flow_attention: mask expected shape {(b, t, s)}, got {mask.shape}")
    g = n // kh
    rows = t * g
    # A query block that divides the rows where one does (no padded copy of the queries): 400 rows of
    # the flow step take blocks of 16.
    while block_q > 16 and rows % block_q:
        block_q //= 2
    rp = pl.cdiv(rows, block_q) * block_q
    sp = pl.cdiv(s, block_k) * block_k
    # [b, t, kh, g, h] -> [b·kh, t·g, h]: a key head's query rows together, t-major (with one key head,
    # as π0.5's, these reshapes are free); pads only where the blocks do not divide the lengths.
    qr = q.reshape(b, t, kh, g, h).transpose(0, 2, 1, 3, 4).reshape(b * kh, rows, h)
    kr = k.transpose(0, 2, 1, 3).reshape(b * kh, s, h)
    vr = v.transpose(0, 2, 1, 3).reshape(b * kh, s, h)
    if rp != rows:
        qr = jnp.pad(qr, ((0, 0), (0, rp - rows), (0, 0)))
    if sp != s:
        kr = jnp.pad(kr, ((0, 0), (0, sp - s), (0, 0)))
        vr = jnp.pad(vr, ((0, 0), (0, sp - s), (0, 0)))
    # The mask per row (each query's g heads share it), int8, padded rows and keys masked out. It is the
    # same for every layer of a call, so XLA computes it once.
    mr = jnp.repeat(mask.astype(jnp.int8), g, axis=1)  # [b, t·g, s]
    if rp != rows or sp != s:
        mr = jnp.pad(mr, ((0, 0), (0, rp - rows), (0, sp - s)))
    mr = jnp.broadcast_to(mr[:, None], (b, kh, rp, sp)).reshape(b * kh, rp, sp)
    out = pl.pallas_call(
        functools.partial(_kernel, block_k=block_k),
        grid=(b * kh, rp // block_q),
        in_specs=[
            pl.BlockSpec((1, block_q, h), lambda i, j: (i, j, 0)),
            pl.BlockSpec((1, sp, h), lambda i, j: (i, 0, 0)),
            pl.BlockSpec((1, sp, h), lambda i, j: (i, 0, 0)),
            pl.BlockSpec((1, block_q, sp), lambda i, j: (i, j, 0)),
        ],
        out_specs=pl.BlockSpec((1, block_q, h), lambda i, j: (i, j, 0)),
        out_shape=jax.ShapeDtypeStruct((b * kh, rp, h), q.dtype),
        interpret=interpret,
        compiler_params=(
            None if interpret else pltriton.CompilerParams(num_warps=num_warps, num_stages=num_stages)
        ),
    )(qr, kr, vr, mr)
    out = (out if rp == rows else out[:, :rows]).reshape(b, kh, t, g, h).transpose(0, 2, 1, 3, 4)
    return out.reshape(b, t, n, h)
