"""The token loss: next-token cross-entropy with logits only where a token is predicted.

`pi05.vla.loss_terms` calls `token_ce` on the backbone's prefix outputs. `CE_CHUNK` and `CE_COMPACT` are
module settings that benchmarks and tests change (`benchmarks/train_step.py --ce-chunk`,
`--ce-every-position`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

if TYPE_CHECKING:
    from pi05.vla import VLA, Observation

CE_CHUNK = 16  # rows of logits per chunk, per example: [B * 16, V] float32 at a time, not [B, L, V]
CE_COMPACT = True  # logits only at target positions (False: at every position; benchmarks' baseline)


def token_ce(model: VLA, obs: Observation, prefix_out: Float[Array, "b p d"]) -> Float[Array, " b"]:
    """Next-token cross-entropy averaged over each example's `token_loss_mask` tokens (0 where none).

    Only positions with a target get logits. The batch's positions are flattened and the targets moved
    to the front (a stable sort, so in order), then the logits over the vocabulary (257k for PaliGemma)
    are computed `CE_CHUNK * B` rows at a time under `jax.checkpoint`, over the chunks that hold targets
    only (a `lax.switch` over their count): neither pass holds `[B, L, V]` float32 logits (27 GB at
    batch 32 with 200 tokens), and the work follows the target count, not the padded length (the main
    job's batches have ~500 targets in 32 x 71 positions; π0.5's full-size benchmark 60 of 199 per
    example). A scan that skipped empty chunks inside it (`lax.cond`) would still add a zero gradient of
    the whole table per chunk in its backward (257k x 2048 floats on a GPU; session 17's first GPU
    timing). Positions without a target never reach the logits, so a non-finite output there cannot
    reach the loss.
    """
    length = obs.tokens.shape[1]
    text_out = prefix_out[:, -length:][:, :-1]
    b, n, d = text_out.shape
    m = (obs.token_loss_mask & obs.token_mask)[:, 1:].reshape(b * n)
    rows = jnp.repeat(jnp.arange(b), n)
    if CE_COMPACT:
        order = jnp.argsort(~m, stable=True)
        x, t, w, rows = (
            text_out.reshape(b * n, d)[order],
            obs.tokens[:, 1:].reshape(b * n)[order],
            m[order],
            rows[order],
        )
    else:
        x, t, w = text_out.reshape(b * n, d), obs.tokens[:, 1:].reshape(b * n), m
    w = w.astype(jnp.float32)

    def nll(x, t, w):  # [C, D] -> [C]: weighted negative log-likelihood of the targets
        # logsumexp - target logit, the target picked by a comparison with an iota rather than a
        # gather: the gather's gradient is a scatter (and a transposed copy of the logits' gradient),
        # ~20 % of the main job's CPU train step; the comparison's is elementwise.
        logits = model.llm.embedder.logits(jnp.where(w[:, None] > 0, x, 0))  # rows past the targets: 0
        hit = jax.lax.broadcasted_iota(t.dtype, logits.shape, logits.ndim - 1) == t[..., None]
        target = jnp.sum(jnp.where(hit, logits, 0.0), axis=-1)
        return (jax.nn.logsumexp(logits, axis=-1) - target) * w

    chunk_nll = jax.checkpoint(nll)

    def body(_, inputs):
        return None, chunk_nll(*inputs)

    chunk = min(CE_CHUNK * b, b * n)
    pad = (-(b * n)) % chunk
    if pad:
        x, t, w = jnp.pad(x, ((0, pad), (0, 0))), jnp.pad(t, (0, pad)), jnp.pad(w, (0, pad))
    k = (b * n + pad) // chunk
    xs = (x.reshape(k, chunk, d), t.reshape(k, chunk), w.reshape(k, chunk))

    def first(count):  # the scan over the first `count` chunks only, the rest 0
        def run(xs):
            if count == 0:
                return jnp.zeros((k, chunk), jnp.float32)
            _, per = jax.lax.scan(body, None, jax.tree.map(lambda a: a[:count], xs))
            return jnp.pad(per, ((0, k - count), (0, 0)))

        return run

    if CE_COMPACT:
        # Scan only the chunks that hold targets (they come first): a switch over their count, k + 1
        # branches (k = ceil(L / CE_CHUNK), 5 in the main job, 13 at π0.5's 200 tokens).
        held = (jnp.sum(w > 0) + chunk - 1) // chunk
        per = jax.lax.switch(held, [first(c) for c in range(k + 1)], xs)
    else:
        per = first(k)(xs)
    total = jax.ops.segment_sum(per.reshape(-1)[: b * n], rows, num_segments=b)
    return total / jnp.maximum(jax.ops.segment_sum(w[: b * n], rows, num_segments=b), 1.0)
