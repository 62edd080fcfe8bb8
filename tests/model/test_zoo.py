"""Presets, parameter counts (from shapes only), custom assemblies, bad input, bfloat16 compute."""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

import pi05
from pi05.expert import Pi05HeadConfig
from pi05.gemma import GEMMA_PRESETS, gemma_preset
from pi05.siglip import SIGLIP_PRESETS, siglip_preset
from recipes import zoo

from .helpers import actions, observation, small, small_config


def gemma_stream_params(c, adaptive_cond=None):
    d = c.width
    norm = 3 * d * adaptive_cond + 3 * d if adaptive_cond else d
    per_layer = (
        c.num_heads * d * c.head_dim
        + 2 * c.num_kv_heads * d * c.head_dim
        + c.num_heads * c.head_dim * d
        + 3 * d * c.mlp_dim
        + 2 * norm
    )
    return c.depth * per_layer + norm  # + the final norm


def siglip_params(c, out):
    w, p = c.width, c.patch_size
    block = 4 * w + 4 * (w * w + w) + (w * c.mlp_dim + c.mlp_dim) + (c.mlp_dim * w + w)
    return p * p * 3 * w + w + c.num_patches * w + c.depth * block + 2 * w + w * out + out


def test_full_size_parameter_counts():
    """π0.5 ≈ 3.35 B, checked component by component against closed-form counts."""
    counts = zoo.param_counts("pi05")
    g2b, g300, so = GEMMA_PRESETS["gemma_2b"], GEMMA_PRESETS["gemma_300m"], SIGLIP_PRESETS["So400m/14"]
    assert counts["vision"] == siglip_params(so, 2048) == 414_803_696
    assert counts["embedder"] == 257_152 * 2048
    assert counts["backbone"] == gemma_stream_params(g2b)
    assert counts["expert"] == gemma_stream_params(g300, adaptive_cond=1024)
    assert counts["action_head"] == (32 * 1024 + 1024) + 2 * (1024 * 1024 + 1024) + (1024 * 32 + 32)
    assert counts["total"] == 3_353_433_872
    pi0 = zoo.param_counts("pi0")
    assert pi0["expert"] == gemma_stream_params(g300)
    assert pi0["total"] == 3_238_048_528
    assert zoo.param_counts("pi0-fast")["total"] == 2_923_335_408


def test_dummy_counts_match_the_oracle():
    from .oracle import Oracle

    for name, file in (("pi05-dummy", "pi05_dummy.npz"), ("pi0-dummy", "pi0_dummy.npz")):
        o = Oracle(file)
        from pi05.weights import flatten

        assert zoo.param_counts(name)["total"] == sum(v.size for v in flatten(o.params).values())


def test_unknown_names_suggest_the_nearest():
    with pytest.raises(KeyError, match="did you mean 'pi05'"):
        zoo.config("pi5")
    with pytest.raises(KeyError, match="gemma_2b"):
        gemma_preset("gemma-2b")
    with pytest.raises(KeyError, match="So400m/14"):
        siglip_preset("so400m")
    assert {"pi05", "pi0", "pi0-fast", "pi05-dummy", "pi0-dummy"} <= set(zoo.names())


def test_custom_vla_from_components():
    cfg = dataclasses.replace(
        zoo.config("pi05-dummy"),
        name="custom",
        vision=siglip_preset("mu/14", image_size=28, width=48, num_heads=3),
        backbone=gemma_preset("dummy", depth=2, width=48),
        expert=gemma_preset("dummy", depth=2, width=32, mlp_dim=64),
        action_dim=14,
        head=Pi05HeadConfig(action_dim=14),
        action_horizon=5,
        state_dim=9,
        cameras=("base_0_rgb", "wrist_0_rgb"),
        max_token_len=12,
    )
    m = zoo.build(cfg, key=jr.key(0))
    obs = observation(m, n_valid=(5, 12))
    out = eqx.filter_jit(pi05.sample_actions)(m, obs, key=jr.key(1))
    assert out.shape == (2, 5, 14) and bool(jnp.all(jnp.isfinite(out)))
    loss = eqx.filter_jit(pi05.compute_loss)(m, obs, actions(m), key=jr.key(2))
    assert loss.shape == (2, 5) and bool(jnp.all(loss > 0))
    with pytest.raises(ValueError, match="action_dim"):
        dataclasses.replace(cfg, action_dim=7)


