"""`sample_actions` as a chain of compiled stages whose host dispatch overlaps the device's work.

    sampler = StagedSampler(model, example_obs, num_steps=10, flow_segments=5)   # compiles each stage
    actions = sampler(obs, noise=noise)      # dispatched, not waited for: the same values as sample_actions
    hier = StagedInfer(model, example_obs, max_subtask_tokens=12, eos_id=eos)   # `pi05.infer`, staged
    out = hier(obs, noise=noise)             # Inferred(subtask, subtask_lengths, actions)

Why: at batch 1 a call of the one-program sampler spends milliseconds on the host before and while the
device runs it (on an H200, session 24: 5.9 ms of a 23.1 ms `sample_actions`, in XLA's launch of its
~3 900 kernels), and the device waits for it. Split into stages (the vision encoder, the backbone over
the prefix, then the Euler loop in `flow_segments` spans), each dispatched as soon as the previous one is
queued, the host prepares stage k + 1 while the device runs stage k; only the first (smallest) stage's
launch is exposed. On an H200 (session 26) `sample_actions` at batch 1 drops from 23.15 to 21.18 ms with
5 spans, and compiles in 58 s instead of 87 s (`benchmarks/inference.py --staged 5`). `StagedInfer`
does the same for hierarchical inference: the vision encoder, the prefill, the subtask's decoding, then
the flow spans over the decoding cache. The stages pass device arrays to each other (the flow buffer is
donated from span to span), so nothing returns to the host before the actions.

The stages compute what `sample_actions` and `infer` compute, op for op: `integrate_span` runs the same
Euler steps at the same times, the spans chained give `integrate`'s result, and `decode.decode_after`
is `generate`'s loop (`tests/model/test_staged.py`; on the H200 the largest difference from the
one-program sampler was 0). The model's weights are arguments of every stage (not constants), so
`sampler.model` may be replaced by any model of the same structure (a fine-tune) without recompiling.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import jax.random as jr
from jaxtyping import Array, Float, PRNGKeyArray

from pi05 import flow
from pi05.decode import Inferred, check_draft, decode_after, last_hidden, subtask_visible
from pi05.vla import (
    VLA,
    Observation,
    _require_expert,
    check_observation,
    embed_images,
    embed_prefix,
    flow_field,
    flow_modulations,
    flow_velocity,
    initial_noise,
    prefill,
)


def spans(num_steps: int, segments: int) -> list[tuple[int, int]]:
    """`segments` contiguous (start, stop) spans of the `num_steps` Euler steps, as even as they divide."""
    if not 1 <= segments <= num_steps:
        raise ValueError(f"flow_segments: expected 1 to num_steps={num_steps}, got {segments}")
    edges = [round(i * num_steps / segments) for i in range(segments + 1)]
    return list(itertools.pairwise(edges))


def _prefix(model: VLA, obs: Observation, image_tokens: list[Array], num_steps: int):
    """The backbone over the prefix; returns what the flow spans read: the cache (a per-layer model: the
    flow buffer with room for the expert's slots), the expert's visible prefix and start, and the
    modulations of every step."""
    prefix = embed_prefix(model, obs, image_tokens)
    _, _, cache = prefill(model, obs, prefix)
    return _flow_inputs(model, obs, cache, prefix.expert_mask, prefix.expert_start, num_steps)


def _flow_inputs(model: VLA, obs: Observation, cache, visible, start, num_steps: int):
    """What every flow span reads: the cache the expert attends to (a per-layer model: the flow buffer
    with room for the expert's slots), its visible slots and start, and every step's modulations."""
    _, buffer = flow_field(model, obs, cache, visible, start)
    held = cache if buffer is None else buffer
    return held, visible, start, flow_modulations(model, obs.batch_size, num_steps)


def _span(
    model: VLA, obs: Observation, held, visible, start, mods, x, *, num_steps: int, span: tuple[int, int]
):
    velocity = flow_velocity(model, obs, held, visible, start)
    state = held if held.per_layer else None
    x, state = flow.integrate_span(
        velocity, x, num_steps, *span, unroll=model.config.unroll, per_step=mods, state=state
    )
    return x, state


def _leaf_shapes(obs: Observation) -> dict[str, tuple[tuple[int, ...], str]]:
    leaves = jax.tree_util.tree_flatten_with_path(obs)[0]
    return {jax.tree_util.keystr(k): (tuple(v.shape), str(v.dtype)) for k, v in leaves}


class _Stages:
    """Compiles stages (`jax.jit(...).lower(...).compile()`), recording the seconds each took."""

    def __init__(
        self, model: VLA, example: Observation, num_steps: int, flow_segments: int | None, progress: bool
    ):
        check_observation(model.config, example)
        _require_expert(model)
        self.model = model
        self.num_steps = num_steps
        segments = min(5, num_steps) if flow_segments is None else flow_segments
        self.spans: Sequence[tuple[int, int]] = spans(num_steps, segments)
        self.compile_s: dict[str, float] = {}
        self._progress = progress
        self._example = _leaf_shapes(example)

    def _check(self, obs: Observation) -> None:
        """The observation's config checks, then its shapes against the compiled example's."""
        check_observation(self.model.config, obs)
        got = _leaf_shapes(obs)
        for name, want in self._example.items():
            if got.get(name) != want:
                raise ValueError(
                    f"observation{name}: compiled for {want[0]} {want[1]}, got "
                    f"{'nothing' if name not in got else f'{got[name][0]} {got[name][1]}'}; build a "
                    f"{type(self).__name__} for this shape"
                )

    def _build(self, name, fn, *args, donate=()):
        t0 = time.perf_counter()
        out = jax.jit(fn, donate_argnums=donate).lower(*args).compile()
        self.compile_s[name] = time.perf_counter() - t0
        if self._progress:
            print(f"  compiled {name} in {self.compile_s[name]:.1f} s", flush=True)
        return out

    def _build_spans(self, example: Observation, held, visible, start, mods) -> None:
        model, n = self.model, self.num_steps
        x = self._noise_like(model, example)
        self._per_layer = held.per_layer
        self._spans = []
        for span in self.spans:
            fn = lambda m, o, h, v, s, md, x_, span=span: _span(m, o, h, v, s, md, x_, num_steps=n, span=span)
            # The per-layer flow buffer moves from span to span in place; a stacked cache is only read.
            donate = (2,) if held.per_layer else ()
            args = (model, example, held, visible, start, mods, x)
            self._spans.append(self._build(f"flow {span[0]}-{span[1]}", fn, *args, donate=donate))

    def _run_spans(self, obs: Observation, held, visible, start, mods, x) -> Array:
        for compiled in self._spans:
            x, state = compiled(self.model, obs, held, visible, start, mods, x)
            if self._per_layer:
                held = state
        return x

    @staticmethod
    def _noise_like(model: VLA, obs: Observation) -> jax.ShapeDtypeStruct:
        cfg = model.config
        return jax.ShapeDtypeStruct((obs.batch_size, cfg.action_horizon, cfg.action_dim), jnp.float32)


class StagedSampler(_Stages):
    """Compiled stages of `sample_actions` for one observation shape; see the module doc.

    `flow_segments` splits the Euler loop into that many compiled spans (1: one flow program; default
    min(5, num_steps): 5 was the fastest of 2, 5 and 10 on an H200 at 10 steps, session 26). Each
    stage is compiled ahead in the constructor; `compile_s` holds the seconds per stage. Calling checks
    the observation like `sample_actions` does and dispatches the stages without waiting;
    `jax.block_until_ready` the result to time it.
    """

    def __init__(
        self,
        model: VLA,
        example: Observation,
        *,
        num_steps: int = 10,
        flow_segments: int | None = None,
        progress: bool = False,
    ):
        super().__init__(model, example, num_steps, flow_segments, progress)
        self._vision = self._build("vision", embed_images, model, example)
        tokens = jax.eval_shape(embed_images, model, example)
        prefix_fn = lambda m, o, t: _prefix(m, o, t, num_steps)
        self._prefix = self._build("prefix", prefix_fn, model, example, tokens)
        self._build_spans(example, *jax.eval_shape(prefix_fn, model, example, tokens))

    def __call__(
        self,
        obs: Observation,
        *,
        key: PRNGKeyArray | None = None,
        noise: Float[Array, "b h a"] | None = None,
    ) -> Float[Array, "b h a"]:
        model = self.model
        self._check(obs)
        x = initial_noise(model, obs.batch_size, key, noise, "StagedSampler")
        tokens = self._vision(model, obs)
        return self._run_spans(obs, *self._prefix(model, obs, tokens), x)


def _prefill(model: VLA, obs: Observation, image_tokens: list[Array]):
    prefix = embed_prefix(model, obs, image_tokens)
    _, out, cache = prefill(model, obs, prefix)
    return prefix.mask, last_hidden(prefix.mask, out), cache


def _decode(
    model, obs, prefix_mask, h_last, cache, key, draft, *, num_steps, subtask_tokens, eos_id, temperature
):
    """The subtask decoded after the prefill (checking `draft` when given), and what the flow spans read
    (`_flow_inputs`)."""
    gen = decode_after(
        model,
        prefix_mask,
        h_last,
        cache,
        max_new_tokens=subtask_tokens,
        eos_id=eos_id,
        temperature=temperature,
        key=key,
        draft=draft,
    )
    visible = subtask_visible(model, obs, gen)
    flow_in = _flow_inputs(model, obs, gen.cache, visible, gen.next_position, num_steps)
    return (gen.tokens, gen.lengths), flow_in


class StagedInfer(_Stages):
    """Compiled stages of `pi05.infer` (no guidance): the vision encoder, the prefill, the subtask's
    decoding, then the Euler loop in `flow_segments` spans; dispatched back to back like
    `StagedSampler`. Returns `infer`'s `Inferred`, the same values (`tests/model/test_staged.py`).

    `drafted=True` (greedy only) compiles the decoding stage with a draft of the subtask's tokens
    (`pi05.infer`'s `draft`): each call takes `draft=` (say the previous call's `subtask`; none: a
    wrong guess of zeros), checked in one pass."""

    def __init__(
        self,
        model: VLA,
        example: Observation,
        *,
        max_subtask_tokens: int,
        eos_id: int,
        num_steps: int = 10,
        temperature: float = 0.0,
        flow_segments: int | None = None,
        progress: bool = False,
        drafted: bool = False,
    ):
        super().__init__(model, example, num_steps, flow_segments, progress)
        if max_subtask_tokens < 1:
            raise ValueError(f"max_subtask_tokens: expected >= 1, got {max_subtask_tokens}")
        self.temperature = temperature
        self.drafted, self.max_subtask_tokens = drafted, max_subtask_tokens
        draft = None
        if drafted:
            draft = jnp.zeros((example.batch_size, max_subtask_tokens), jnp.int32)
            check_draft(draft, example.batch_size, max_subtask_tokens, temperature)
        self._vision = self._build("vision", embed_images, model, example)
        tokens = jax.eval_shape(embed_images, model, example)
        self._prefill = self._build("prefill", _prefill, model, example, tokens)
        mask, h_last, cache = jax.eval_shape(_prefill, model, example, tokens)
        decode_fn = lambda m, o, pm, h, c, k, d: _decode(
            m,
            o,
            pm,
            h,
            c,
            k,
            d,
            num_steps=num_steps,
            subtask_tokens=max_subtask_tokens,
            eos_id=eos_id,
            temperature=temperature,
        )
        key = jax.eval_shape(lambda: jr.key(0)) if temperature > 0 else None
        # Not donated: the decoding grows the prefill's cache into a larger buffer (a new array).
        self._decode = self._build("decode", decode_fn, model, example, mask, h_last, cache, key, draft)
        _, flow_in = jax.eval_shape(decode_fn, model, example, mask, h_last, cache, key, draft)
        self._build_spans(example, *flow_in)

    def __call__(
        self,
        obs: Observation,
        *,
        key: PRNGKeyArray | None = None,
        noise: Float[Array, "b h a"] | None = None,
        draft: Array | None = None,
    ) -> Inferred:
        model = self.model
        self._check(obs)
        if draft is not None and not self.drafted:
            raise ValueError("draft: this StagedInfer was compiled without one (build it with drafted=True)")
        if self.drafted:
            b, n = obs.batch_size, self.max_subtask_tokens
            draft = jnp.zeros((b, n), jnp.int32) if draft is None else draft
            check_draft(draft, b, n, self.temperature)
            draft = draft.astype(jnp.int32)
        kgen, knoise = (None, None) if key is None else jr.split(key)  # as `infer` splits it
        if self.temperature > 0 and kgen is None:
            raise ValueError("StagedInfer: temperature > 0 needs a `key`")
        x = initial_noise(model, obs.batch_size, knoise, noise, "StagedInfer")
        tokens = self._vision(model, obs)
        mask, h_last, cache = self._prefill(model, obs, tokens)
        (subtask, lengths), flow_in = self._decode(
            model, obs, mask, h_last, cache, kgen if self.temperature > 0 else None, draft
        )
        return Inferred(subtask, lengths, self._run_spans(obs, *flow_in, x))
