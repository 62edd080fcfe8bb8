"""Caching, masking and information-flow invariants of the VLA machinery."""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

import pi05
from pi05 import flow
from pi05.vla import embed_prefix, expert_velocity, prefill

from .helpers import actions, observation, small

NOISE_TIME = dict(time=jnp.asarray([0.3, 0.8]))


@eqx.filter_jit
def loss(model, obs, a, noise):
    return pi05.loss_terms(model, obs, a, noise=noise, **NOISE_TIME)


sample = eqx.filter_jit(pi05.sample_actions)
generate = eqx.filter_jit(pi05.generate)
_prefill = eqx.filter_jit(prefill)


def with_targets(obs, start=8, stop=10, expert_sees=False):
    """Mark tokens [start, stop) of example 0 as causal loss targets (like FAST tokens)."""
    pos = jnp.arange(obs.tokens.shape[1])[None, :]
    target = (pos >= start) & (pos < stop) & (jnp.arange(obs.tokens.shape[0])[:, None] == 0)
    return dataclasses.replace(
        obs,
        token_ar_mask=target,
        token_loss_mask=target,
        token_expert_mask=obs.token_mask if expert_sees else obs.token_mask & ~target,
    )


@pytest.mark.parametrize("name", ["pi05-dummy", "pi0-dummy"])
def test_kv_cached_flow_equals_joint_forward(name):
    """Knowledge insulation runs the expert over the prefix KV cache; values equal the joint pass."""
    m = small(name)
    obs, a = with_targets(observation(m)), actions(m)
    noise = jr.normal(jr.key(9), a.shape)
    joint = loss(m, obs, a, noise)
    cached = loss(pi05.with_config(m, knowledge_insulation=True), obs, a, noise)
    np.testing.assert_allclose(joint["flow"], cached["flow"], atol=1e-5)
    np.testing.assert_allclose(joint["ce"], cached["ce"], atol=1e-5)


def test_precomputed_modulations_equal_per_step_conditioning():
    """`sample_actions` reads the adaRMS modulations of all steps computed ahead; the values must be the
    ones each step would compute from its time, including a non-zero (trained-like) modulation Dense."""
    m = small("pi05-dummy")
    m = jax.tree.map(lambda x: x + 0.05 if eqx.is_inexact_array(x) else x, m)  # move off zero init
    obs = observation(m)
    b = obs.batch_size
    noise = jr.normal(jr.key(9), (b, m.config.action_horizon, m.config.action_dim))
    prefix, _, cache = prefill(m, obs)

    def per_step(x, t):
        t = jnp.broadcast_to(t, (b,))
        return expert_velocity(m, obs, cache, prefix.expert_mask, prefix.expert_start, x, t)

    direct = flow.integrate(per_step, noise, 10)
    ahead = pi05.sample_actions(m, obs, noise=noise, num_steps=10)
    assert np.abs(np.asarray(direct)).max() > 0.1
    np.testing.assert_allclose(ahead, direct, rtol=1e-4, atol=1e-5)  # f32 matmul grouping differs


@pytest.mark.parametrize("name", ["pi05-dummy", "pi0-dummy"])
def test_in_place_flow_buffer_equals_read_only_cache(name):
    """An unstacked model's flow steps write the expert's keys into a buffer after the prefix
    (`vla.flow_field`); the actions must equal the read-only path's (the prefix cache stacked, keys
    joined per step), in a scanned and an unrolled loop."""
    from pi05.vla import cached_velocity, flow_field, flow_modulations

    m = jax.tree.map(lambda x: x + 0.05 if eqx.is_inexact_array(x) else x, small(name))
    u = pi05.unstack_layers(m)
    obs = observation(m)
    b = obs.batch_size
    noise = jr.normal(jr.key(9), (b, m.config.action_horizon, m.config.action_dim))
    prefix, _, cache = prefill(u, obs)
    assert cache.per_layer
    mods = flow_modulations(u, b, 4)
    velocity, state = flow_field(u, obs, cache, prefix.expert_mask, prefix.expert_start)
    assert state is not None and state.capacity == cache.capacity + (
        m.config.action_horizon + (name == "pi0-dummy")
    )
    read_only = cached_velocity(u, obs, cache.stacked(), prefix.expert_mask, prefix.expert_start)
    want = flow.integrate(read_only, noise, 4, per_step=mods)
    assert np.abs(np.asarray(want)).max() > 0.1
    for unroll in (False, True):
        got = flow.integrate(velocity, noise, 4, unroll=unroll, per_step=mods, state=state)
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_rounded_flow_buffer_changes_nothing(monkeypatch):
    """`FLOW_SLOTS_MULTIPLE` rounds the flow buffer up; the extra slots are masked, the actions equal."""
    import pi05.vla as vla

    u = pi05.unstack_layers(small())
    obs = observation(u)
    noise = jr.normal(jr.key(9), (obs.batch_size, u.config.action_horizon, u.config.action_dim))
    want = pi05.sample_actions(u, obs, noise=noise, num_steps=3)
    monkeypatch.setattr(vla, "FLOW_SLOTS_MULTIPLE", 64)
    prefix, _, cache = prefill(u, obs)
    _, state = vla.flow_field(u, obs, cache, prefix.expert_mask, prefix.expert_start)
    assert state is not None and state.capacity % 64 == 0 and state.capacity > cache.capacity + 4
    got = pi05.sample_actions(u, obs, noise=noise, num_steps=3)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_integrate_threads_state():
    def velocity(x, t, extra, s):
        return jnp.zeros_like(x) + s, s + 1.0

    x = flow.integrate(velocity, jnp.zeros((1, 2, 1)), 4, state=jnp.float32(1.0))
    # x = -(1 + 2 + 3 + 4) / 4: the state grows by one per step and each step adds -state / 4.
    np.testing.assert_allclose(x, -2.5)


