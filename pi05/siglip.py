"""SigLIP-style vision transformer (big_vision ViT) producing one token per patch at the decoder width.

Patch embedding (a stride-p convolution, HWIO kernel), learned position embedding, pre-LN encoder blocks
(LayerNorm → multi-head attention → residual; LayerNorm → GELU-tanh MLP → residual), a final LayerNorm and
a per-token linear "head" to the decoder width (big_vision `pool_type="none"`, as π0 uses). No attention
mask: every image is encoded whole; a missing camera is masked later, in the decoder.

Axis letters: B batch, P patches (tokens), W encoder width, N heads, H head dim, F MLP width.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
from jaxtyping import Array, Float, PRNGKeyArray

from pi05._util import assemble
from pi05.gemma import Remat
from pi05.nn import LayerNorm, Linear, dense_init
from pi05.nn.layers import expand_to


@dataclasses.dataclass(frozen=True, kw_only=True)
class SiglipConfig:
    width: int
    depth: int
    mlp_dim: int
    num_heads: int
    patch_size: int = 14
    image_size: int = 224

    def __post_init__(self):
        if self.width % self.num_heads:
            raise ValueError(
                f"SiglipConfig.width: expected a multiple of num_heads={self.num_heads}, got {self.width}"
            )
        if self.image_size % self.patch_size:
            raise ValueError(
                f"SiglipConfig.image_size: expected a multiple of patch_size={self.patch_size}, "
                f"got {self.image_size}"
            )

    @property
    def num_patches(self) -> int:
        return (self.image_size // self.patch_size) ** 2

    @property
    def head_dim(self) -> int:
        return self.width // self.num_heads


SIGLIP_PRESETS: dict[str, SiglipConfig] = {
    "So400m/14": SiglipConfig(width=1152, depth=27, mlp_dim=4304, num_heads=16),
    "B/16": SiglipConfig(width=768, depth=12, mlp_dim=3072, num_heads=12, patch_size=16),
    "S/14": SiglipConfig(width=384, depth=12, mlp_dim=1536, num_heads=6),
    "Ti/16": SiglipConfig(width=192, depth=12, mlp_dim=768, num_heads=3, patch_size=16),
    "mu/14": SiglipConfig(width=32, depth=1, mlp_dim=128, num_heads=2),
}


def siglip_preset(name: str, **overrides) -> SiglipConfig:
    from pi05._util import lookup

    return dataclasses.replace(lookup(SIGLIP_PRESETS, name, "SigLIP variant"), **overrides)


class MultiHeadAttention(eqx.Module):
    query: Float[Array, "w n h"]
    query_bias: Float[Array, "n h"]
    key: Float[Array, "w n h"]
    key_bias: Float[Array, "n h"]
    value: Float[Array, "w n h"]
    value_bias: Float[Array, "n h"]
    out: Float[Array, "n h w"]
    out_bias: Float[Array, " w"]

    def __init__(self, width: int, num_heads: int, *, key: PRNGKeyArray):
        h = width // num_heads
        kq, kk, kv, ko = jr.split(key, 4)
        self.query, self.key, self.value = (dense_init(k, (width, num_heads, h), width) for k in (kq, kk, kv))
        self.query_bias = self.key_bias = self.value_bias = jnp.zeros((num_heads, h), jnp.float32)
        self.out = dense_init(ko, (num_heads, h, width), width)
        self.out_bias = jnp.zeros((width,), jnp.float32)

    def __call__(self, x: Float[Array, "b p w"]) -> Float[Array, "b p w"]:
        dt = x.dtype

        def proj(w, b):
            return jnp.einsum("bpw,wnh->bpnh", x, w.astype(dt)) + expand_to(b.astype(dt), 4)

        q, k, v = (
            proj(self.query, self.query_bias),
            proj(self.key, self.key_bias),
            proj(self.value, self.value_bias),
        )
        a = _attend(q, k, v)
        return jnp.einsum("bqnh,nhw->bqw", a, self.out.astype(dt)) + expand_to(self.out_bias.astype(dt), 3)

    def fused(self) -> FusedAttention:
        """The inference layout of these weights (`pi05.unstack_layers`); `FusedAttention.unfused` inverts."""
        w, n, h = self.query.shape
        return FusedAttention(
            qkv=jnp.concatenate([x.reshape(w, n * h) for x in (self.query, self.key, self.value)], axis=1),
            qkv_bias=jnp.concatenate(
                [b.reshape(n * h) for b in (self.query_bias, self.key_bias, self.value_bias)]
            ),
            out=self.out.reshape(n * h, w),
            out_bias=self.out_bias,
            num_heads=n,
        )


class FusedAttention(eqx.Module):
    """`MultiHeadAttention` with Q, K, V as one `(w, 3·n·h)` matrix: one GEMM instead of three."""

    qkv: Float[Array, "w e"]
    qkv_bias: Float[Array, " e"]
    out: Float[Array, "nh w"]
    out_bias: Float[Array, " w"]
    num_heads: int = eqx.field(static=True)

    def __call__(self, x: Float[Array, "b p w"]) -> Float[Array, "b p w"]:
        dt = x.dtype
        b, p, w = x.shape
        n = self.num_heads
        y = jnp.einsum("bpw,we->bpe", x, self.qkv.astype(dt)) + expand_to(self.qkv_bias.astype(dt), 3)
        q, k, v = (y[..., i * w : (i + 1) * w].reshape(b, p, n, w // n) for i in range(3))
        # O as a plain 2-D GEMM on `(n·h, w)`: the 3-D einsum made XLA transpose the weight on every call.
        a = _attend(q, k, v).reshape(b, p, w)
        return jnp.einsum("bpe,ew->bpw", a, self.out.astype(dt)) + expand_to(self.out_bias.astype(dt), 3)

    def unfused(self) -> MultiHeadAttention:
        w = self.out.shape[1]
        n = self.num_heads
        parts = [self.qkv[:, i * w : (i + 1) * w].reshape(w, n, w // n) for i in range(3)]
        biases = [self.qkv_bias[i * w : (i + 1) * w].reshape(n, w // n) for i in range(3)]
        return assemble(
            MultiHeadAttention,
            query=parts[0],
            query_bias=biases[0],
            key=parts[1],
            key_bias=biases[1],
            value=parts[2],
            value_bias=biases[2],
            out=self.out.reshape(n, w // n, w),
            out_bias=self.out_bias,
        )


def _attend(q, k, v) -> Array:
    """Scaled softmax attention of `[b, p, n, h]` queries, keys, values (before the output projection)."""
    dt = q.dtype
    q = q * jnp.asarray(q.shape[-1] ** -0.5, dt)
    logits = jnp.einsum("bqnh,bknh->bnqk", q, k, preferred_element_type=jnp.float32)
    probs = jax.nn.softmax(logits, axis=-1).astype(dt)
    return jnp.einsum("bnqk,bknh->bqnh", probs, v)


class EncoderBlock(eqx.Module):
    norm1: LayerNorm
    attn: MultiHeadAttention | FusedAttention  # fused only in an unstacked (inference) model
    norm2: LayerNorm
    mlp_in: Linear
    mlp_out: Linear

    def __init__(self, cfg: SiglipConfig, *, key: PRNGKeyArray):
        ka, k1, k2 = jr.split(key, 3)
        self.norm1, self.norm2 = LayerNorm(cfg.width), LayerNorm(cfg.width)
        self.attn = MultiHeadAttention(cfg.width, cfg.num_heads, key=ka)
        self.mlp_in = Linear(cfg.width, cfg.mlp_dim, key=k1)
        self.mlp_out = Linear(cfg.mlp_dim, cfg.width, key=k2)

    def __call__(self, x: Float[Array, "b p w"]) -> Float[Array, "b p w"]:
        x = x + self.attn(self.norm1(x))
        return x + self.mlp_out(jax.nn.gelu(self.mlp_in(self.norm2(x)), approximate=True))


class Siglip(eqx.Module):
    """ViT image encoder: `[B, S, S, 3]` in [-1, 1] → `[B, P, out_dim]` tokens."""

    patch_kernel: Float[Array, "ph pw c w"]
    patch_bias: Float[Array, " w"]
    pos_embedding: Float[Array, "1 p w"]
    blocks: EncoderBlock | tuple[EncoderBlock, ...]  # stacked (leading axis = depth) or one per layer
    encoder_norm: LayerNorm
    head: Linear
    patch_size: int = eqx.field(static=True)
    image_size: int = eqx.field(static=True)
    remat: Remat = eqx.field(static=True, default="none")
    unroll: bool = eqx.field(static=True, default=False)

    def __init__(self, cfg: SiglipConfig, out_dim: int, *, key: PRNGKeyArray, remat: Remat = "none"):
        kp, kpos, kb, kh = jr.split(key, 4)
        p = cfg.patch_size
        self.patch_kernel = dense_init(kp, (p, p, 3, cfg.width), p * p * 3)
        self.patch_bias = jnp.zeros((cfg.width,), jnp.float32)
        self.pos_embedding = jr.normal(kpos, (1, cfg.num_patches, cfg.width), jnp.float32) / cfg.width**0.5
        self.blocks = eqx.filter_vmap(lambda k: EncoderBlock(cfg, key=k))(jr.split(kb, cfg.depth))
        self.encoder_norm = LayerNorm(cfg.width)
        # LeCun-initialised, not zero as big_vision's classifier head (`head_zeroinit`) and openpi's
        # init: a zero projection passes no gradient into the encoder until it has grown, and a VLA
        # trained from scratch then learns to ignore the images (scripts/probe_learn.py's test: the main
        # job's tiny model on its first frames, 1 500 steps, flow MSE with the true / another scene's
        # images 0.060 / 0.151 with a zero head, 0.037 / 0.227 with this one). Loaded weights replace it.
        self.head = Linear(cfg.width, out_dim, key=kh)
        self.patch_size, self.image_size, self.remat = p, cfg.image_size, remat

    def stem(self, images: Float[Array, "b s s 3"]) -> Float[Array, "b g g w"]:
        """The patch embedding: a stride = kernel = patch size VALID convolution (HWIO kernel), computed
        as one GEMM over the image cut into patches. The values are the convolution's; a GPU runs it
        as a GEMM in XLA's command buffer, where cuDNN's convolution ran outside it and the launch of
        the rest of the call waited ~2 ms behind it (session 24's profile, `benchmarks/profile.py`)."""
        dt = images.dtype
        b, s, s2, c = images.shape
        p = self.patch_size
        if s != s2 or s % p:
            raise ValueError(f"images: expected square sides divisible by patch_size={p}, got {images.shape}")
        g = s // p
        x = images.reshape(b, g, p, g, p, c).transpose(0, 1, 3, 2, 4, 5).reshape(b, g, g, p * p * c)
        k = self.patch_kernel.astype(dt).reshape(p * p * c, -1)
        return jnp.einsum("bijf,fw->bijw", x, k) + expand_to(self.patch_bias.astype(dt), 4)

    def encode(self, images: Float[Array, "b s s 3"]) -> Float[Array, "b p w"]:
        """Patches → position embedding → encoder blocks → final norm (before the head)."""
        x = self.stem(images)
        b, gh, gw, w = x.shape
        x = x.reshape(b, gh * gw, w) + self.pos_embedding.astype(x.dtype)

        def run(block: EncoderBlock, x):
            return block(x)

        if self.remat != "none":
            from pi05.gemma import _POLICIES

            run = jax.checkpoint(run, policy=_POLICIES[self.remat])
        if isinstance(self.blocks, tuple):  # unstacked (`pi05.unstack_layers`): weights read in place
            for block in self.blocks:
                x = run(block, x)
            return self.encoder_norm(x)
        dynamic, static = eqx.partition(self.blocks, eqx.is_array)

        def body(x, params):
            return run(eqx.combine(params, static), x), None

        x, _ = jax.lax.scan(body, x, dynamic, unroll=self.depth if self.unroll else 1)
        return self.encoder_norm(x)

    @property
    def depth(self) -> int:
        if isinstance(self.blocks, tuple):
            return len(self.blocks)
        return self.blocks.mlp_in.kernel.shape[0]

    def __call__(self, images: Float[Array, "b s s 3"]) -> Float[Array, "b p d"]:
        return self.head(self.encode(images))
