"""Real-time chunking: the soft mask, the guidance weight, frozen prefix, β = 0, continuity vs naive."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pi05
from pi05 import flow, rtc


def test_soft_mask_matches_the_paper():
    h, d, k = 12, 3, 9
    w = np.asarray(rtc.soft_mask(h, d, k))
    np.testing.assert_array_equal(w[:d], 1.0)
    np.testing.assert_array_equal(w[k:], 0.0)
    i = np.arange(d, k)
    c = (k - i) / (k - d + 1)
    np.testing.assert_allclose(w[d:k], c * np.expm1(c) / np.expm1(1.0), rtol=1e-6)
    assert (np.diff(w[d:k]) < 0).all() and 0 < w[k - 1] < w[d] < 1
    # traced arguments give the same weights (one compile for every delay)
    np.testing.assert_allclose(jax.jit(rtc.soft_mask, static_argnums=0)(h, d, k), w, rtol=1e-6)


def test_guidance_weight_is_clipped_pigdm():
    assert float(rtc.guidance_weight(1.0, 5.0)) == 5.0  # pure noise: unbounded, clipped to β
    assert float(rtc.guidance_weight(0.0, 5.0)) == 5.0
    np.testing.assert_allclose(float(rtc.guidance_weight(0.5, 5.0)), 2.0)  # (1/4 + 1/4)/(1/4)
    np.testing.assert_allclose(float(rtc.guidance_weight(0.9, 100.0)), (0.81 + 0.01) / 0.09, rtol=1e-6)
    assert float(rtc.guidance_weight(0.5, 0.0)) == 0.0


def test_align_previous():
    chunk = jnp.arange(6, dtype=jnp.float32)[None, :, None]
    prev, overlap = rtc.align_previous(chunk, 2)
    np.testing.assert_array_equal(prev[0, :, 0], [2, 3, 4, 5, 5, 5])
    assert int(overlap) == 4


# --- a toy bimodal flow: chunks are all +1 or all -1, each with probability 1/2 -----------------------


def _bimodal_velocity(x, t):
    """Exact v = (x − E[a | x_t]) / t for a two-point action distribution at ±1 (every dim, every step)."""
    modes = jnp.stack([jnp.ones_like(x), -jnp.ones_like(x)])  # [2, B, H, A]
    t = jnp.maximum(t, 1e-3)
    sq = jnp.sum((x[None] - (1 - t) * modes) ** 2, axis=(2, 3))  # [2, B]
    p = jax.nn.softmax(-sq / (2 * t * t), axis=0)
    mean = jnp.einsum("kb,kbha->bha", p, modes)
    return (x - mean) / t


def test_beta_zero_is_plain_euler():
    noise = jax.random.normal(jax.random.key(0), (4, 8, 2))
    prev = jnp.ones_like(noise)
    plain = flow.integrate(_bimodal_velocity, noise, 10)
    guided = rtc.guided_integrate(
        _bimodal_velocity, noise, prev, rtc.soft_mask(8, 2, 6), beta=0.0, num_steps=10
    )
    np.testing.assert_allclose(guided, plain, atol=1e-6)


def test_guidance_picks_the_previous_chunks_mode():
    """Naive sampling switches modes about half the time; RTC follows the previous chunk (+1)."""
    b, h = 64, 8
    noise = jax.random.normal(jax.random.key(1), (b, h, 2))
    prev = jnp.ones((b, h, 2))
    plain = flow.integrate(_bimodal_velocity, noise, 10)
    guided = rtc.guided_integrate(
        _bimodal_velocity, noise, prev, rtc.soft_mask(h, 2, 6), beta=5.0, num_steps=10
    )
    naive_same = float(jnp.mean(plain[:, -1, 0] > 0))
    rtc_same = float(jnp.mean(guided[:, -1, 0] > 0))
    assert 0.25 < naive_same < 0.75
    assert rtc_same >= 0.9  # ΠGDM guidance is not exact: a few samples may still switch
    # continuity at the switch (step d): the jump from the previous chunk
    jump_naive = float(jnp.mean(jnp.abs(plain[:, 2] - prev[:, 2])))
    jump_rtc = float(jnp.mean(jnp.abs(guided[:, 2] - prev[:, 2])))
    assert jump_rtc < 0.25 * jump_naive


def test_dim_mask_leaves_padding_free():
    noise = jax.random.normal(jax.random.key(2), (2, 8, 2))
    prev = jnp.zeros_like(noise)
    w = rtc.soft_mask(8, 2, 6)
    none = rtc.guided_integrate(
        _bimodal_velocity, noise, prev, w, beta=0.0, num_steps=5, dim_mask=jnp.array([True, False])
    )
    full = rtc.guided_integrate(
        _bimodal_velocity, noise, prev, w, beta=0.0, num_steps=5, dim_mask=jnp.array([False, False])
    )
    np.testing.assert_allclose(none, full, atol=1e-6)


# --- on the model ----------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def model_obs(policy):
    model = policy.bundle.model
    cfg = model.config
    b, s = 2, cfg.vision.image_size
    imgs = {c: jax.random.uniform(jax.random.key(3), (b, s, s, 3), minval=-1, maxval=1) for c in cfg.cameras}
    obs = pi05.Observation.make(
        imgs,
        jnp.zeros((b, cfg.state_dim)),
        jnp.ones((b, cfg.max_token_len), jnp.int32),
        token_mask=jnp.broadcast_to(jnp.arange(cfg.max_token_len) < 20, (b, cfg.max_token_len)),
    )
    return model, obs


def test_model_rtc_frozen_prefix_and_beta_zero(model_obs):
    model, obs = model_obs
    cfg = model.config
    shape = (obs.batch_size, cfg.action_horizon, cfg.action_dim)
    noise = jax.random.normal(jax.random.key(4), shape)
    prev = jax.random.normal(jax.random.key(5), shape)
    sample = jax.jit(lambda o, n: pi05.sample_actions(model, o, noise=n))
    guided = jax.jit(
        lambda o, n, p, d, k, beta: rtc.sample_actions(model, o, p, delay=d, overlap=k, beta=beta, noise=n)
    )
    plain = sample(obs, noise)
    out0 = guided(obs, noise, prev, 3, 7, 0.0)
    np.testing.assert_array_equal(out0[:, :3], prev[:, :3])  # frozen: exactly the previous chunk
    np.testing.assert_allclose(out0[:, 3:], plain[:, 3:], atol=1e-5)  # β = 0: plain sampling after
    out = guided(obs, noise, prev, 3, 7, 5.0)
    np.testing.assert_array_equal(out[:, :3], prev[:, :3])
    gap = lambda a: float(jnp.mean(jnp.abs(a[:, 3:7] - prev[:, 3:7])))
    assert gap(out) < 0.8 * gap(plain)  # the overlap is pulled toward the previous chunk
    with pytest.raises(ValueError, match="delay <= overlap"):
        rtc.sample_actions(model, obs, prev, delay=8, overlap=7, noise=noise)


def test_hierarchical_rtc_matches_infer_at_beta_zero(model_obs):
    model, obs = model_obs
    cfg = model.config
    shape = (obs.batch_size, cfg.action_horizon, cfg.action_dim)
    noise = jax.random.normal(jax.random.key(6), shape)
    prev = jax.random.normal(jax.random.key(7), shape)
    kw = dict(max_subtask_tokens=4, eos_id=1, noise=noise, key=jax.random.key(8))
    plain = jax.jit(lambda o: pi05.infer(model, o, **kw))(obs)
    guided = jax.jit(
        lambda o, p, beta: rtc.infer(model, o, p, delay=3, overlap=7, beta=beta, **kw)  # type: ignore[arg-type]
    )
    out0 = guided(obs, prev, 0.0)
    np.testing.assert_array_equal(out0.subtask, plain.subtask)  # the same decoded subtask
    np.testing.assert_array_equal(out0.actions[:, :3], prev[:, :3])
    np.testing.assert_allclose(out0.actions[:, 3:], plain.actions[:, 3:], atol=1e-5)
    out = guided(obs, prev, 5.0)
    gap = lambda a: float(jnp.mean(jnp.abs(a[:, 3:7] - prev[:, 3:7])))
    assert gap(out.actions) < 0.8 * gap(plain.actions)
    with pytest.raises(ValueError, match="delay <= overlap"):
        rtc.infer(model, obs, prev, delay=5, overlap=2, max_subtask_tokens=2, eos_id=1, noise=noise)


def test_rtc_config_validation():
    with pytest.raises(ValueError, match="beta"):
        rtc.RTCConfig(beta=-1.0)
    assert dataclasses.replace(rtc.RTCConfig(), beta=1.0).beta == 1.0
