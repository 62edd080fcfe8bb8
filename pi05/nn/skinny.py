"""A matmul for few rows and large weights (a flow step's 50 action tokens): split-K Pallas kernel.

At batch 1 each of the expert's GEMMs multiplies ~50 rows by a 2-17 MB weight, so its time is the
weight read. XLA's kernels tile the output columns only: a `(4096, 1024)` weight in 128-column tiles
is read by 8 thread blocks of the GPU's 132, far too few to keep the memory system busy. This kernel
also splits the reduction (K) axis, so `N / block_n × split` blocks each stream a `(K / split,
block_n)` slab, and it returns the `split` partial sums in float32: the caller adds them, which XLA
fuses into the elementwise op that follows (a residual, an activation), so no extra kernel runs.

`skinny_matmul(x, w)` is the plain `x @ w` (float32 out) on every backend: the kernel on a GPU (Triton),
Pallas's interpreter elsewhere when `interpret=True` (the tests), else `jnp.dot`.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pltriton
from jaxtyping import Array, Float


def _kernel(x_ref, w_ref, o_ref, *, block_k: int):
    steps = x_ref.shape[1] // block_k

    def body(i, acc):
        xs = x_ref[:, pl.ds(i * block_k, block_k)]
        ws = w_ref[pl.ds(i * block_k, block_k), :]
        return acc + jnp.dot(xs, ws, preferred_element_type=jnp.float32)

    acc = jax.lax.fori_loop(0, steps, body, jnp.zeros(o_ref.shape[1:], jnp.float32))
    o_ref[0] = acc


def _check(x, w, block_n, block_k, split):
    k = x.shape[1]
    if w.ndim != 2 or w.shape[0] != k:
        raise ValueError(f"skinny_matmul: w expected shape ({k}, n), got {w.shape}")
    n = w.shape[1]
    if n % block_n or k % split or (k // split) % block_k:
        raise ValueError(
            f"skinny_matmul: expected n % block_n == 0 and (k / split) % block_k == 0, got n={n}, k={k}, "
            f"block_n={block_n}, split={split}, block_k={block_k}"
        )


@functools.partial(
    jax.jit, static_argnames=("block_n", "block_k", "split", "num_warps", "num_stages", "interpret")
)
def skinny_partials(
    x: Float[Array, "m k"],
    w: Float[Array, "kw n"],
    *,
    block_n: int = 64,
    block_k: int = 128,
    split: int = 4,
    num_warps: int = 4,
    num_stages: int = 3,
    interpret: bool = False,
) -> Float[Array, "split m n"]:
    """The `split` float32 partial products of `x @ w` over K (sum them over axis 0 for `x @ w`)."""
    _check(x, w, block_n, block_k, split)
    m, k = x.shape
    n = w.shape[1]
    mp = max(16, pl.next_power_of_2(m))  # Triton's dot wants >= 16 rows, powers of two
    xp = jnp.pad(x, ((0, mp - m), (0, 0))) if mp != m else x
    ks = k // split
    out = pl.pallas_call(
        functools.partial(_kernel, block_k=block_k),
        grid=(n // block_n, split),
        in_specs=[
            pl.BlockSpec((mp, ks), lambda j, s: (0, s)),
            pl.BlockSpec((ks, block_n), lambda j, s: (s, j)),
        ],
        out_specs=pl.BlockSpec((1, mp, block_n), lambda j, s: (s, 0, j)),
        out_shape=jax.ShapeDtypeStruct((split, mp, n), jnp.float32),
        interpret=interpret,
        compiler_params=None
        if interpret
        else pltriton.CompilerParams(num_warps=num_warps, num_stages=num_stages),
    )(xp, w.astype(x.dtype))
    return out[:, :m]


def skinny_matmul(x: Float[Array, "m k"], w: Float[Array, "kw n"], *, interpret: bool = False, **kw) -> Array:
    """`x @ w` in float32 through `skinny_partials` on a GPU (or `interpret`), `jnp.dot` elsewhere."""
    if interpret or jax.devices()[0].platform == "gpu":
        return skinny_partials(x, w, interpret=interpret, **kw).sum(0)
    return jnp.dot(x, w.astype(x.dtype), preferred_element_type=jnp.float32)
