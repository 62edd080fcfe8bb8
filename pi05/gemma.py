"""Gemma-style *mixture* transformer: several token streams, one weight set each, one joint attention.

Each stream has its own norms, Q/KV/O projections and GeGLU MLP; at every layer the queries, keys and values
of all present streams are concatenated along the sequence and attend jointly under one explicit mask, then
split back. π0 / π0.5 use two streams (the PaliGemma backbone and the action expert); π0-FAST uses one.
A stream whose input is `None` is skipped, which is how the prefix is run alone (filling the KV cache) and
the action expert alone (reading it).

Departures from the single-stream Gemma: the norm of a stream is chosen by composition (RMSNorm, or
AdaRMSNorm with a conditioning vector for π0.5's expert), and residual branches are multiplied by the
adaRMS gate when there is one. Layers are stacked on a leading axis (built with `filter_vmap`, run with
`lax.scan`: compile time flat in depth), with a configurable remat policy. For inference, `blocks` may
instead be a tuple of per-layer blocks with their own buffers (`pi05.unstack_layers`), run by a Python
loop: no layer's weights are sliced out of a stacked array, which XLA would copy on every call.

Axis letters: B batch, T query length, S key length, D width, N heads, K kv heads, H head dim, F MLP width,
L layers.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

from pi05._util import assemble
from pi05.nn import (
    AdaRMSNorm,
    Embedder,
    FusedGeGLU,
    GeGLU,
    KVCache,
    Modulation,
    RMSNorm,
    apply_rope,
    attend,
    dense_init,
)
from pi05.nn.attention import AttentionImpl

# "full": save nothing per layer (replay it in the backward pass); "dots": save every matmul without
# batch dims; "mlp": save the feed-forward's gate and up projections only (named in `GeGLU`): the
# replay skips 2 of the layer's 3 widest GEMMs for 2 x mlp_dim values per token and layer (SigLIP's
# MLP has no named values, so there "mlp" saves nothing, like "full").
Remat = Literal["none", "full", "dots", "mlp"]


@dataclasses.dataclass(frozen=True, kw_only=True)
class GemmaConfig:
    """One stream's sizes (a Gemma variant)."""

    width: int
    depth: int
    mlp_dim: int
    num_heads: int
    num_kv_heads: int
    head_dim: int

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, int) or v <= 0:
                raise ValueError(f"GemmaConfig.{f.name}: expected a positive int, got {v!r}")
        if self.num_heads % self.num_kv_heads:
            raise ValueError(
                f"GemmaConfig.num_heads: expected a multiple of num_kv_heads={self.num_kv_heads}, "
                f"got {self.num_heads}"
            )


GEMMA_PRESETS: dict[str, GemmaConfig] = {
    "gemma_2b": GemmaConfig(width=2048, depth=18, mlp_dim=16_384, num_heads=8, num_kv_heads=1, head_dim=256),
    "gemma_300m": GemmaConfig(width=1024, depth=18, mlp_dim=4096, num_heads=8, num_kv_heads=1, head_dim=256),
    "dummy": GemmaConfig(width=64, depth=4, mlp_dim=128, num_heads=8, num_kv_heads=1, head_dim=16),
}


def gemma_preset(name: str, **overrides) -> GemmaConfig:
    from pi05._util import lookup

    return dataclasses.replace(lookup(GEMMA_PRESETS, name, "Gemma variant"), **overrides)


def _norm(width: int, cond_dim: int | None, key: PRNGKeyArray) -> RMSNorm | AdaRMSNorm:
    return RMSNorm(width) if cond_dim is None else AdaRMSNorm(width, cond_dim, key=key)


