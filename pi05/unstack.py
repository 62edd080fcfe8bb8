"""Inference layout: each layer's weights in their own buffers instead of slices of stacked arrays.

    model = pi05.unstack_layers(model)      # once, eagerly (outside jit), after loading / casting
    actions = jax.jit(pi05.sample_actions)(model, obs, noise=noise)
    pi05.stack_layers(model)                # back to the stacked layout (weights.save / to_openpi do it)

Why: the stacked layout (`[L, ...]` leaves, run by `lax.scan`) is what training, LoRA and checkpoints
want, but every use of layer l at inference is a slice `w[l]` of a parameter. Where the consumer is a
library GEMM, XLA copies the slice out on every call: on an H100 the unrolled full-size π0.5 spent
2.4 ms of a 13.5 ms prefill and ~2.3 ms per decoded token in `memcpy128` kernels, the size of the
backbone's MLP weights (see README, section benchmarks). The GeGLU's `gating[0]` / `gating[1]` are
slices too. The per-layer weights also take a GEMM-friendly form: each mixture stream's Q, K and V
become one `(d, (n + 2k)·h)` matrix and its gate and up one `(d, 2f)` matrix (`FusedStreamBlock`,
`FusedGeGLU`), and SigLIP's Q, K and V one `(w, 3w)` matrix (`FusedAttention`): one GEMM where there
were three, which matters most in the flow steps, whose 50-row GEMMs cannot fill the GPU alone.

The unstacked model is the same pytree type (`VLA`) with `vision.blocks` and `llm.blocks` tuples of
per-layer blocks; `Siglip.encode` and `Mixture.__call__` run a tuple with a Python loop (always
unrolled, so compile time grows with depth, as `unroll=True` does). Every `pi05` entry point
(`sample_actions`, `generate`, `infer`, `compute_loss`, `with_config`, export) takes either layout.
"""

from __future__ import annotations

from collections.abc import Iterator

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import core as jax_core

from pi05.gemma import FusedStreamBlock, StreamBlock
from pi05.siglip import FusedAttention, MultiHeadAttention


def _check_concrete(tree, caller: str) -> None:
    for x in jax.tree.leaves(tree):
        if isinstance(x, jax_core.Tracer):
            raise ValueError(
                f"{caller}: expected concrete arrays (call it once, outside jit); got a traced value "
                f"{x.aval} — inside jit the per-layer slices would be copied on every call again"
            )


def _split[M: eqx.Module](stacked: M, depth: int) -> Iterator[M]:
    """Layer i of every array leaf, each a new buffer (an eager slice copies once, here), one layer
    at a time, so a caller that converts each layer keeps only one unconverted layer alive."""
    dynamic, static = eqx.partition(stacked, eqx.is_array)
    for i in range(depth):
        yield eqx.combine(jax.tree.map(lambda x, i=i: x[i], dynamic), static)


def _join[M: eqx.Module](layers: tuple[M, ...]) -> M:
    dynamic = [eqx.filter(b, eqx.is_array) for b in layers]
    static = eqx.partition(layers[0], eqx.is_array)[1]
    return eqx.combine(jax.tree.map(lambda *xs: jnp.stack(xs), *dynamic), static)


def _fuse(block):
    """Every stream of one mixture layer → `FusedStreamBlock` (Q/K/V one matrix, gate/up one matrix)."""
    fused = tuple(s.fused() if isinstance(s, StreamBlock) else s for s in block.streams)
    return eqx.tree_at(lambda b: b.streams, block, fused)


def _unfuse(block):
    streams = tuple(s.unfused() if isinstance(s, FusedStreamBlock) else s for s in block.streams)
    return eqx.tree_at(lambda b: b.streams, block, streams)


def _fuse_attn(block):
    """One SigLIP layer's attention → `FusedAttention` (Q/K/V one matrix)."""
    return (
        eqx.tree_at(lambda b: b.attn, block, block.attn.fused())
        if isinstance(block.attn, MultiHeadAttention)
        else block
    )


def _unfuse_attn(block):
    return (
        eqx.tree_at(lambda b: b.attn, block, block.attn.unfused())
        if isinstance(block.attn, FusedAttention)
        else block
    )


def is_unstacked(model) -> bool:
    """Whether `model`'s layers are per-layer tuples (`unstack_layers`) rather than stacked arrays."""
    return isinstance(model.llm.blocks, tuple) and isinstance(model.vision.blocks, tuple)


def unstack_layers[M: eqx.Module](model: M) -> M:
    """The same model with each layer (SigLIP and the mixture) in its own buffers; see the module doc.

    Eager and one-off: it copies every layer weight once (peak memory = twice the model's layer
    weights, plus one layer, until the stacked model is dropped). Idempotent.
    """
    vision, llm = model.vision, model.llm  # type: ignore[attr-defined]
    if is_unstacked(model):
        return model
    _check_concrete((vision.blocks, llm.blocks), "unstack_layers")
    vblocks = vision.blocks if isinstance(vision.blocks, tuple) else _split(vision.blocks, vision.depth)
    lblocks = llm.blocks if isinstance(llm.blocks, tuple) else _split(llm.blocks, llm.depth)
    vblocks = tuple(_fuse_attn(b) for b in vblocks)  # fused as split: one unfused layer alive at a time
    lblocks = tuple(_fuse(b) for b in lblocks)
    return eqx.tree_at(lambda m: (m.vision.blocks, m.llm.blocks), model, (vblocks, lblocks))


def stack_layers[M: eqx.Module](model: M) -> M:
    """Inverse of `unstack_layers`: the stacked layout of training and checkpoints. Idempotent."""
    vision, llm = model.vision, model.llm  # type: ignore[attr-defined]
    vblocks = (
        _join(tuple(_unfuse_attn(b) for b in vision.blocks))
        if isinstance(vision.blocks, tuple)
        else vision.blocks
    )
    lblocks = _join(tuple(_unfuse(b) for b in llm.blocks)) if isinstance(llm.blocks, tuple) else llm.blocks
    if vblocks is vision.blocks and lblocks is llm.blocks:
        return model
    return eqx.tree_at(lambda m: (m.vision.blocks, m.llm.blocks), model, (vblocks, lblocks))
