"""The flow steps' expert stream as `pi05.nn.flow_layer`'s five kernels per layer (`flow_impl="fused"`).

`fused_velocity(model, obs, cache, visible, start)` is the Euler loop's `v(x, t, modulation)` over a
read-only prefix cache: the same velocity as `pi05.vla.expert_velocity`, up to bf16 rounding (the
residual stream is float32 here), with the expert's 18 layers each run as five Pallas kernels instead of
~17 XLA ones. What does not change per step is prepared once per call: the prefix caches padded to the
attention's key blocks, the int8 masks, the RoPE tables and the weights in the kernels' layout.

It needs an unstacked model (`pi05.unstack_layers`: fused QKV and gate/up matrices) and a head dim of at
least 32 (RoPE's halves are tiles of >= 16 columns). π0's plain RMSNorm runs as the adaptive norm with
scale from its weights, no shift and a unit gate. Off a GPU the kernels run in Pallas's interpreter.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from pi05.gemma import FusedStreamBlock, StreamModulation
from pi05.nn import KVCache, flow_layer, make_attn_mask
from pi05.nn.norm import AdaRMSNorm, Modulation, RMSNorm

if TYPE_CHECKING:
    from pi05.vla import VLA, Observation

KEY_BLOCK = 64  # the prefix cache is padded to a multiple of it (and of the attention's key block)
TILES = (
    flow_layer.Tiles()
)  # the tilings `fused_velocity` starts from (`benchmarks/inference.py --flow-tiles`)


def tiles_for(d: int, head_dim: int, mlp: int, tp: int) -> flow_layer.Tiles:
    """The default tilings, narrowed where a small model's dims are smaller than a tile."""
    t = TILES

    def fit(block, dim):
        while block > 16 and dim % block:
            block //= 2
        return min(block, dim)

    half = head_dim // 2
    qn, qk = t.qkv
    on, ok, osp = t.o
    gn, gk = t.gate_up
    dn, dk, dsp = t.down
    bt, bk, ct, ch = t.attention
    return flow_layer.Tiles(
        qkv=(fit(qn, half), fit(qk, d)),
        attention=(min(bt, tp), bk, min(ct, tp), min(ch, head_dim)),
        o=(fit(on, d), fit(ok, d), osp),
        gate_up=(fit(gn, mlp), fit(gk, d)),
        down=(fit(dn, d), fit(dk, mlp // dsp), dsp),
        one_pass=t.one_pass,
    )


def _norm_mods(norm, mod: Array | None, b: int, dt) -> Array:
    """`[b, 3, d]` float32 (scale, shift, gate) of a layer's norm: the adaptive one's precomputed values, or
    the plain RMSNorm's weight with no shift and a unit gate."""
    if isinstance(norm, AdaRMSNorm):
        if mod is None:
            raise ValueError("flow_impl='fused': an adaptive expert needs its modulations (flow_modulations)")
        d = mod.shape[-1] // 3
        return mod.astype(dt).astype(jnp.float32).reshape(b, 3, d)
    assert isinstance(norm, RMSNorm)
    d = norm.scale.shape[0]
    one = jnp.stack([norm.scale.astype(jnp.float32), jnp.zeros((d,)), jnp.ones((d,))])
    return jnp.broadcast_to(one[None], (b, 3, d))


def fused_velocity(
    model: VLA,
    obs: Observation,
    cache: KVCache,
    visible: Bool[Array, "b s"],
    start: Int[Array, " b"],
):
    """`v(x, t, modulation=None)` of the expert over `cache` (per layer) through the fused layer kernels."""
    from pi05.vla import embed_suffix, present

    cfg = model.config
    head = model.head
    if head is None or not isinstance(model.llm.blocks, tuple):
        raise ValueError(
            "flow_impl='fused': expected an unstacked model with an expert (pi05.unstack_layers)"
        )
    blocks = [blk.streams[1] for blk in model.llm.blocks]
    if not all(isinstance(s, FusedStreamBlock) for s in blocks):
        raise ValueError(
            "flow_impl='fused': the expert's blocks must be in the fused layout (unstack_layers)"
        )
    if not cache.per_layer:
        raise ValueError("flow_impl='fused': expected a per-layer KV cache (an unstacked model's)")
    ex = cfg.expert
    assert ex is not None
    if ex.head_dim < 32:
        raise ValueError(
            f"flow_impl='fused': expected head_dim >= 32 (RoPE halves of >= 16), got {ex.head_dim}"
        )
    b = obs.batch_size
    dt = cfg.compute_dtype
    t = head_t = cfg.head.suffix_len(cfg.action_horizon)  # type: ignore[union-attr]
    tp = max(16, pl_next_pow2(t))
    s = cache.capacity
    block = max(KEY_BLOCK, TILES.attention[1])
    sp = -(-s // block) * block
    if visible.shape != (b, s):
        raise ValueError(f"visible: expected shape {(b, s)}, got {visible.shape}")

    def pad_slots(a):
        return jnp.pad(a.astype(dt), ((0, 0), (0, sp - s), (0, 0), (0, 0))) if sp != s else a.astype(dt)

    caches = [(pad_slots(k), pad_slots(v)) for k, v in zip(cache.k, cache.v, strict=True)]
    weights = [
        {
            "qkv": s_.qkv.astype(dt),
            "o": s_.o.astype(dt),
            "gate_up": s_.mlp.gate_up.astype(dt),
            "down": s_.mlp.linear.astype(dt),
        }
        for s_ in blocks
    ]
    mask_prefix = jnp.pad(visible, ((0, 0), (0, sp - s)))[:, None, :]
    mask_prefix = jnp.broadcast_to(mask_prefix, (b, tp, sp)).astype(jnp.int8)
    rows = jnp.arange(tp) < t
    mask_prefix = mask_prefix * rows[None, :, None].astype(jnp.int8)
    positions = start[:, None] + jnp.arange(tp, dtype=jnp.int32)[None, :]
    rope = flow_layer.rope_tables(positions, ex.head_dim)
    tiles = tiles_for(ex.width, ex.head_dim, ex.mlp_dim, tp)
    interpret = _interpret()
    final_norm = model.llm.final_norms[1]

    def velocity(x_t: Float[Array, "b h a"], time, modulation: StreamModulation | None = None):
        suffix = embed_suffix(model, obs, x_t, jnp.broadcast_to(time, (b,)))
        if modulation is None and suffix.cond is not None:
            modulation = model.llm.modulations([None, suffix.cond])[1]
        self_mask = jnp.pad(
            make_attn_mask(jnp.ones((b, t), bool), suffix.ar_mask), ((0, 0), (0, tp - t), (0, tp - t))
        )
        x = jnp.pad(suffix.tokens.astype(jnp.float32), ((0, 0), (0, tp - t), (0, 0)))
        for i, (s_, w) in enumerate(zip(blocks, weights, strict=True)):
            mods = (
                _norm_mods(s_.attn_norm, None if modulation is None else modulation.attn[i], b, dt),
                _norm_mods(s_.ffw_norm, None if modulation is None else modulation.ffw[i], b, dt),
            )
            x = flow_layer.expert_layer(
                x,
                w,
                mods,
                rope,
                caches[i],
                (mask_prefix, self_mask.astype(jnp.int8)),
                q_heads=ex.num_heads,
                kv_heads=ex.num_kv_heads,
                tiles=tiles,
                interpret=interpret,
            )
        out = x[:, :head_t].astype(dt)
        fin = None if modulation is None else Modulation(modulation.final)
        out = final_norm(out, fin)[0]
        return head.velocity(present(out), cfg.action_horizon).astype(jnp.float32)

    return velocity


def _interpret() -> bool:
    """Pallas's interpreter off a GPU."""
    return jax.devices()[0].platform != "gpu"


def pl_next_pow2(n: int) -> int:
    return 1 << max(0, (n - 1).bit_length())