class StreamBlock(eqx.Module):
    """One stream's weights in one layer."""

    attn_norm: RMSNorm | AdaRMSNorm
    q: Float[Array, "n d h"]
    kv: Float[Array, "2 k d h"]
    o: Float[Array, "n h d"]
    ffw_norm: RMSNorm | AdaRMSNorm
    mlp: GeGLU

    def __init__(self, cfg: GemmaConfig, cond_dim: int | None, *, key: PRNGKeyArray):
        kq, kkv, ko, kmlp, kn1, kn2 = jr.split(key, 6)
        d, n, k, h = cfg.width, cfg.num_heads, cfg.num_kv_heads, cfg.head_dim
        self.attn_norm = _norm(d, cond_dim, kn1)
        self.q = dense_init(kq, (n, d, h), d)
        self.kv = dense_init(kkv, (2, k, d, h), d)
        self.o = dense_init(ko, (n, h, d), n * h)
        self.ffw_norm = _norm(d, cond_dim, kn2)
        self.mlp = GeGLU(d, cfg.mlp_dim, key=kmlp)

    def project(self, h: Float[Array, "b t d"]) -> tuple[Array, Array, Array]:
        """Queries `[b, t, n, h]`, keys and values `[b, t, k, h]` (before RoPE)."""
        q = jnp.einsum("btd,ndh->btnh", h, self.q.astype(h.dtype))
        kv = jnp.einsum("bsd,jkdh->jbskh", h, self.kv.astype(h.dtype))
        return q, kv[0], kv[1]

    def output(self, a: Float[Array, "b t n h"]) -> Float[Array, "b t d"]:
        return jnp.einsum("btnh,nhd->btd", a, self.o.astype(a.dtype))

    def fused(self) -> FusedStreamBlock:
        """These weights in the inference layout (`pi05.unstack_layers`); `unfused` inverts it."""
        n, d, h = self.q.shape
        k = self.kv.shape[1]
        q = jnp.transpose(self.q, (1, 0, 2)).reshape(d, n * h)
        kv = jnp.transpose(self.kv, (2, 0, 1, 3)).reshape(d, 2 * k * h)
        assert isinstance(self.mlp, GeGLU)
        return FusedStreamBlock(
            attn_norm=self.attn_norm,
            qkv=jnp.concatenate([q, kv], axis=1),
            o=self.o.reshape(n * h, d),
            ffw_norm=self.ffw_norm,
            mlp=FusedGeGLU.from_gating(self.mlp.gating, self.mlp.linear),
            num_heads=n,
            num_kv_heads=k,
        )


class FusedStreamBlock(eqx.Module):
    """A `StreamBlock` in the inference layout (`pi05.unstack_layers`): the same weights, fewer GEMMs.

    Q, K and V are one `(d, (n + 2k)·h)` matrix and the MLP's gate and up one `(d, 2f)` matrix, each read
    by a single GEMM with no transpose: at a flow step's 50 rows per layer every GEMM is a weight read too
    small to fill the GPU, so three (or two) of them become one. O is `(n·h, d)`, a plain 2-D GEMM.
    """

    attn_norm: RMSNorm | AdaRMSNorm
    qkv: Float[Array, "d e"]
    o: Float[Array, "nh d"]
    ffw_norm: RMSNorm | AdaRMSNorm
    mlp: FusedGeGLU
    num_heads: int = eqx.field(static=True)
    num_kv_heads: int = eqx.field(static=True)

    @property
    def head_dim(self) -> int:
        return self.qkv.shape[1] // (self.num_heads + 2 * self.num_kv_heads)

    def project(self, h: Float[Array, "b t d"]) -> tuple[Array, Array, Array]:
        b, t, _ = h.shape
        n, k, hd = self.num_heads, self.num_kv_heads, self.head_dim
        y = jnp.einsum("btd,de->bte", h, self.qkv.astype(h.dtype))
        q = y[..., : n * hd].reshape(b, t, n, hd)
        kk = y[..., n * hd : (n + k) * hd].reshape(b, t, k, hd)
        v = y[..., (n + k) * hd :].reshape(b, t, k, hd)
        return q, kk, v

    def output(self, a: Float[Array, "b t n h"]) -> Float[Array, "b t d"]:
        b, t, n, h = a.shape
        return jnp.einsum("bte,ed->btd", a.reshape(b, t, n * h), self.o.astype(a.dtype))

    def unfused(self) -> StreamBlock:
        """Back to the training / checkpoint layout, exactly (the inverse of `StreamBlock.fused`)."""
        n, k, hd = self.num_heads, self.num_kv_heads, self.head_dim
        d = self.qkv.shape[0]
        q = jnp.transpose(self.qkv[:, : n * hd].reshape(d, n, hd), (1, 0, 2))
        kv = jnp.transpose(self.qkv[:, n * hd :].reshape(d, 2, k, hd), (1, 2, 0, 3))
        return assemble(
            StreamBlock,
            attn_norm=self.attn_norm,
            q=q,
            kv=kv,
            o=self.o.reshape(n, hd, d),
            ffw_norm=self.ffw_norm,
            mlp=assemble(GeGLU, gating=self.mlp.gating(), linear=self.mlp.linear),
        )


