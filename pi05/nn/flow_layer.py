"""One expert layer of a flow step in five Pallas (Triton) kernels, for few rows (batch 1: 50 tokens).

At batch 1 a flow step's expert layer is ~17 XLA kernels of a few µs each (norms, GEMMs, RoPE, the
cache write, the attention's GEMMs and softmax, residuals), and 180 layer-steps run per
`sample_actions`. Most of that time is the kernels' fixed cost, not their work. Here a layer is:

1. `norm_pair_matmul(..., "rope")`: adaRMS norm of the residual, the fused QKV GEMM, RoPE and the query
   scale in the epilogue. Each program computes a column tile and its RoPE partner (`c` and `c + h/2`
   of one head) as two accumulators, so the rotation needs no second pass. Out: `[b, n + 2k, t, h]`.
2. `flow_attend`: the queries of one head and row block over the prefix cache (masked) and then the
   step's own keys (straight from 1's output: nothing is written into a cache). Online softmax.
3. `matmul_residual`: `x + gate · (attn @ O)`, split over K; the partial sums are added into the
   float32 residual atomically (so the rounding order of that add is not fixed).
4. `norm_pair_matmul(..., "geglu")`: adaRMS norm, the `[gate | up]` GEMM, `gelu(gate) · up`.
5. `matmul_residual` again with the down projection.

The residual stream is float32 here (the XLA path keeps it in the compute dtype), the GEMMs take bf16
inputs with float32 accumulation. Rows are padded to a power of two >= 16 (`tp`); a padded row stays
finite and no real row reads it (the masks hide padded keys). `interpret=True` runs Pallas's
interpreter (the tests, on a CPU).
"""

from __future__ import annotations

import functools
import math
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pltriton
from jaxtyping import Array, Float, Int

from pi05.nn.norm import EPS

_NEG = -1e30
_atomic_add = getattr(pltriton, "atomic_add", None) or getattr(pl, "atomic_add", None)


def _params(interpret: bool, warps: int, stages: int):
    return None if interpret else pltriton.CompilerParams(num_warps=warps, num_stages=stages)


def _gelu_tanh(a):
    return 0.5 * a * (1.0 + jnp.tanh(math.sqrt(2.0 / math.pi) * (a + 0.044715 * a * a * a)))


def _two_pass(x_ref, m_ref, wa_ref, wb_ref, block_k, zero):
    """The norm's statistics over x first, then the GEMM of the normalised rows."""
    tp, d = x_ref.shape[1], x_ref.shape[2]
    steps = d // block_k

    def stats(i, ss):
        xs = x_ref[0, :, pl.ds(i * block_k, block_k)].astype(jnp.float32)
        return ss + jnp.sum(xs * xs, axis=1)

    rstd = jax.lax.rsqrt(jax.lax.fori_loop(0, steps, stats, jnp.zeros((tp,), jnp.float32)) / d + EPS)

    def body(i, accs):
        a1, a2 = accs
        sl = pl.ds(i * block_k, block_k)
        scale = m_ref[0, 0, sl]
        shift = m_ref[0, 1, sl]
        h = x_ref[0, :, sl].astype(jnp.float32) * rstd[:, None] * (1.0 + scale[None, :]) + shift[None, :]
        h = h.astype(wa_ref.dtype)
        a1 = a1 + jnp.dot(h, wa_ref[sl, :], preferred_element_type=jnp.float32)
        a2 = a2 + jnp.dot(h, wb_ref[sl, :], preferred_element_type=jnp.float32)
        return a1, a2

    return jax.lax.fori_loop(0, steps, body, (zero, zero))