def test_knowledge_insulation_stops_flow_gradient_into_backbone():
    m = small()
    obs, a = with_targets(observation(m)), actions(m)
    noise = jr.normal(jr.key(9), a.shape)

    def flow_grad(model):
        g = eqx.filter_jit(eqx.filter_grad(lambda mm: jnp.mean(loss(mm, obs, a, noise)["flow"])))(model)
        return float(jnp.max(jnp.abs(g.llm.blocks.streams[0].q))), float(
            jnp.max(jnp.abs(g.llm.blocks.streams[1].q))
        )

    backbone, expert = flow_grad(m)
    assert backbone > 0 and expert > 0
    ki = pi05.with_config(m, knowledge_insulation=True)
    backbone_ki, expert_ki = flow_grad(ki)
    assert backbone_ki == 0.0 and expert_ki > 0


def test_expert_does_not_change_prefix():
    """Nothing sees the expert: changing the noisy actions / time leaves the token loss unchanged."""
    m = small()
    obs, a = with_targets(observation(m)), actions(m)
    l1 = loss(m, obs, a, jr.normal(jr.key(1), a.shape))
    l2 = eqx.filter_jit(pi05.loss_terms)(
        m, obs, a * 3.0, noise=jr.normal(jr.key(2), a.shape), time=jnp.asarray([0.9, 0.1])
    )
    assert float(l1["ce"][0]) > 0
    np.testing.assert_array_equal(l1["ce"], l2["ce"])
    assert not np.allclose(l1["flow"], l2["flow"])


@pytest.mark.parametrize("expert_sees", [False, True])
def test_fast_tokens_hidden_from_expert(expert_sees):
    """Changing FAST target tokens leaves the expert unchanged, unless the mask lets the expert see them."""
    m = small()
    obs, a = with_targets(observation(m), expert_sees=expert_sees), actions(m)
    noise = jr.normal(jr.key(3), a.shape)
    changed = dataclasses.replace(obs, tokens=obs.tokens.at[0, 8:10].set(obs.tokens[0, 8:10] % 500 + 7))
    f1, f2 = loss(m, obs, a, noise)["flow"], loss(m, changed, a, noise)["flow"]
    np.testing.assert_array_equal(f1[1], f2[1])  # example 1 has no targets
    if expert_sees:
        assert not np.allclose(f1[0], f2[0])
    else:
        np.testing.assert_array_equal(f1[0], f2[0])


