"""Attention maths: masks from input / autoregressive masks, multi-query attention, the KV cache.

Axis letters: B batch, T query length, S key length, N query heads, K kv heads, G = N / K query heads per kv
head, H head dim. Logits and softmax are float32 whatever the activation dtype (openpi does the same).
Masked logits take the finite value -2.3819763e38 rather than -inf, as openpi, so a fully masked row (a
padding query) gives a uniform softmax instead of NaN.

The KV cache has two modes, chosen by whether `end` is set:
- read-only extension (`end is None`): new keys are concatenated after the cached ones for this call only;
  the flow-matching steps use this over the prefix cache, which they never modify.
- append (`end` an int32 scalar): the cache is a fixed-capacity buffer; new keys are written at `end` and
  the updated buffer is returned; token decoding uses this, one token per step, with static shapes.
"""

from __future__ import annotations

from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

BIG_NEG = -2.3819763e38

# "xla": einsums and a softmax; "cudnn": cuDNN's fused attention; "pallas": for up to `MAX_QUERIES` queries
# (flow steps, decoding) split-KV Pallas (Triton) kernels (`pi05.nn.pallas_attention`; interpreted off a
# GPU, for tests), XLA's einsums for longer ones (the prefix); for inference: the kernels define no
# backward pass. A row with no visible key gives the mean of the values under "xla" and zeros under
# "pallas": only padding queries have such rows.
MAX_QUERIES = 64
KEY_BLOCK = 128  # the Pallas attention's keys per program; the flow buffer is rounded up to it under "pallas"
AttentionImpl = Literal["xla", "cudnn", "pallas"]


class KVCache(eqx.Module):
    """Keys (after RoPE) and values of every layer; `end`: filled length (append mode).

    `k`, `v` are stacked `[L, B, S, K, H]` (a stacked model: the layer scan slices them), or, from an
    unstacked model (`pi05.unstack_layers`), tuples of per-layer `[B, S, K, H]` buffers: each layer reads
    and appends to its own buffer in place, where a stacked cache would be stacked after the prefix and
    sliced again per layer (two copies of the whole cache per call, and per decoded token).
    """

    k: Float[Array, "l b s k h"] | tuple[Float[Array, "b s k h"], ...]
    v: Float[Array, "l b s k h"] | tuple[Float[Array, "b s k h"], ...]
    end: Int[Array, ""] | None = None

    @property
    def per_layer(self) -> bool:
        return isinstance(self.k, tuple)

    @property
    def capacity(self) -> int:
        return self.k[0].shape[1] if isinstance(self.k, tuple) else self.k.shape[2]

    def layer(self, i: int) -> tuple[Array, Array]:
        return self.k[i], self.v[i]

    def stacked(self) -> KVCache:
        """The same cache with `[L, B, S, K, H]` arrays."""
        if not isinstance(self.k, tuple):
            return self
        return KVCache(jnp.stack(self.k), jnp.stack(self.v), self.end)

    def with_capacity(self, capacity: int) -> KVCache:
        """Zero-pad to a fixed-capacity append buffer whose first `S` slots are filled."""
        filled = self.capacity
        if capacity < filled:
            raise ValueError(f"cache capacity: expected >= {filled} (filled length), got {capacity}")

        def pad(x):
            widths = [(0, 0)] * x.ndim
            widths[-3] = (0, capacity - filled)
            return jnp.pad(x, widths)

        end = jnp.asarray(filled, jnp.int32)
        if isinstance(self.k, tuple):
            return KVCache(tuple(map(pad, self.k)), tuple(map(pad, self.v)), end)
        return KVCache(pad(self.k), pad(self.v), end)


def make_attn_mask(input_mask: Bool[Array, "b s"], ar_mask: Bool[Array, "*b s"]) -> Bool[Array, "b s s"]:
    """Query i may attend to key j iff cumsum(ar)[j] <= cumsum(ar)[i] and both are valid tokens.

    `ar_mask` True starts a new causal block: a run of False after it is bidirectional within the block.
    All False gives full bidirectional attention; all True gives a causal mask.
    """
    ar = jnp.broadcast_to(ar_mask, input_mask.shape).astype(jnp.int32)
    cum = jnp.cumsum(ar, axis=1)
    causal = cum[:, None, :] <= cum[:, :, None]
    valid = input_mask[:, None, :] & input_mask[:, :, None]
    return causal & valid


def attend(
    q: Float[Array, "b t n h"],
    k: Float[Array, "b s k h"],
    v: Float[Array, "b s k h"],
    mask: Bool[Array, "b t s"],
    impl: AttentionImpl = "xla",
) -> Float[Array, "b t n h"]:
    """Softmax attention of pre-scaled queries over keys, with an explicit boolean mask."""
    b, t, n, h = q.shape
    kh = k.shape[2]
    if mask.shape != (b, t, k.shape[1]):
        raise ValueError(f"attention mask: expected shape {(b, t, k.shape[1])}, got {mask.shape}")
    if impl == "pallas" and t <= MAX_QUERIES:  # a flow step's or a decoded token's few queries
        from pi05.nn.pallas_attention import flow_attention

        return flow_attention(q, k, v, mask, interpret=jax.devices()[0].platform != "gpu")
    if impl == "cudnn":
        # cuDNN flash attention: fp16/bf16 only; the query scale is already applied.
        return jax.nn.dot_product_attention(
            q, k, v, mask=mask[:, None], scale=1.0, implementation="cudnn"
        ).astype(q.dtype)
    qg = q.reshape(b, t, kh, n // kh, h)
    logits = jnp.einsum("btkgh,bskh->bkgts", qg, k, preferred_element_type=jnp.float32)
    logits = jnp.where(mask[:, None, None, :, :], logits, BIG_NEG)
    probs = jax.nn.softmax(logits, axis=-1).astype(v.dtype)
    out = jnp.einsum("bkgts,bskh->btkgh", probs, v)
    return out.reshape(b, t, n, h)
