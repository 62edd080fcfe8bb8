"""Layers: linear maps, norms, RoPE, multi-query attention with a KV cache, GeGLU MLP."""

from pi05.nn.attention import KVCache, attend, make_attn_mask
from pi05.nn.layers import Embedder, FusedGeGLU, GeGLU, LayerNorm, Linear, dense_init
from pi05.nn.norm import AdaRMSNorm, Modulation, RMSNorm, rms_normalize
from pi05.nn.rope import apply_rope

__all__ = [
    "AdaRMSNorm",
    "Embedder",
    "FusedGeGLU",
    "GeGLU",
    "KVCache",
    "LayerNorm",
    "Linear",
    "Modulation",
    "RMSNorm",
    "apply_rope",
    "attend",
    "dense_init",
    "make_attn_mask",
    "rms_normalize",
]