class StreamModulation(eqx.Module):
    """One adaptive stream's norm modulations computed ahead for every layer (see `Mixture.modulations`).

    `flow_modulations` stacks one per Euler step on a leading axis (`*s`), which the flow loop slices.
    """

    attn: Float[Array, "*s l b m"]
    ffw: Float[Array, "*s l b m"]
    final: Float[Array, "*s b m"]


Cond = Array | StreamModulation | None  # per stream: a conditioning vector, precomputed modulations, or none


def _residual(x: Array, y: Array, gate: Array | None) -> Array:
    return x + y if gate is None else x + y * gate.astype(y.dtype)


class MixtureBlock(eqx.Module):
    """One layer of every stream, meeting in joint attention."""

    streams: tuple[StreamBlock | FusedStreamBlock, ...]  # fused only in an unstacked model
    attn_impl: AttentionImpl = eqx.field(static=True, default="xla")

    def __call__(
        self,
        xs: Sequence[Array | None],
        conds: Sequence[Array | tuple[Modulation, Modulation] | None],
        positions: Int[Array, "b t"],
        mask: Bool[Array, "b t s"],
        cache: tuple[Array, Array] | None,
        cache_end: Int[Array, ""] | None,
    ) -> tuple[list[Array | None], tuple[Array, Array]]:
        present = [i for i, x in enumerate(xs) if x is not None]
        # A stream's cond is one vector for both norms, or this layer's two precomputed modulations.
        attn_conds = [c[0] if isinstance(c, tuple) else c for c in conds]
        ffw_conds = [c[1] if isinstance(c, tuple) else c for c in conds]
        qs, ks, vs, gates = [], [], [], {}
        for i in present:
            s, x = self.streams[i], xs[i]
            assert x is not None
            h, gates[i] = s.attn_norm(x, attn_conds[i])
            q_i, k_i, v_i = s.project(h)
            qs.append(q_i)
            ks.append(k_i)
            vs.append(v_i)
        q = jnp.concatenate(qs, axis=1)
        k = apply_rope(jnp.concatenate(ks, axis=1), positions)
        v = jnp.concatenate(vs, axis=1)
        q = apply_rope(q, positions) * jnp.asarray(q.shape[-1] ** -0.5, q.dtype)
        new_kv = (k, v)
        if cache is not None:
            ck, cv = cache
            if cache_end is None:
                k = jnp.concatenate([ck.astype(k.dtype), k], axis=1)
                v = jnp.concatenate([cv.astype(v.dtype), v], axis=1)
            else:
                start = (jnp.int32(0), cache_end, jnp.int32(0), jnp.int32(0))
                k = jax.lax.dynamic_update_slice(ck, k.astype(ck.dtype), start)
                v = jax.lax.dynamic_update_slice(cv, v.astype(cv.dtype), start)
                new_kv = (k, v)
                k, v = k.astype(q.dtype), v.astype(q.dtype)
        attn = attend(q, k, v, mask, self.attn_impl)
        out: list[Array | None] = [None] * len(xs)
        offset = 0
        for i in present:
            s, x = self.streams[i], xs[i]
            assert x is not None
            a = attn[:, offset : offset + x.shape[1]]
            offset += x.shape[1]
            x = _residual(x, s.output(a), gates[i])
            h, gate = s.ffw_norm(x, ffw_conds[i])
            out[i] = _residual(x, s.mlp(h), gate)
        return out, new_kv