def _norm_pair_kernel(
    x_ref, m_ref, wa_ref, wb_ref, *refs, block_k, epilogue, rope_heads, q_heads, q_scale, one_pass
):
    if epilogue == "rope":
        cos_ref, sin_ref, o_ref = refs
    else:
        (o_ref,) = refs
    tp, d = x_ref.shape[1], x_ref.shape[2]
    steps = d // block_k
    bn = wa_ref.shape[1]
    zero = jnp.zeros((tp, bn), jnp.float32)
    if one_pass:
        # rms(x)·(1+scale)·W + shift·W = rstd ⊙ ((x·(1+scale))·W) + shift·W: the row statistics come from
        # the same loads as the GEMM, so x is read once (the shift's product runs on 16 repeated rows).
        def body1(i, carry):
            a1, a2, s1, s2, ss = carry
            sl = pl.ds(i * block_k, block_k)
            xs = x_ref[0, :, sl].astype(jnp.float32)
            ss = ss + jnp.sum(xs * xs, axis=1)
            h = (xs * (1.0 + m_ref[0, 0, sl])[None, :]).astype(wa_ref.dtype)
            sh = jnp.broadcast_to(m_ref[0, 1, sl][None, :], (16, block_k)).astype(wa_ref.dtype)
            wa, wb = wa_ref[sl, :], wb_ref[sl, :]
            a1 = a1 + jnp.dot(h, wa, preferred_element_type=jnp.float32)
            a2 = a2 + jnp.dot(h, wb, preferred_element_type=jnp.float32)
            s1 = s1 + jnp.dot(sh, wa, preferred_element_type=jnp.float32)
            s2 = s2 + jnp.dot(sh, wb, preferred_element_type=jnp.float32)
            return a1, a2, s1, s2, ss

        z16 = jnp.zeros((16, bn), jnp.float32)
        init = (zero, zero, z16, z16, jnp.zeros((tp,), jnp.float32))
        a1, a2, s1, s2, ss = jax.lax.fori_loop(0, steps, body1, init)
        rstd = jax.lax.rsqrt(ss / d + EPS)[:, None]
        a1 = a1 * rstd + (jnp.sum(s1, axis=0) * (1.0 / 16))[None, :]
        a2 = a2 * rstd + (jnp.sum(s2, axis=0) * (1.0 / 16))[None, :]
    else:
        a1, a2 = _two_pass(x_ref, m_ref, wa_ref, wb_ref, block_k, zero)
    if epilogue == "geglu":
        o_ref[0] = (_gelu_tanh(a1) * a2).astype(o_ref.dtype)
        return
    g, c = pl.program_id(1), pl.program_id(2)
    cos, sin = cos_ref[0], sin_ref[0]
    # Queries and keys turn, values do not (cos 1, sin 0); queries are scaled. Arithmetic, not `where`:
    # Triton's lowering does not broadcast a scalar condition.
    rot = (g < rope_heads).astype(jnp.float32)
    cos = cos * rot + (1.0 - rot)
    sin = sin * rot
    ya = a1 * cos - a2 * sin
    yb = a2 * cos + a1 * sin
    s = 1.0 + (q_scale - 1.0) * (g < q_heads).astype(jnp.float32)
    half = o_ref.shape[3] // 2
    o_ref[0, 0, :, pl.ds(c * bn, bn)] = (ya * s).astype(o_ref.dtype)
    o_ref[0, 0, :, pl.ds(half + c * bn, bn)] = (yb * s).astype(o_ref.dtype)