def test_padding_and_masked_cameras_change_nothing():
    m = small()
    obs, a = observation(m), actions(m)
    noise = jr.normal(jr.key(4), a.shape)
    base_loss = loss(m, obs, a, noise)
    base_actions = sample(m, obs, noise=noise)
    padded = dataclasses.replace(obs, tokens=jnp.where(obs.token_mask, obs.tokens, 77))
    masks = {**obs.image_masks, "left_wrist_0_rgb": jnp.asarray([False, True])}
    masked = dataclasses.replace(obs, image_masks=masks)
    masked_changed = dataclasses.replace(
        masked, images={**obs.images, "left_wrist_0_rgb": obs.images["left_wrist_0_rgb"].at[0].set(0.5)}
    )
    for o in (padded,):
        np.testing.assert_allclose(loss(m, o, a, noise)["flow"], base_loss["flow"], atol=1e-6)
        np.testing.assert_allclose(sample(m, o, noise=noise), base_actions, atol=1e-6)
    np.testing.assert_allclose(
        sample(m, masked, noise=noise), sample(m, masked_changed, noise=noise), atol=1e-6
    )
    # The mask matters: the unmasked camera's pixels do change the actions.
    unmasked_changed = dataclasses.replace(masked_changed, image_masks=obs.image_masks)
    assert not np.allclose(sample(m, unmasked_changed, noise=noise), base_actions, atol=1e-4)


def _reference_decode(m, obs, n):
    """Greedy decoding without a cache: re-run the whole prefix with the tokens so far appended (causal)."""
    tokens, ar, valid = obs.tokens, obs.token_ar_mask, obs.token_mask
    n_valid = jnp.sum(valid, axis=1)
    out = []
    for i in range(n):
        o = dataclasses.replace(obs, tokens=tokens, token_mask=valid, token_ar_mask=ar)
        prefix, prefix_out, _ = _prefill(m, o)
        idx = prefix.mask.shape[1] - obs.tokens.shape[1] + n_valid + i - 1
        h = jnp.take_along_axis(prefix_out, idx[:, None, None], axis=1)[:, 0]
        nxt = jnp.argmax(m.llm.embedder.logits(h), axis=-1).astype(jnp.int32)
        out.append(nxt)
        rows = jnp.arange(tokens.shape[0])
        tokens = tokens.at[rows, n_valid + i].set(nxt)
        valid = valid.at[rows, n_valid + i].set(True)
        ar = ar.at[rows, n_valid + i].set(True)
    return jnp.stack(out, axis=1)


@pytest.mark.parametrize("name", ["pi05-dummy", "pi0-fast-dummy"])
def test_kv_cached_decoding_equals_uncached(name):
    m = small(name)
    obs = observation(m)
    gen = generate(m, obs, max_new_tokens=5)
    np.testing.assert_array_equal(gen.tokens, _reference_decode(m, obs, 5))
    np.testing.assert_array_equal(gen.lengths, [5, 5])


def test_generate_eos_and_sampling():
    m = small()
    obs = observation(m)
    sampled = generate(m, obs, max_new_tokens=6, temperature=5.0, key=jr.key(3))
    row = [int(t) for t in sampled.tokens[0]]
    stop = next(i for i in range(1, 6) if row[i] not in row[:i])  # a token first emitted at step `stop`
    stopped = generate(m, obs, max_new_tokens=6, eos_id=row[stop], pad_id=0, temperature=5.0, key=jr.key(3))
    assert int(stopped.lengths[0]) == stop + 1
    np.testing.assert_array_equal(stopped.tokens[0], row[: stop + 1] + [0] * (5 - stop))
    s1 = generate(m, obs, max_new_tokens=6, temperature=1.0, key=jr.key(0))
    s2 = generate(m, obs, max_new_tokens=6, temperature=1.0, key=jr.key(0))
    s3 = generate(m, obs, max_new_tokens=6, temperature=5.0, key=jr.key(1))
    np.testing.assert_array_equal(s1.tokens, s2.tokens)
    assert not np.array_equal(s1.tokens, s3.tokens)
    with pytest.raises(ValueError, match="key"):
        generate(m, obs, max_new_tokens=2, temperature=1.0)


def test_infer_equals_sampling_on_the_decoded_subtask():
    """Hierarchical inference = decode the subtask, then sample actions with the subtask in the prompt."""
    m = small()
    obs = observation(m)
    noise = jr.normal(jr.key(6), (2, m.config.action_horizon, m.config.action_dim))
    eos = int(generate(m, obs, max_new_tokens=3).tokens[1, 2])  # example 1 stops after 3 tokens
    out = eqx.filter_jit(pi05.infer)(m, obs, max_subtask_tokens=4, eos_id=eos, noise=noise)
    assert int(out.subtask_lengths[1]) <= 3
    rows = jnp.arange(2)
    tokens, valid, ar = obs.tokens, obs.token_mask, obs.token_ar_mask
    n_valid = jnp.sum(obs.token_mask, axis=1)
    for i in range(4):
        keep = i < out.subtask_lengths
        tokens = tokens.at[rows, n_valid + i].set(
            jnp.where(keep, out.subtask[:, i], tokens[rows, n_valid + i])
        )
        valid = valid.at[rows, n_valid + i].set(keep | valid[rows, n_valid + i])
        ar = ar.at[rows, n_valid + i].set(keep)
    ref_obs = dataclasses.replace(obs, tokens=tokens, token_mask=valid, token_ar_mask=ar)
    ref = sample(m, ref_obs, noise=noise)
    np.testing.assert_allclose(out.actions, ref, atol=2e-5)
    # The subtask matters: without it the actions differ (so the comparison above can fail).
    assert float(jnp.max(jnp.abs(sample(m, obs, noise=noise) - ref))) > 1e-2


