"""Masked attention for few queries over a long cache (a flow step's 50 expert tokens): split-KV Pallas.

XLA runs a flow step's attention at batch 1 as ~8 kernels per layer (the two GEMMs, the masked softmax,
the queries' and outputs' transposes): ~21 µs a layer on an H200, for ~1 MB of keys and values. One
kernel that loops over the ~1 000 keys per block of query rows is no better (~25 µs): each program's
loads are serial. Here the keys are split instead (flash decoding): one program per query head, block
of query rows and block of `block_k` keys computes that block's softmax numerator, row max and row sum
with no loop, and a second kernel merges the key blocks' partial softmaxes (~13 µs a layer for both,
`benchmarks/flow_parts.py`).

Grouped-query attention: query head `n` reads key head `n // (heads / key heads)`. Queries are padded to
a multiple of `block_t` rows and keys to a multiple of `block_k` (the flow buffer is allocated rounded
up, `KEY_BLOCK`, so the keys are not copied); padded keys are masked, padded rows dropped.

`flow_attention(q, k, v, mask)` takes the layout of `pi05.nn.attention.attend` (pre-scaled queries) and
returns its values up to float rounding; a row that sees no key returns zeros (`attend` returns the mean
of the values there; only padding queries have such rows). `interpret=True` runs Pallas's interpreter
(the tests, on a CPU).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pltriton
from jaxtyping import Array, Bool, Float

from pi05.nn.attention import KEY_BLOCK

_NEG = -1e30


def _params(interpret: bool, warps: int, stages: int):
    return None if interpret else pltriton.CompilerParams(num_warps=warps, num_stages=stages)


def _part_kernel(q_ref, k_ref, v_ref, m_ref, acc_ref, max_ref, sum_ref):
    q = q_ref[0, 0]  # [bt, h]
    keep = m_ref[0]  # [bt, bk]
    logits = jnp.dot(q, k_ref[0].T, preferred_element_type=jnp.float32)
    logits = jnp.where(keep != 0, logits, _NEG)
    row_max = logits.max(axis=1)
    p = jnp.where(keep != 0, jnp.exp(logits - row_max[:, None]), 0.0)
    acc_ref[0, 0, 0] = jnp.dot(p.astype(v_ref.dtype), v_ref[0], preferred_element_type=jnp.float32)
    max_ref[0, 0, 0] = row_max
    sum_ref[0, 0, 0] = p.sum(axis=1)


def _merge_kernel(acc_ref, max_ref, sum_ref, o_ref):
    splits, bt, h = acc_ref.shape[2], acc_ref.shape[3], acc_ref.shape[4]
    top = jax.lax.fori_loop(
        0, splits, lambda i, m: jnp.maximum(m, max_ref[0, 0, i]), jnp.full((bt,), _NEG, jnp.float32)
    )

    def body(i, carry):
        acc, total = carry
        w = jnp.exp(max_ref[0, 0, i] - top)
        return acc + acc_ref[0, 0, i] * w[:, None], total + sum_ref[0, 0, i] * w

    init = (jnp.zeros((bt, h), jnp.float32), jnp.zeros((bt,), jnp.float32))
    acc, total = jax.lax.fori_loop(0, splits, body, init)
    o_ref[0] = (acc / jnp.maximum(total, 1e-30)[:, None]).astype(o_ref.dtype)


@functools.partial(
    jax.jit,
    static_argnames=(
        "block_t",
        "block_k",
        "merge_t",
        "merge_h",
        "merge",
        "num_warps",
        "num_stages",
        "interpret",
    ),
)
def flow_attention(
    q: Float[Array, "b t n h"],
    k: Float[Array, "b s kh h"],
    v: Float[Array, "b s kh h"],
    mask: Bool[Array, "b t sm"],
    *,
    block_t: int = 64,
    block_k: int = KEY_BLOCK,
    merge_t: int = 16,
    merge_h: int = 64,
    merge: str = "pallas",
    num_warps: int = 4,
    num_stages: int = 2,
    interpret: bool = False,
) -> Float[Array, "b t n h"]:
    """Softmax attention of pre-scaled queries over keys under a boolean mask: key blocks, then a merge.

    `block_t` query rows and `block_k` keys per program (powers of two, >= 16); the merge takes
    `merge_t` rows and `merge_h` of the head dim per program, or is left to XLA (`merge="xla"`)."""
    b, t, n, h = q.shape
    s, kh = k.shape[1], k.shape[2]
    if k.shape != (b, s, kh, h) or v.shape != k.shape:
        raise ValueError(f"flow_attention: k and v expected shape {(b, s, kh, h)}, got {k.shape}, {v.shape}")
    if n % kh:
        raise ValueError(f"flow_attention: query heads ({n}) must be a multiple of key heads ({kh})")
    if mask.shape != (b, t, s):
        raise ValueError(f"flow_attention: mask expected shape {(b, t, s)}, got {mask.shape}")
    if merge not in ("pallas", "xla"):
        raise ValueError(f"flow_attention: merge expected 'pallas' or 'xla', got {merge!r}")
    rep = n // kh
    bt = min(block_t, max(16, pl.next_power_of_2(t)))
    tp = pl.cdiv(t, bt) * bt
    sp = pl.cdiv(s, block_k) * block_k
    mt = min(merge_t, bt)
    mh = min(merge_h, h)
    if h % mh:
        raise ValueError(f"flow_attention: head dim {h} expected a multiple of merge_h={mh}")
    # [b, n, tp, h] queries (XLA fuses this transpose into the op that makes them); keys [b, sp, kh·h].
    qr = jnp.pad(q.transpose(0, 2, 1, 3), ((0, 0), (0, 0), (0, tp - t), (0, 0)))
    pad = ((0, 0), (0, sp - s), (0, 0), (0, 0))
    kr = (jnp.pad(k, pad) if sp != s else k).reshape(b, sp, kh * h)
    vr = (jnp.pad(v, pad) if sp != s else v).reshape(b, sp, kh * h)
    mr = jnp.pad(mask.astype(jnp.int8), ((0, 0), (0, tp - t), (0, sp - s)))  # the same for every layer
    splits = sp // block_k
    part = jax.ShapeDtypeStruct
    acc, top, total = pl.pallas_call(
        _part_kernel,
        grid=(b, n, tp // bt, splits),
        in_specs=[
            pl.BlockSpec((1, 1, bt, h), lambda i, j, r, c: (i, j, r, 0)),
            pl.BlockSpec((1, block_k, h), lambda i, j, r, c: (i, c, j // rep)),
            pl.BlockSpec((1, block_k, h), lambda i, j, r, c: (i, c, j // rep)),
            pl.BlockSpec((1, bt, block_k), lambda i, j, r, c: (i, r, c)),
        ],
        out_specs=[
            pl.BlockSpec((1, 1, 1, bt, h), lambda i, j, r, c: (i, j, c, r, 0)),
            pl.BlockSpec((1, 1, 1, bt), lambda i, j, r, c: (i, j, c, r)),
            pl.BlockSpec((1, 1, 1, bt), lambda i, j, r, c: (i, j, c, r)),
        ],
        out_shape=[
            part((b, n, splits, tp, h), jnp.float32),
            part((b, n, splits, tp), jnp.float32),
            part((b, n, splits, tp), jnp.float32),
        ],
        interpret=interpret,
        compiler_params=_params(interpret, num_warps, num_stages),
    )(qr, kr, vr, mr)
    if merge == "xla":
        w = jnp.exp(top - top.max(axis=2, keepdims=True))  # [b, n, splits, tp]
        num = jnp.einsum("bnst,bnsth->btnh", w, acc)
        den = jnp.einsum("bnst,bnst->btn", w, total)[..., None]
        return (num / jnp.maximum(den, 1e-30)).astype(q.dtype)[:, :t]
    per_head = h // mh
    out = pl.pallas_call(
        _merge_kernel,
        grid=(b, n, tp // mt, per_head),
        in_specs=[
            pl.BlockSpec((1, 1, splits, mt, mh), lambda i, j, r, c: (i, j, 0, r, c)),
            pl.BlockSpec((1, 1, splits, mt), lambda i, j, r, c: (i, j, 0, r)),
            pl.BlockSpec((1, 1, splits, mt), lambda i, j, r, c: (i, j, 0, r)),
        ],
        out_specs=pl.BlockSpec((1, mt, mh), lambda i, j, r, c: (i, r, j * per_head + c)),
        out_shape=jax.ShapeDtypeStruct((b, tp, n * h), q.dtype),
        interpret=interpret,
        compiler_params=_params(interpret, 4, 2),
    )(acc, top, total)
    return out[:, :t].reshape(b, t, n, h)