def norm_pair_matmul(
    x: Float[Array, "b tp d"],
    mod: Float[Array, "bm three dm"],
    w: Float[Array, "dw e"],
    epilogue: Literal["rope", "geglu"],
    *,
    groups: int = 1,
    q_heads: int = 0,
    rope_heads: int = 0,
    cos: Float[Array, "b tp r"] | None = None,
    sin: Float[Array, "b tp r"] | None = None,
    block_n: int = 16,
    block_k: int = 128,
    num_warps: int = 4,
    num_stages: int = 3,
    one_pass: bool = False,
    interpret: bool = False,
) -> Array:
    """`rms(x)·(1+scale)+shift` (mod rows 0, 1) times `w`, columns paired within each of `groups` groups.

    "rope": `w` is `groups` heads of width `h` (queries, then keys, then values); out `[b, groups, tp, h]`
    in `w`'s dtype, RoPE (`cos`, `sin`: `[b, tp, h/2]`) on the first `rope_heads` heads and the queries'
    scale on the first `q_heads`. "geglu": `w` is `[gate | up]`; out `gelu(gate)·up`, `[b, tp, e/2]`.
    `one_pass`: the row statistics from the GEMM's own loads (x read once; the normalised rows are not
    rounded to bf16 before the GEMM, `x·(1+scale)` is).
    """
    b, tp, d = x.shape
    e = w.shape[1]
    width = e // groups
    half = width // 2
    if w.shape[0] != d or e % groups or width % 2 or half % block_n or d % block_k:
        raise ValueError(
            f"norm_pair_matmul: w expected ({d}, groups x even width) with width/2 % block_n == 0 and d % "
            f"block_k == 0; got w {w.shape}, groups {groups}, block_n {block_n}, block_k {block_k}"
        )
    if mod.shape != (b, 3, d):
        raise ValueError(f"norm_pair_matmul: mod expected shape {(b, 3, d)}, got {mod.shape}")
    tiles = half // block_n
    per_group = width // block_n
    in_specs = [
        pl.BlockSpec((1, tp, d), lambda i, g, c: (i, 0, 0)),
        pl.BlockSpec((1, 3, d), lambda i, g, c: (i, 0, 0)),
        pl.BlockSpec((d, block_n), lambda i, g, c: (0, g * per_group + c)),
        pl.BlockSpec((d, block_n), lambda i, g, c: (0, g * per_group + tiles + c)),
    ]
    args = [x, mod, w, w]
    if epilogue == "rope":
        if cos is None or sin is None or cos.shape != (b, tp, half) or sin.shape != cos.shape:
            raise ValueError(f"norm_pair_matmul: cos and sin expected shape {(b, tp, half)}")
        in_specs += [pl.BlockSpec((1, tp, block_n), lambda i, g, c: (i, 0, c))] * 2
        args += [cos, sin]
        out_spec = pl.BlockSpec((1, 1, tp, width), lambda i, g, c: (i, g, 0, 0))
        out_shape = jax.ShapeDtypeStruct((b, groups, tp, width), w.dtype)
    else:
        if groups != 1:
            raise ValueError(f"norm_pair_matmul: geglu takes one group, got {groups}")
        out_spec = pl.BlockSpec((1, tp, block_n), lambda i, g, c: (i, 0, c))
        out_shape = jax.ShapeDtypeStruct((b, tp, half), w.dtype)
    kernel = functools.partial(
        _norm_pair_kernel,
        block_k=block_k,
        epilogue=epilogue,
        rope_heads=rope_heads,
        q_heads=q_heads,
        q_scale=float(width) ** -0.5,
        one_pass=one_pass,
    )
    return pl.pallas_call(
        kernel,
        grid=(b, groups, tiles),
        in_specs=in_specs,
        out_specs=out_spec,
        out_shape=out_shape,
        interpret=interpret,
        compiler_params=_params(interpret, num_warps, num_stages),
    )(*args)


def _softmax_block(q, ks, vs, keep):
    """One key block's unnormalised softmax: (p·v, row max, row sum), masked keys out."""
    logits = jnp.dot(q, ks.T, preferred_element_type=jnp.float32)
    logits = jnp.where(keep != 0, logits, _NEG)
    row_max = logits.max(axis=1)
    p = jnp.where(keep != 0, jnp.exp(logits - row_max[:, None]), 0.0)
    acc = jnp.dot(p.astype(vs.dtype), vs, preferred_element_type=jnp.float32)
    return acc, row_max, p.sum(axis=1)


def _attend_part_kernel(q_ref, kn_ref, vn_ref, kc_ref, vc_ref, mp_ref, ms_ref, acc_ref, max_ref, sum_ref):
    # Split s < S - 1 takes cache keys [s·block_k, (s+1)·block_k); the last split the step's own keys.
    q = q_ref[0, 0]  # [bt, h], pre-scaled and turned
    s = pl.program_id(3)

    def cache_part():
        return _softmax_block(q, kc_ref[0], vc_ref[0], mp_ref[0])

    def self_part():
        return _softmax_block(q, kn_ref[0, 0], vn_ref[0, 0], ms_ref[0])

    acc, row_max, row_sum = jax.lax.cond(s < pl.num_programs(3) - 1, cache_part, self_part)
    acc_ref[0, 0, 0] = acc
    max_ref[0, 0, 0] = row_max
    sum_ref[0, 0, 0] = row_sum


def _combine_kernel(acc_ref, max_ref, sum_ref, o_ref):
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


