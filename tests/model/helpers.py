"""Small random models and observations for invariance tests."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import jax.random as jr

from pi05 import Observation
from pi05.gemma import gemma_preset
from pi05.siglip import siglip_preset
from recipes import zoo


def small_config(
    name: str = "pi05-dummy",
    image_size: int = 28,
    horizon: int = 4,
    max_token_len: int = 16,
    head_dim: int = 16,
):
    """The config of `small`: the dummy at a small image size (4 patches per camera), 2 layers."""
    return dataclasses.replace(
        zoo.config(name),
        name=f"{name}-small",
        vision=siglip_preset("mu/14", image_size=image_size),
        backbone=gemma_preset("dummy", depth=2, head_dim=head_dim),
        expert=None if zoo.config(name).expert is None else gemma_preset("dummy", depth=2, head_dim=head_dim),
        action_horizon=horizon,
        max_token_len=max_token_len,
    )


@functools.cache
def small(
    name: str = "pi05-dummy",
    image_size: int = 28,
    horizon: int = 4,
    max_token_len: int = 16,
    head_dim: int = 16,
):
    """A dummy model at a small image size (4 patches per camera) with non-zero adaRMS gates."""
    model = zoo.build(small_config(name, image_size, horizon, max_token_len, head_dim), key=jr.key(0))
    # Zero-initialised tensors (adaRMS modulation, SigLIP head, biases, norm scales) would hide information
    # flow: give them values, as the oracle's generator did; the other tensors keep their init.
    leaves, treedef = jax.tree.flatten(model)
    keys = jr.split(jr.key(1), len(leaves))
    leaves = [
        0.2 * jr.normal(k, leaf.shape, leaf.dtype) if hasattr(leaf, "shape") and not jnp.any(leaf) else leaf
        for leaf, k in zip(leaves, keys, strict=True)
    ]
    return jax.tree.unflatten(treedef, leaves)


def observation(model, *, key=0, batch: int = 2, n_valid=(10, 7)) -> Observation:
    cfg = model.config
    k = jr.split(jr.key(key), 4)
    s = cfg.vision.image_size
    images = {
        c: jr.uniform(kk, (batch, s, s, 3), minval=-1, maxval=1)
        for c, kk in zip(cfg.cameras, jr.split(k[0], len(cfg.cameras)), strict=True)
    }
    tokens = jr.randint(k[1], (batch, cfg.max_token_len), 1, cfg.vocab_size)
    valid = jnp.arange(cfg.max_token_len)[None, :] < jnp.asarray(n_valid)[:, None]
    tokens = jnp.where(valid, tokens, 0)
    return Observation.make(images, jr.normal(k[2], (batch, cfg.state_dim)), tokens, token_mask=valid)


def actions(model, key=5, batch=2):
    c = model.config
    return jr.normal(jr.key(key), (batch, c.action_horizon, c.action_dim))