_POLICIES = {
    "full": jax.checkpoint_policies.nothing_saveable,
    "dots": jax.checkpoint_policies.dots_with_no_batch_dims_saveable,
    "mlp": jax.checkpoint_policies.save_only_these_names("mlp_gate", "mlp_up"),
}


class Mixture(eqx.Module):
    """The stacked mixture transformer with its token embedder (stream 0) and per-stream final norms."""

    embedder: Embedder
    # Stacked (every leaf has a leading layer axis L; training, checkpoints) or one block per layer.
    blocks: MixtureBlock | tuple[MixtureBlock, ...]
    final_norms: tuple[RMSNorm | AdaRMSNorm, ...]
    remat: Remat = eqx.field(static=True, default="none")
    unroll: bool = eqx.field(static=True, default=False)

    def __init__(
        self,
        configs: Sequence[GemmaConfig],
        cond_dims: Sequence[int | None],
        vocab_size: int,
        *,
        key: PRNGKeyArray,
        remat: Remat = "none",
        attn_impl: AttentionImpl = "xla",
    ):
        if len(configs) != len(cond_dims):
            raise ValueError(
                f"cond_dims: expected {len(configs)} entries (one per stream), got {len(cond_dims)}"
            )
        first = configs[0]
        for i, c in enumerate(configs):
            if (c.depth, c.num_heads, c.num_kv_heads, c.head_dim) != (
                first.depth,
                first.num_heads,
                first.num_kv_heads,
                first.head_dim,
            ):
                raise ValueError(
                    f"stream {i}: depth/heads/kv heads/head dim must match stream 0 for joint attention; "
                    f"expected {(first.depth, first.num_heads, first.num_kv_heads, first.head_dim)}, "
                    f"got {(c.depth, c.num_heads, c.num_kv_heads, c.head_dim)}"
                )
        kemb, kblocks, knorm = jr.split(key, 3)

        def make_block(k):
            ks = jr.split(k, len(configs))
            return MixtureBlock(
                tuple(StreamBlock(c, cd, key=kk) for c, cd, kk in zip(configs, cond_dims, ks, strict=True)),
                attn_impl,
            )

        self.embedder = Embedder(vocab_size, first.width, key=kemb)
        self.blocks = eqx.filter_vmap(make_block)(jr.split(kblocks, first.depth))
        nks = jr.split(knorm, len(configs))
        self.final_norms = tuple(
            _norm(c.width, cd, k) for c, cd, k in zip(configs, cond_dims, nks, strict=True)
        )
        self.remat = remat

    @property
    def depth(self) -> int:
        if isinstance(self.blocks, tuple):
            return len(self.blocks)
        return self.blocks.streams[0].o.shape[0]

    @property
    def stacked(self) -> bool:
        """Whether the layers are stacked on a leading axis (else a tuple, see `pi05.unstack_layers`)."""
        return not isinstance(self.blocks, tuple)

    def __call__(
        self,
        xs: Sequence[Float[Array, "b _ _"] | None],
        positions: Int[Array, "b t"],
        mask: Bool[Array, "b t s"],
        conds: Sequence[Cond] | None = None,
        cache: KVCache | None = None,
    ) -> tuple[list[Array | None], KVCache]:
        """Run the present streams jointly.

        `conds[i]` conditions stream i's adaptive norms: a vector `[b, c]`, or a `StreamModulation` from
        `modulations` (the same values, computed ahead).

        Returns the per-stream outputs after the final norms and the KV cache: the keys/values of this call
        (no cache given), the same cache unchanged (read-only extension), or the updated buffer (append).
        """
        n = len(self.final_norms)
        if len(xs) != n:
            raise ValueError(f"xs: expected one entry per stream ({n}), got {len(xs)}")
        conds = [None] * n if conds is None else list(conds)
        t = sum(x.shape[1] for x in xs if x is not None)
        b = next(x.shape[0] for x in xs if x is not None)
        if positions.shape != (b, t):
            raise ValueError(f"positions: expected shape {(b, t)}, got {positions.shape}")
        if cache is None:
            s = t
        elif cache.end is None:
            s = cache.capacity + t
        else:
            s = cache.capacity
        if mask.shape != (b, t, s):
            raise ValueError(f"mask: expected shape {(b, t, s)} (batch, queries, keys), got {mask.shape}")

        end = None if cache is None else cache.end
        pre = [(c.attn, c.ffw) if isinstance(c, StreamModulation) else None for c in conds]

        def run(block, carry, kv, mods):
            layer_conds = [
                c if m is None else (Modulation(m[0]), Modulation(m[1]))
                for c, m in zip(conds, mods, strict=True)
            ]
            return block(carry, layer_conds, positions, mask, kv, end)

        if self.remat != "none":
            run = jax.checkpoint(run, policy=_POLICIES[self.remat])
        if isinstance(self.blocks, tuple):
            # One block per layer, each with its own weight buffers: a straight-line program whose GEMMs
            # read the parameters in place. The cache it returns is per layer too (each layer's keys in
            # their own buffer: no stacking, no slicing back); a stacked cache given is sliced per layer.
            outs, ks, vs = list(xs), [], []
            for i, block in enumerate(self.blocks):
                kv_i = None if cache is None else cache.layer(i)
                outs, (k_i, v_i) = run(block, outs, kv_i, jax.tree.map(lambda a, i=i: a[i], pre))
                ks.append(k_i)
                vs.append(v_i)
            ks, vs = tuple(ks), tuple(vs)
        else:
            if cache is not None:
                cache = cache.stacked()
            layer_kv = None if cache is None else (cache.k, cache.v)
            dynamic, static = eqx.partition(self.blocks, eqx.is_array)

            def body(carry, layer):
                params, kv, mods = layer
                return run(eqx.combine(params, static), carry, kv, mods)

            # Unrolled (inference on a GPU): one straight-line program, no per-layer loop overhead.
            unroll = self.depth if self.unroll else 1
            outs, (ks, vs) = jax.lax.scan(body, list(xs), (dynamic, layer_kv, pre), unroll=unroll)
        final_conds = [Modulation(c.final) if isinstance(c, StreamModulation) else c for c in conds]
        outs = [
            None if x is None else f(x, c)[0]
            for f, x, c in zip(self.final_norms, outs, final_conds, strict=True)
        ]
        if cache is None:
            new_cache = KVCache(ks, vs)
        elif cache.end is None:
            new_cache = cache
        else:
            new_cache = KVCache(ks, vs, cache.end + jnp.int32(t))
        return outs, new_cache

    def modulations(self, conds: Sequence[Array | None]) -> list[StreamModulation | None]:
        """Every adaptive norm's (scale, shift, gate) for the given conditioning vectors, all layers at once.

        The same values the norms compute from `conds` (the same Dense, the same dtype), as one batched
        matmul per norm over the stacked layers; pass the result as `conds` to skip the per-layer Dense.
        """
        out: list[StreamModulation | None] = []
        layers = self.blocks if isinstance(self.blocks, tuple) else (self.blocks,)
        for i, c in enumerate(conds):
            stream = layers[0].streams[i]
            if c is None or not isinstance(stream.attn_norm, AdaRMSNorm):
                out.append(None)
                continue
            final = self.final_norms[i]
            assert isinstance(stream.ffw_norm, AdaRMSNorm) and isinstance(final, AdaRMSNorm)

            def per_layer(get, c=c, i=i):
                if self.stacked:
                    return jax.vmap(lambda lin: lin(c))(get(layers[0].streams[i]).modulation)
                # Unstacked: one Dense per layer on its own kernel (no stacked weight to slice), stacked out.
                return jnp.stack([get(b.streams[i]).modulation(c) for b in layers])

            out.append(
                StreamModulation(
                    attn=per_layer(lambda s: s.attn_norm),
                    ffw=per_layer(lambda s: s.ffw_norm),
                    final=final.modulation(c),
                )
            )
        return out