def flow_attend(
    qkv: Float[Array, "b g tp h"],
    k_cache: Float[Array, "bk sp kh hk"],
    v_cache: Float[Array, "bv sv khv hv"],
    mask_prefix: Int[Array, "bp tm sm"],
    mask_self: Int[Array, "bs ts ts2"],
    *,
    q_heads: int,
    block_t: int = 64,
    block_k: int = 64,
    combine_t: int = 16,
    combine_h: int = 64,
    num_warps: int = 4,
    num_stages: int = 2,
    interpret: bool = False,
) -> Float[Array, "b tp nh"]:
    """Attention of `norm_pair_matmul`'s queries over the cache and the step's own keys and values.

    Split over keys (flash decoding): one program per head, row block and `block_k` cache keys, plus one
    split for the step's own keys (straight from `qkv`), each a single block, so every program is one
    load and two small GEMMs; a second kernel merges the splits' softmaxes. (A loop over the ~1 000 keys
    in one program per row block is latency-bound: ~25 µs a layer on an H200, `flow_kernels.py`.)
    `qkv` heads: `q_heads` queries, `kh` keys, `kh` values. The masks are int8 (nonzero: visible), one
    row per token. A row that sees nothing returns zeros. Out `[b, tp, q_heads · h]`, heads minor."""
    b, groups, tp, h = qkv.shape
    sp, kh = k_cache.shape[1], k_cache.shape[2]
    if groups != q_heads + 2 * kh or q_heads % kh:
        raise ValueError(f"flow_attend: qkv expected {q_heads} + 2 x {kh} heads, got {groups}")
    if (
        k_cache.shape != (b, sp, kh, h)
        or v_cache.shape != k_cache.shape
        or sp % block_k
        or tp % block_t
        or tp % combine_t
        or h % min(combine_h, h)
    ):
        raise ValueError(
            f"flow_attend: caches expected ({b}, sp, {kh}, {h}) with sp % {block_k} == 0 and tp % {block_t} "
            f"== 0, got {k_cache.shape}, {v_cache.shape}, tp {tp}"
        )
    if mask_prefix.shape != (b, tp, sp) or mask_self.shape != (b, tp, tp):
        raise ValueError(
            f"flow_attend: masks expected {(b, tp, sp)} and {(b, tp, tp)}, got {mask_prefix.shape}, "
            f"{mask_self.shape}"
        )
    rep = q_heads // kh
    kc = k_cache.reshape(b, sp, kh * h)
    vc = v_cache.reshape(b, sp, kh * h)
    splits = sp // block_k + 1
    last = splits - 2  # the self split's cache block index is clamped (its program does not read it)
    rows = tp // block_t

    def cache_block(i, n, r, s):
        return (i, jnp.minimum(s, last), n // rep)

    part = jax.ShapeDtypeStruct
    acc, top, total = pl.pallas_call(
        _attend_part_kernel,
        grid=(b, q_heads, rows, splits),
        in_specs=[
            pl.BlockSpec((1, 1, block_t, h), lambda i, n, r, s: (i, n, r, 0)),
            pl.BlockSpec((1, 1, tp, h), lambda i, n, r, s: (i, q_heads + n // rep, 0, 0)),
            pl.BlockSpec((1, 1, tp, h), lambda i, n, r, s: (i, q_heads + kh + n // rep, 0, 0)),
            pl.BlockSpec((1, block_k, h), cache_block),
            pl.BlockSpec((1, block_k, h), cache_block),
            pl.BlockSpec((1, block_t, block_k), lambda i, n, r, s: (i, r, jnp.minimum(s, last))),
            pl.BlockSpec((1, block_t, tp), lambda i, n, r, s: (i, r, 0)),
        ],
        out_specs=[
            pl.BlockSpec((1, 1, 1, block_t, h), lambda i, n, r, s: (i, n, s, r, 0)),
            pl.BlockSpec((1, 1, 1, block_t), lambda i, n, r, s: (i, n, s, r)),
            pl.BlockSpec((1, 1, 1, block_t), lambda i, n, r, s: (i, n, s, r)),
        ],
        out_shape=[
            part((b, q_heads, splits, tp, h), jnp.float32),
            part((b, q_heads, splits, tp), jnp.float32),
            part((b, q_heads, splits, tp), jnp.float32),
        ],
        interpret=interpret,
        compiler_params=_params(interpret, num_warps, num_stages),
    )(qkv, qkv, qkv, kc, vc, mask_prefix, mask_self)
    ch = min(combine_h, h)
    per_head = h // ch
    return pl.pallas_call(
        _combine_kernel,
        grid=(b, q_heads, tp // combine_t, per_head),
        in_specs=[
            pl.BlockSpec((1, 1, splits, combine_t, ch), lambda i, n, r, c: (i, n, 0, r, c)),
            pl.BlockSpec((1, 1, splits, combine_t), lambda i, n, r, c: (i, n, 0, r)),
            pl.BlockSpec((1, 1, splits, combine_t), lambda i, n, r, c: (i, n, 0, r)),
        ],
        out_specs=pl.BlockSpec((1, combine_t, ch), lambda i, n, r, c: (i, r, n * per_head + c)),
        out_shape=jax.ShapeDtypeStruct((b, tp, q_heads * h), qkv.dtype),
        interpret=interpret,
        compiler_params=_params(interpret, 4, 2),
    )(acc, top, total)


def _matmul_residual_kernel(a_ref, w_ref, m_ref, x_ref, o_ref, *, block_k, atomic):
    steps = a_ref.shape[2] // block_k

    def body(i, acc):
        sl = pl.ds(i * block_k, block_k)
        return acc + jnp.dot(a_ref[0, :, sl], w_ref[sl, :], preferred_element_type=jnp.float32)

    acc = jax.lax.fori_loop(0, steps, body, jnp.zeros(o_ref.shape[1:], jnp.float32))
    y = acc * m_ref[0, 0][None, :]
    if atomic:
        _atomic_add(o_ref, (jnp.int32(0), slice(None), slice(None)), y)
    else:
        o_ref[0] = x_ref[0] + y


def matmul_residual(
    x: Float[Array, "b tp d"],
    a: Float[Array, "ba ta k"],
    w: Float[Array, "kw dw"],
    mod: Float[Array, "bm 3 dm"],
    *,
    block_n: int = 32,
    block_k: int = 128,
    split: int = 2,
    num_warps: int = 4,
    num_stages: int = 3,
    interpret: bool = False,
) -> Float[Array, "b tp d"]:
    """`x + gate · (a @ w)` (the gate is `mod` row 2), in float32; with `split > 1` the K slabs' partial
    sums are added into `x` atomically (`x`'s buffer is reused for the result)."""
    b, tp, d = x.shape
    kdim = a.shape[2]
    if a.shape[:2] != (b, tp) or w.shape != (kdim, d) or mod.shape != (b, 3, d):
        raise ValueError(
            f"matmul_residual: expected a ({b}, {tp}, k), w (k, {d}), mod ({b}, 3, {d}); got a {a.shape}, "
            f"w {w.shape}, mod {mod.shape}"
        )
    if d % block_n or kdim % split or (kdim // split) % block_k:
        raise ValueError(
            f"matmul_residual: expected d % block_n == 0 and (k / split) % block_k == 0, got d={d}, "
            f"k={kdim}, block_n={block_n}, split={split}, block_k={block_k}"
        )
    if split > 1 and _atomic_add is None:
        raise ValueError("matmul_residual: split > 1 needs Pallas's atomic_add, absent in this JAX")
    ks = kdim // split
    return pl.pallas_call(
        functools.partial(_matmul_residual_kernel, block_k=block_k, atomic=split > 1),
        grid=(b, d // block_n, split),
        in_specs=[
            pl.BlockSpec((1, tp, ks), lambda i, j, s: (i, 0, s)),
            pl.BlockSpec((ks, block_n), lambda i, j, s: (s, j)),
            pl.BlockSpec((1, 1, block_n), lambda i, j, s: (i, 2, j)),
            pl.BlockSpec((1, tp, block_n), lambda i, j, s: (i, 0, j)),
        ],
        out_specs=pl.BlockSpec((1, tp, block_n), lambda i, j, s: (i, 0, j)),
        out_shape=jax.ShapeDtypeStruct(x.shape, jnp.float32),
        input_output_aliases={3: 0},
        interpret=interpret,
        compiler_params=_params(interpret, num_warps, num_stages),
    )(a, w.astype(a.dtype), mod, x.astype(jnp.float32))


def rope_tables(positions: Int[Array, "b tp"], head_dim: int, max_wavelength: float = 10_000.0):
    """`cos`, `sin` `[b, tp, head_dim / 2]` of `pi05.nn.rope.apply_rope` at these positions (float32)."""
    half = head_dim // 2
    timescale = jnp.asarray(max_wavelength, jnp.float32) ** (
        (2.0 / head_dim) * jnp.arange(half, dtype=jnp.float32)
    )
    radians = positions.astype(jnp.float32)[..., None] / timescale[None, None, :]
    return jnp.cos(radians), jnp.sin(radians)


class Tiles(eqx.Module):
    """The kernels' tilings (static): `(block_n, block_k[, split])` per GEMM; the attention's `(block_t,
    block_k, combine_t, combine_h)` (rows and keys per program, the merge's rows and columns)."""

    qkv: tuple[int, int] = eqx.field(static=True, default=(16, 128))
    attention: tuple[int, int, int, int] = eqx.field(static=True, default=(64, 64, 16, 64))
    o: tuple[int, int, int] = eqx.field(static=True, default=(32, 128, 2))
    gate_up: tuple[int, int] = eqx.field(static=True, default=(32, 128))
    down: tuple[int, int, int] = eqx.field(static=True, default=(32, 128, 2))
    one_pass: bool = eqx.field(static=True, default=False)  # see `norm_pair_matmul`


def expert_layer(
    x: Float[Array, "b tp d"],
    weights: dict[str, Array],
    mods: tuple[Array, Array],
    rope: tuple[Array, Array],
    cache: tuple[Array, Array],
    masks: tuple[Array, Array],
    *,
    q_heads: int,
    kv_heads: int,
    tiles: Tiles | None = None,
    interpret: bool = False,
) -> Float[Array, "b tp d"]:
    """One expert layer (five kernels, see the module doc) on the float32 residual `x`.

    `weights`: "qkv" `(d, (n + 2k)·h)`, "o" `(n·h, d)`, "gate_up" `(d, 2f)`, "down" `(f, d)` (a
    `FusedStreamBlock`'s); `mods`: the attention and MLP norms' `(scale, shift, gate)`, each `[b, 3, d]`;
    `rope`: `rope_tables` at the tokens' positions; `cache`: this layer's prefix keys and values
    `[b, sp, k, h]`; `masks`: int8 `[b, tp, sp]` to the prefix and `[b, tp, tp]` among the tokens."""
    tiles = Tiles() if tiles is None else tiles
    attn_mod, ffw_mod = mods
    groups = q_heads + 2 * kv_heads
    qn, qk = tiles.qkv
    qkv = norm_pair_matmul(
        x,
        attn_mod,
        weights["qkv"],
        "rope",
        groups=groups,
        q_heads=q_heads,
        rope_heads=q_heads + kv_heads,
        cos=rope[0],
        sin=rope[1],
        block_n=qn,
        block_k=qk,
        one_pass=tiles.one_pass,
        interpret=interpret,
    )
    bt, bk, ct, ch = tiles.attention
    a = flow_attend(
        qkv,
        *cache,
        *masks,
        q_heads=q_heads,
        block_t=bt,
        block_k=bk,
        combine_t=ct,
        combine_h=ch,
        interpret=interpret,
    )
    on, ok, osp = tiles.o
    x = matmul_residual(x, a, weights["o"], attn_mod, block_n=on, block_k=ok, split=osp, interpret=interpret)
    gn, gk = tiles.gate_up
    h = norm_pair_matmul(
        x,
        ffw_mod,
        weights["gate_up"],
        "geglu",
        block_n=gn,
        block_k=gk,
        one_pass=tiles.one_pass,
        interpret=interpret,
    )
    dn, dk, dsp = tiles.down
    return matmul_residual(
        x, h, weights["down"], ffw_mod, block_n=dn, block_k=dk, split=dsp, interpret=interpret
    )