def test_bad_input_names_the_field():
    m = small()
    obs, a = observation(m), actions(m)
    s = m.config.vision.image_size
    cases = [
        (
            dict(images={k: v for k, v in obs.images.items() if k != "base_0_rgb"}),
            r"images: missing camera\(s\) \['base_0_rgb'\]",
        ),
        (
            dict(images={**obs.images, "base_0_rgb": obs.images["base_0_rgb"][:, :20]}),
            rf"images\['base_0_rgb'\]: expected shape \(2, {s}, {s}, 3\).*got \(2, 20, {s}, 3\)",
        ),
        (
            dict(images={**obs.images, "base_0_rgb": obs.images["base_0_rgb"].astype(jnp.uint8)}),
            r"images\['base_0_rgb'\]: expected a float dtype.*uint8",
        ),
        (
            dict(
                tokens=jnp.zeros((2, 40), jnp.int32),
                token_mask=jnp.ones((2, 40), bool),
                token_ar_mask=jnp.zeros((2, 40), bool),
                token_loss_mask=jnp.zeros((2, 40), bool),
            ),
            r"tokens: expected at most max_token_len=16 tokens, got 40",
        ),
        (dict(state=jnp.zeros((2, 5))), r"state: expected shape \(2, 32\), got \(2, 5\)"),
    ]
    for change, msg in cases:
        with pytest.raises(ValueError, match=msg):
            pi05.compute_loss(m, dataclasses.replace(obs, **change), a, key=jr.key(0))
    with pytest.raises(ValueError, match=r"actions: expected shape \(2, 4, 32\).*got \(2, 4, 7\)"):
        pi05.compute_loss(m, obs, a[..., :7], key=jr.key(0))
    with pytest.raises(ValueError, match="noise"):
        pi05.sample_actions(m, obs, noise=jnp.zeros((2, 3, 32)))
    fast = small("pi0-fast-dummy")
    with pytest.raises(ValueError, match="no action expert"):
        pi05.sample_actions(fast, observation(fast), key=jr.key(0))


def test_bfloat16_compute_stays_close_to_float32():
    m = small()
    obs = observation(m)
    noise = jr.normal(jr.key(3), (2, m.config.action_horizon, m.config.action_dim))
    f32 = eqx.filter_jit(pi05.sample_actions)(m, obs, noise=noise)
    bf16_model = pi05.with_config(m, dtype="bfloat16")
    bf16 = eqx.filter_jit(pi05.sample_actions)(bf16_model, obs, noise=noise)
    assert bf16.dtype == jnp.float32
    rel = float(jnp.linalg.norm(bf16 - f32) / jnp.linalg.norm(f32))
    assert rel < 0.02, rel
    loss32 = pi05.compute_loss(m, obs, actions(m), noise=noise, time=jnp.asarray([0.3, 0.7]))
    loss16 = pi05.compute_loss(bf16_model, obs, actions(m), noise=noise, time=jnp.asarray([0.3, 0.7]))
    np.testing.assert_allclose(loss16, loss32, rtol=0.05)


def test_fresh_model_trains_its_vision_encoder():
    """From scratch, the loss reaches the encoder's first layer at step 0: a zero-initialised SigLIP
    head (big_vision's classifier init) would block it, and the VLA then learns to ignore the images."""
    m = zoo.build(small_config(), key=jr.key(0))  # the init as built (`small` fills zero tensors)
    obs, act = observation(m), actions(m)
    later = obs.token_mask & (jnp.arange(obs.tokens.shape[1])[None, :] >= 3)  # causal, with CE targets
    obs = dataclasses.replace(obs, token_ar_mask=later, token_loss_mask=later)

    @eqx.filter_jit
    @eqx.filter_grad
    def grads(model):
        terms = pi05.loss_terms(model, obs, act, key=jr.key(2))
        return jnp.mean(terms["ce"]) + jnp.mean(terms["flow"])

    patch_grad = lambda model: float(jnp.abs(grads(model).vision.patch_kernel).max())

    assert float(jnp.abs(m.vision.head.kernel).max()) > 0
    assert patch_grad(m) > 0
    zero = eqx.tree_at(lambda t: t.vision.head.kernel, m, jnp.zeros_like(m.vision.head.kernel))
    assert patch_grad(zero) == 0  # what the test guards against