def test_same_noise_same_actions_and_prefix_mask():
    m = small()
    obs = observation(m)
    a1 = sample(m, obs, key=jr.key(0))
    a2 = sample(m, obs, key=jr.key(0))
    np.testing.assert_array_equal(a1, a2)
    prefix = embed_prefix(m, obs)
    assert prefix.tokens.shape[1] == m.config.prefix_len


def _direct_ce(m, obs, prefix_out):
    """Cross-entropy the plain way: [B, L, V] log-softmax and a gather of the targets."""
    logp = jax.nn.log_softmax(m.llm.embedder.logits(prefix_out[:, -16:][:, :-1]), axis=-1)
    nll = -jnp.take_along_axis(logp, obs.tokens[:, 1:, None], axis=-1)[..., 0]
    w = (obs.token_loss_mask & obs.token_mask)[:, 1:].astype(jnp.float32)
    return jnp.sum(nll * w, axis=1) / jnp.maximum(jnp.sum(w, axis=1), 1.0)


def _chunked_ce(m, obs, prefix_out):
    from pi05 import token_loss

    old = token_loss.CE_CHUNK
    try:
        token_loss.CE_CHUNK = 4  # 2 x 15 positions in chunks of 8 rows: 4 chunks, the last one padded
        return token_loss.token_ce(m, obs, prefix_out)
    finally:
        token_loss.CE_CHUNK = old


def test_chunked_cross_entropy_equals_direct():
    m = small(max_token_len=16)
    obs = with_targets(observation(m), start=3, stop=15)
    _, prefix_out, _ = _prefill(m, obs)
    direct = _direct_ce(m, obs, prefix_out)
    assert float(direct[0]) > 0 and float(direct[1]) == 0.0
    np.testing.assert_allclose(_chunked_ce(m, obs, prefix_out), direct, rtol=1e-5)


