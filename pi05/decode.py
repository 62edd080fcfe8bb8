"""Autoregressive decoding (`generate`) and hierarchical inference (`infer`) over a KV cache.

`generate` prefills the backbone over the prefix once, then appends one token per step into a
fixed-capacity cache (static shapes: one compiled step for any prompt). Right padding is allowed: the first
token is predicted from each example's last valid prompt token, and the new tokens take the positions that
follow it. After an example emits `eos_id`, its later tokens are `pad_id` and it stops counting.

`infer` is π0.5's hierarchical inference: decode the subtask text, then sample the action chunk with the
expert attending to the prefix *and* the decoded subtask, reusing the decoding cache (no second prefix
pass). The training layout matches: subtask tokens are causal text the expert may see.

Axis letters: B batch, P prefix length, N new tokens, C cache capacity (P + N), V vocabulary.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

from pi05 import flow
from pi05.nn import KVCache
from pi05.vla import (
    VLA,
    Observation,
    _streams,
    buffer_slots,
    cached_velocity,
    flow_field,
    flow_modulations,
    initial_noise,
    prefill,
    present,
)


class Generated(eqx.Module):
    tokens: Int[Array, "b n"]  # pad_id after EOS
    lengths: Int[Array, " b"]  # tokens up to and including EOS (N where none)
    cache: KVCache  # prefix + every generated token (capacity C >= P + N: `vla.buffer_slots`)
    cache_mask: Bool[Array, "b c"]  # valid slots: the valid prefix and the generated tokens up to EOS
    next_position: Int[Array, " b"]  # position of the token after the last valid one
    passes: Int[Array, ""] | int = 0  # backbone passes after the prefill (a checked draft: 1 + the loop's)


def _pick(logits: Float[Array, "b v"], key: PRNGKeyArray | None, temperature: float) -> Int[Array, " b"]:
    if temperature <= 0.0:
        return jnp.argmax(logits, axis=-1).astype(jnp.int32)
    if key is None:
        raise ValueError("generate: temperature > 0 needs a `key`")
    return jr.categorical(key, logits / temperature, axis=-1).astype(jnp.int32)


def generate(
    model: VLA,
    obs: Observation,
    *,
    max_new_tokens: int,
    eos_id: int | None = None,
    pad_id: int = 0,
    temperature: float = 0.0,
    key: PRNGKeyArray | None = None,
    draft: Array | None = None,  # checked by `check_draft`: its error names the field
) -> Generated:
    """Decode up to `max_new_tokens` tokens after the prompt, greedy (temperature 0) or sampled; with a
    `draft` of the tokens, greedy speculative decoding (`decode_after`)."""
    if max_new_tokens < 1:
        raise ValueError(f"max_new_tokens: expected >= 1, got {max_new_tokens}")
    prefix, prefix_out, cache = prefill(model, obs)
    return decode_after(
        model,
        prefix.mask,
        last_hidden(prefix.mask, prefix_out),
        cache,
        max_new_tokens=max_new_tokens,
        eos_id=eos_id,
        pad_id=pad_id,
        temperature=temperature,
        key=key,
        draft=draft,
    )


def last_hidden(mask: Bool[Array, "b p"], prefix_out: Float[Array, "b p d"]) -> Float[Array, "b d"]:
    """The backbone's output at each example's last valid prefix token (it predicts the first new one)."""
    last = mask.shape[1] - 1 - jnp.argmax(mask[:, ::-1], axis=1)
    return jnp.take_along_axis(prefix_out, last[:, None, None], axis=1)[:, 0]


def decode_after(
    model: VLA,
    prefix_mask: Bool[Array, "b p"],
    h_last: Float[Array, "b d"],
    cache: KVCache,
    *,
    max_new_tokens: int,
    eos_id: int | None = None,
    pad_id: int = 0,
    temperature: float = 0.0,
    key: PRNGKeyArray | None = None,
    draft: Array | None = None,  # checked by `check_draft`: its error names the field
) -> Generated:
    """`generate`'s decoding loop after the prefill: from the prefix's valid mask, its last valid token's
    output (`last_hidden`) and its KV cache.

    `draft` (`[B, max_new_tokens]` token ids, greedy decoding only) is a guess of the tokens, typically
    the subtask decoded at the previous control step: one pass over the whole draft checks it (greedy
    speculative decoding), and the step-by-step loop runs only from the first token the model would not
    have chosen (for the whole batch: from the earliest such token among its examples). Any draft gives
    the tokens of greedy decoding without it (up to the rounding of a many-token pass against one-token
    passes); a right one costs one pass instead of `max_new_tokens`. Ids after an EOS in the draft are
    free (as is everything after the model's EOS); ids outside the vocabulary are clipped into it.
    """
    b, p = prefix_mask.shape
    n = max_new_tokens
    n_valid = jnp.sum(prefix_mask.astype(jnp.int32), axis=1)
    keys = None if key is None else jr.split(key, n + 1)
    first = _pick(model.llm.embedder.logits(h_last), None if keys is None else keys[0], temperature)
    cap = buffer_slots(model.config, p + n)  # unused slots past p + n stay masked
    cache = cache.with_capacity(cap)
    slots = jnp.arange(cap)
    stacked_keys = None if keys is None else keys[1:]
    eos = jnp.int32(-1 if eos_id is None else eos_id)
    prefix_slots = jnp.pad(prefix_mask, ((0, 0), (0, cap - p))) & (slots < p)[None, :]

    def one_token(cache, tok, i):
        """Token `tok` ([B]) at new-token index `i`: its KV written to slot p + i, the next token's logits."""
        x = model.llm.embedder.embed(tok[:, None], model.config.compute_dtype)
        mask = (prefix_slots | ((slots >= p) & (slots <= p + i))[None, :])[:, None, :]
        outs, cache = model.llm(_streams(model, x), (n_valid + i)[:, None], mask, cache=cache)
        return model.llm.embedder.logits(present(outs[0])[:, 0]), cache

    if draft is not None:
        tokens, cache, passes = _drafted(
            model, draft, n, first, cache, one_token, prefix_slots, n_valid, p, eos, temperature
        )
        tokens = jnp.where(_after_eos(tokens, eos), jnp.int32(pad_id), tokens)  # as the scan emits them
    else:

        def step(carry, xs):
            cache, tok, done = carry
            i, k = xs
            logits, cache = one_token(cache, tok, i)
            nxt = _pick(logits, k, temperature)
            emitted = jnp.where(done, jnp.int32(pad_id), tok)
            done = done | (tok == eos)
            return (cache, nxt, done), emitted

        init = (cache, first, jnp.zeros((b,), bool))
        (cache, _, _), tokens = jax.lax.scan(step, init, (jnp.arange(n, dtype=jnp.int32), stacked_keys))
        tokens, passes = tokens.T, n
    is_eos = tokens == eos
    lengths = jnp.where(jnp.any(is_eos, axis=1), jnp.argmax(is_eos, axis=1) + 1, n).astype(jnp.int32)
    gen_valid = jnp.arange(n)[None, :] < lengths[:, None]
    return Generated(
        tokens=tokens,
        lengths=lengths,
        cache=KVCache(cache.k, cache.v),
        # Slots past p + n (a buffer rounded up for the Pallas attention, `buffer_slots`) hold nothing.
        cache_mask=jnp.pad(jnp.concatenate([prefix_mask, gen_valid], axis=1), ((0, 0), (0, cap - p - n))),
        next_position=n_valid + lengths,
        passes=passes,
    )


def _after_eos(tokens: Int[Array, "b n"], eos: Array) -> Bool[Array, "b n"]:
    """True at the tokens that follow a row's first EOS."""
    is_eos = (tokens == eos).astype(jnp.int32)
    return (jnp.cumsum(is_eos, axis=1) - is_eos) > 0


def check_draft(draft: Array, b: int, n: int, temperature: float) -> None:
    """Raises ValueError, naming `draft`, for a draft of the wrong shape or dtype, or with sampling."""
    if temperature > 0.0:
        raise ValueError(
            f"draft: speculative decoding is greedy only (temperature 0), got temperature {temperature}"
        )
    if tuple(draft.shape) != (b, n) or not jnp.issubdtype(draft.dtype, jnp.integer):
        raise ValueError(
            f"draft: expected integer token ids of shape {(b, n)}, got {draft.dtype} {tuple(draft.shape)}"
        )


def _drafted(model, draft, n, first, cache, one_token, prefix_slots, n_valid, p, eos, temperature):
    """Greedy speculative decoding against `draft`: returns the n raw tokens (not yet padded after EOS),
    the cache with their keys and values in slots p … p + n − 1, and the number of backbone passes."""
    b = first.shape[0]
    check_draft(draft, b, n, temperature)
    d = jnp.clip(draft.astype(jnp.int32), 0, model.config.vocab_size - 1)
    cap = cache.capacity
    slots = jnp.arange(cap)
    # One pass over the draft: token j at position n_valid + j and slot p + j, causal among the draft.
    j = jnp.arange(n)
    mask = prefix_slots[:, None, :] | ((slots[None, :] >= p) & (slots[None, :] <= p + j[:, None]))[None]
    x = model.llm.embedder.embed(d, model.config.compute_dtype)
    outs, cache = model.llm(_streams(model, x), n_valid[:, None] + j[None, :], mask, cache=cache)
    pred = jnp.argmax(model.llm.embedder.logits(present(outs[0])), axis=-1).astype(jnp.int32)
    # The model's tokens while the draft holds: t_0 from the prefix, t_(j+1) after draft tokens 0 … j.
    verified = jnp.concatenate([first[:, None], pred[:, :-1]], axis=1)
    ok = (verified == d) | _after_eos(verified, eos)
    accepted = jnp.min(jnp.sum(jnp.cumprod(ok.astype(jnp.int32), axis=1), axis=1))  # the batch's shortest run
    # Tokens 0 … accepted are the model's (the last one its correction); the loop goes on from there.
    tokens = jnp.where(j[None, :] <= accepted, verified, 0)

    def cond(carry):
        i, _, tokens = carry
        done = jnp.any((tokens == eos) & (j[None, :] < i), axis=1)
        return (i < n) & ~jnp.all(done)

    def body(carry):
        i, cache, tokens = carry
        tok = jnp.take_along_axis(tokens, jnp.broadcast_to(i, (b, 1)), axis=1)[:, 0]
        logits, cache = one_token(KVCache(cache.k, cache.v, jnp.int32(p) + i), tok, i)
        nxt = jnp.argmax(logits, axis=-1).astype(jnp.int32)
        tokens = jnp.where((j == i + 1)[None, :], nxt[:, None], tokens)
        return i + 1, cache, tokens

    stop, cache, tokens = jax.lax.while_loop(cond, body, (accepted, cache, tokens))
    return tokens, cache, 1 + stop - accepted


class Inferred(eqx.Module):
    subtask: Int[Array, "b n"]
    subtask_lengths: Int[Array, " b"]
    actions: Float[Array, "b h a"]


def subtask_velocity(
    model: VLA,
    obs: Observation,
    *,
    max_subtask_tokens: int,
    eos_id: int,
    temperature: float = 0.0,
    key: PRNGKeyArray | None = None,
):
    """Decode the subtask, then return `(generated, velocity)`: the expert's velocity field over the
    decoding cache, seeing what it sees in training (the expert-visible prompt and the decoded subtask).
    The flow integration is the caller's (`infer`: Euler; `pi05.rtc.infer`: guided)."""
    gen, visible = _decode_subtask(model, obs, max_subtask_tokens, eos_id, temperature, key)
    return gen, cached_velocity(model, obs, gen.cache, visible, gen.next_position)


def _decode_subtask(
    model, obs, max_subtask_tokens, eos_id, temperature, key, draft=None
) -> tuple[Generated, Array]:
    """The decoded subtask and which cache slots the expert sees (the expert-visible prompt, the subtask)."""
    gen = generate(
        model,
        obs,
        max_new_tokens=max_subtask_tokens,
        eos_id=eos_id,
        temperature=temperature,
        key=key,
        draft=draft,
    )
    return gen, subtask_visible(model, obs, gen)


def subtask_visible(model: VLA, obs: Observation, gen: Generated) -> Bool[Array, "b c"]:
    """The decoding cache's slots the expert sees: the valid images, the expert-visible prompt and the
    decoded subtask."""
    prefix_visible = (
        obs.token_mask if obs.token_expert_mask is None else obs.token_expert_mask & obs.token_mask
    )
    n_img = _image_tokens(model)
    return jnp.concatenate(
        [gen.cache_mask[:, :n_img], prefix_visible, gen.cache_mask[:, n_img + obs.tokens.shape[1] :]], axis=1
    )


def _image_tokens(model: VLA) -> int:
    """How many image tokens open the prefix (and the decoding cache)."""
    return len(model.config.cameras) * model.config.vision.num_patches


def _images_only(model: VLA, visible: Bool[Array, "b s"]) -> Bool[Array, "b s"]:
    """The expert's visible slots with the text (prompt, decoded subtask) hidden: the images alone."""
    return visible.at[:, _image_tokens(model) :].set(False)


def _guided(v_text, v_images, w: float, s_text, s_images):
    """The guided velocity field `(1 + w)·v_text − w·v_images`, carrying both fields' states."""
    if s_text is None:

        def velocity(x, t, *extra):
            return (1.0 + w) * v_text(x, t, *extra) - w * v_images(x, t, *extra)

        return velocity, None

    def stateful(x, t, extra, s):
        a, s1 = v_text(x, t, extra, s[0])
        c, s2 = v_images(x, t, extra, s[1])
        return (1.0 + w) * a - w * c, (s1, s2)

    return stateful, (s_text, s_images)


def infer(
    model: VLA,
    obs: Observation,
    *,
    max_subtask_tokens: int,
    eos_id: int,
    key: PRNGKeyArray | None = None,
    noise: Float[Array, "b h a"] | None = None,
    num_steps: int = 10,
    temperature: float = 0.0,
    guidance: float = 0.0,
    draft: Array | None = None,  # checked by `check_draft`: its error names the field
) -> Inferred:
    """Hierarchical inference: subtask text first, then the action chunk conditioned on it.

    `guidance` w > 0 steers the flow toward what the text asks (classifier-free guidance on the
    language): v = v_text + w·(v_text − v_images), where v_images is the expert's velocity with the
    prompt and the decoded subtask hidden from it (the images alone). Two expert passes per step.

    `draft` (`[B, max_subtask_tokens]`, greedy only): a guess of the subtask's tokens, such as the
    previous call's `Inferred.subtask`; it is checked in one pass (`decode_after`) and leaves the result
    as without it, costing one backbone pass instead of one per token when it is right."""
    if guidance < 0:
        raise ValueError(f"guidance: expected >= 0, got {guidance}")
    cfg = model.config
    b = obs.batch_size
    kgen, knoise = (None, None) if key is None else jr.split(key)
    noise = initial_noise(model, b, knoise, noise, "infer")
    gen, visible = _decode_subtask(model, obs, max_subtask_tokens, eos_id, temperature, kgen, draft)
    velocity, state = flow_field(model, obs, gen.cache, visible, gen.next_position)
    if guidance > 0:
        no_text = _images_only(model, visible)
        # As in training with the text hidden (`Prefix.expert_start`): the expert's tokens follow the
        # last visible token, here the valid image tokens (positions count valid tokens, images first).
        start = jnp.sum(no_text.astype(jnp.int32), axis=1)
        images_only, state_u = flow_field(model, obs, gen.cache, no_text, start)
        velocity, state = _guided(velocity, images_only, guidance, state, state_u)
    mods = flow_modulations(model, b, num_steps)
    actions = flow.integrate(velocity, noise, num_steps, unroll=cfg.unroll, per_step=mods, state=state)
    return Inferred(gen.tokens, gen.lengths, actions)