def test_chunked_cross_entropy_has_the_direct_gradient():
    """`token_ce` picks the target logit by comparison, not by a gather: the same gradients."""
    m = small(max_token_len=16)
    obs = with_targets(observation(m), start=3, stop=15)
    _, prefix_out, _ = _prefill(m, obs)

    def grads(ce):
        f = lambda e, x: jnp.sum(ce(eqx.tree_at(lambda mm: mm.llm.embedder, m, e), obs, x))
        return eqx.filter_grad(f)(m.llm.embedder, prefix_out), jax.grad(f, argnums=1)(
            m.llm.embedder, prefix_out
        )

    (ge_c, gx_c), (ge_d, gx_d) = grads(_chunked_ce), grads(_direct_ce)
    for a, b in zip(jax.tree.leaves(ge_c), jax.tree.leaves(ge_d), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(gx_c, gx_d, rtol=1e-4, atol=1e-7)
    assert float(jnp.abs(gx_d).max()) > 0


def _ce_both_ways(m, obs, prefix_out):
    """`token_ce` with logits at target positions only (the default) and at every position."""
    from pi05 import token_loss

    def ce(compact):
        def f(x):
            old = token_loss.CE_CHUNK, token_loss.CE_COMPACT
            token_loss.CE_CHUNK, token_loss.CE_COMPACT = 4, compact
            try:
                per = token_loss.token_ce(m, obs, x)
                return jnp.sum(per), per
            finally:
                token_loss.CE_CHUNK, token_loss.CE_COMPACT = old

        return jax.value_and_grad(f, has_aux=True)(prefix_out)

    return ce(True), ce(False)


def _targets_in_both_rows(obs):
    pos = jnp.arange(obs.tokens.shape[1])[None, :]
    row = jnp.arange(obs.tokens.shape[0])[:, None]
    target = jnp.where(row == 0, (pos >= 3) & (pos < 11), pos >= 6)  # 8 and 10 targets
    return dataclasses.replace(obs, token_ar_mask=target, token_loss_mask=target)


def test_cross_entropy_at_targets_only_equals_every_position():
    """Sorting the targets to the front and skipping chunks without one changes nothing but the cost."""
    m = small(max_token_len=16)
    obs = _targets_in_both_rows(observation(m))
    _, prefix_out, _ = _prefill(m, obs)
    ((_, per_c), g_c), ((_, per_d), g_d) = _ce_both_ways(m, obs, prefix_out)
    np.testing.assert_allclose(per_c, per_d, rtol=1e-5)
    np.testing.assert_allclose(per_c, _direct_ce(m, obs, prefix_out), rtol=1e-5)
    np.testing.assert_allclose(g_c, g_d, rtol=1e-4, atol=1e-7)
    assert float(per_c[0]) != float(per_c[1])  # each example's own targets, not a batch mean


def test_cross_entropy_ignores_outputs_at_positions_without_a_target():
    """A non-finite output where no token is predicted leaves the loss and its gradient finite."""
    m = small(max_token_len=16)
    obs = _targets_in_both_rows(observation(m))
    _, prefix_out, _ = _prefill(m, obs)
    text = prefix_out.shape[1] - 16
    bad = prefix_out.at[0, text + 12].set(jnp.nan).at[1, text + 2].set(jnp.inf)  # predict tokens 13 and 3
    for (_, per), g in _ce_both_ways(m, obs, bad):
        np.testing.assert_allclose(per, _direct_ce(m, obs, prefix_out), rtol=1e-5)
        assert np.isfinite(np.asarray(g)).all() and float(jnp.abs(g[0, text + 12]).max()) == 0.0


def test_cross_entropy_without_targets_is_zero():
    m = small(max_token_len=16)
    obs = observation(m)
    obs = dataclasses.replace(obs, token_loss_mask=jnp.zeros_like(obs.token_mask))
    _, prefix_out, _ = _prefill(m, obs)
    for (_, per), g in _ce_both_ways(m, obs, prefix_out):
        np.testing.assert_array_equal(per, 0.0)
        np.testing.assert_array_equal(g, 0.0)


@pytest.mark.parametrize("patch,size", [(4, 32), (14, 56)])
def test_patch_stem_is_the_convolution(patch, size):
    """SigLIP's patch embedding as one GEMM over the cut image equals the stride-p VALID convolution."""

    from pi05.nn.layers import expand_to
    from pi05.siglip import Siglip, siglip_preset

    cfg = siglip_preset("mu/14", image_size=size, patch_size=patch)
    m = Siglip(cfg, 16, key=jax.random.key(0))
    m = eqx.tree_at(lambda t: t.patch_bias, m, jax.random.normal(jax.random.key(1), m.patch_bias.shape))
    img = jax.random.uniform(jax.random.key(2), (2, size, size, 3), minval=-1, maxval=1)
    conv = jax.lax.conv_general_dilated(
        img, m.patch_kernel, (patch, patch), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC")
    ) + expand_to(m.patch_bias, 4)
    got = m.stem(img)
    assert got.shape == conv.shape == (2, size // patch, size // patch, cfg.width)
    assert jnp.allclose(got, conv, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="images: expected square sides divisible by patch_size"):
        m.stem(img[:, : size - 2, : size - 2])


@pytest.mark.parametrize("unstacked", [False, True])
def test_language_guidance_is_linear_in_its_weight(unstacked):
    """`infer(guidance=w)`: one Euler step moves by (1 + w)·v_text − w·v_images, so the chunk is linear in
    w, and hiding the text changes the velocity."""
    m = pi05.unstack_layers(small()) if unstacked else small()
    obs = observation(m)
    noise = jr.normal(jr.key(4), (obs.batch_size, m.config.action_horizon, m.config.action_dim))

    def run(w):
        return pi05.infer(
            m, obs, max_subtask_tokens=3, eos_id=-1, noise=noise, num_steps=1, guidance=w
        ).actions

    a0, a1, a2 = run(0.0), run(1.0), run(2.0)  # w = 0 takes `infer`'s plain path
    np.testing.assert_allclose(a2 - a1, a1 - a0, rtol=1e-4, atol=1e-4)
    assert float(jnp.abs(a1 - a0).max()) > 1e-3  # the text moves the flow
    with pytest.raises(ValueError, match="guidance: expected >= 0"):
        pi05.infer(m, obs, max_subtask_tokens=3, eos_id=-1, noise=noise, num_steps=1, guidance=-1.0)
