"""`unstack_layers`: the per-layer inference layout gives the stacked model's outputs, and slices no weight.

The weight-copy checks read the program two ways: the jaxpr (backend-independent: no layer weight of the
unstacked model is sliced, or scanned over, anywhere) and the CPU backend's optimised HLO (`pi05.hlo_audit`),
where the stacked unrolled model shows the copies the GPU profile found (slices of stacked weights feeding
the GEMMs, and inside the decode loop once per token) and the unstacked one shows none.
"""

from __future__ import annotations

import dataclasses
import functools

import equinox as eqx
import jax
import jax.extend.core as jex_core
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

import pi05
from pi05 import hlo_audit
from pi05.gemma import FusedStreamBlock
from pi05.nn import FusedGeGLU
from pi05.siglip import FusedAttention
from pi05.vla import prefill
from recipes import zoo

from .helpers import observation

SUBTASK = 3


@functools.cache
def models():
    """pi05-dummy sizes (SigLIP at depth 2 so its stacking is visible), unrolled, non-zero everywhere."""
    base = zoo.config("pi05-dummy")
    cfg = dataclasses.replace(
        base,
        vision=dataclasses.replace(base.vision, depth=2, image_size=56),
        max_token_len=16,
        action_horizon=4,
        unroll=True,
    )
    model = zoo.build(cfg, key=jr.key(0))
    leaves, treedef = jax.tree.flatten(model)
    keys = jr.split(jr.key(1), len(leaves))
    leaves = [  # zero-initialised tensors (adaRMS modulations, head, biases) would hide a wrong layer
        0.2 * jr.normal(k, x.shape, x.dtype) if eqx.is_inexact_array(x) and not jnp.any(x) else x
        for x, k in zip(leaves, keys, strict=True)
    ]
    model = jax.tree.unflatten(treedef, leaves)
    return model, pi05.unstack_layers(model)


def _inputs(model):
    obs = observation(model, batch=2, n_valid=(12, 7))
    cfg = model.config
    noise = jr.normal(jr.key(3), (2, cfg.action_horizon, cfg.action_dim))
    return obs, noise


FNS = {
    "sample_actions": lambda m, o, n: pi05.sample_actions(m, o, noise=n, num_steps=3),
    "prefill": lambda m, o, n: (prefill(m, o)[1], prefill(m, o)[2].stacked()),
    "infer": lambda m, o, n: pi05.infer(m, o, max_subtask_tokens=SUBTASK, eos_id=-1, noise=n, num_steps=3),
}


@functools.cache
def compiled(name: str, which: str):
    stacked, unstacked = models()
    model = stacked if which == "stacked" else unstacked
    obs, noise = _inputs(model)
    return jax.jit(FNS[name]).lower(model, obs, noise).compile()


def hlo(name: str, which: str) -> str:
    text = compiled(name, which).as_text()
    assert text is not None
    return text


def test_layout():
    stacked, unstacked = models()
    assert not pi05.is_unstacked(stacked) and pi05.is_unstacked(unstacked)
    assert isinstance(unstacked.llm.blocks, tuple) and len(unstacked.llm.blocks) == stacked.llm.depth == 4
    assert isinstance(unstacked.vision.blocks, tuple) and unstacked.vision.depth == stacked.vision.depth == 2
    streams = [s for b in unstacked.llm.blocks for s in b.streams]
    assert all(isinstance(s, FusedStreamBlock) and isinstance(s.mlp, FusedGeGLU) for s in streams)
    assert all(isinstance(b.attn, FusedAttention) for b in unstacked.vision.blocks)
    assert pi05.unstack_layers(unstacked) is unstacked  # idempotent
    # Own buffers: no leaf of the unstacked model is a leaf of the stacked one.
    ids = {id(x) for x in jax.tree.leaves(stacked)}
    blocks = (unstacked.llm.blocks, unstacked.vision.blocks)
    assert not any(id(x) in ids for x in jax.tree.leaves(blocks))


def test_stack_roundtrip_exact():
    stacked, unstacked = models()
    back = pi05.stack_layers(unstacked)
    assert jax.tree.structure(back) == jax.tree.structure(stacked)
    for a, b in zip(jax.tree.leaves(back), jax.tree.leaves(stacked), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert pi05.stack_layers(stacked) is stacked


def test_unstack_inside_jit_raises():
    stacked, _ = models()
    with pytest.raises(ValueError, match="outside jit"):
        eqx.filter_jit(pi05.unstack_layers)(stacked)


@pytest.mark.parametrize("name", list(FNS))
def test_same_outputs(name):
    stacked, unstacked = models()
    obs, noise = _inputs(stacked)
    a = compiled(name, "stacked")(stacked, obs, noise)
    b = compiled(name, "unstacked")(unstacked, obs, noise)
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb) > 0
    for x, y in zip(la, lb, strict=True):
        if jnp.issubdtype(x.dtype, jnp.integer):  # decoded tokens, lengths
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
        else:
            # float32 roundoff only: the fused layout's GEMMs sum in another order (a wrong layer or a
            # misplaced head would differ at O(1)).
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-5)


def test_same_loss_and_rolled():
    """Training maths and the rolled (non-unrolled) config agree too."""
    stacked, unstacked = models()
    obs, noise = _inputs(stacked)
    acts = jr.normal(jr.key(5), noise.shape)
    t = jnp.asarray([0.3, 0.8])
    loss = eqx.filter_jit(lambda m: pi05.compute_loss(m, obs, acts, noise=noise, time=t))
    rolled = pi05.with_config(stacked, unroll=False)
    la, lb = loss(rolled), loss(unstacked)
    np.testing.assert_allclose(np.asarray(la), np.asarray(lb), rtol=1e-5, atol=1e-6)
    mods = stacked.llm.modulations([None, jnp.ones((2, stacked.config.expert.width))])[1]
    umods = unstacked.llm.modulations([None, jnp.ones((2, stacked.config.expert.width))])[1]
    for x, y in zip(jax.tree.leaves(mods), jax.tree.leaves(umods), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-6)


def _scan_xs(params: dict, ins: list) -> list:
    """The scanned-over inputs of a scan equation (after its consts and carry)."""
    if "ft_in" in params:  # jax >= 0.12: inputs grouped as a FlatTree (consts, carry, xs)
        return list(params["ft_in"].update(ins).unpack()[2])
    return ins[params["num_consts"] + params["num_carry"] :]


def _sliced_block_weights(model, fn) -> set[str]:
    """Paths of block weights that the jaxpr slices, indexes, gathers or scans over (anywhere inside)."""
    obs, noise = _inputs(model)
    closed = jax.make_jaxpr(fn)(model, obs, noise)
    paths = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path((model, obs, noise))[0]]
    weights = {v: p for v, p in zip(closed.jaxpr.invars, paths, strict=True) if ".blocks" in p}
    slicing = {"slice", "dynamic_slice", "gather", "squeeze", "index_in_dim"}
    found: set[str] = set()

    def sub_inputs(eqn, ins):
        """(sub-jaxpr, the names of its inputs) for every jaxpr inside `eqn`."""
        p = eqn.params
        if eqn.primitive.name == "while":
            nc, nb = p["cond_nconsts"], p["body_nconsts"]
            yield p["cond_jaxpr"].jaxpr, ins[:nc] + ins[nc + nb :]
            yield p["body_jaxpr"].jaxpr, ins[nc:]
        elif eqn.primitive.name == "cond":
            for br in p["branches"]:
                yield br.jaxpr, ins[1:]
        else:
            for sub in jex_core.jaxprs_in_params(p):
                sub = getattr(sub, "jaxpr", sub)
                yield sub, ins if len(sub.invars) == len(ins) else [None] * len(sub.invars)

    def walk(jaxpr, names: dict):
        for eqn in jaxpr.eqns:
            ins = [None if isinstance(v, jex_core.Literal) else names.get(v) for v in eqn.invars]
            if eqn.primitive.name in slicing:
                found.update(n for n in ins if n)
            if eqn.primitive.name == "scan":  # xs (after consts and carry) are sliced per iteration
                found.update(n for n in _scan_xs(eqn.params, ins) if n)
            for sub, sub_ins in sub_inputs(eqn, ins):
                walk(sub, {v: n for v, n in zip(sub.invars, sub_ins, strict=True) if n})

    walk(closed.jaxpr, weights)
    return found


@pytest.mark.parametrize("name", ["sample_actions", "infer"])
def test_jaxpr_slices_no_weight(name):
    stacked, unstacked = models()
    assert _sliced_block_weights(stacked, FNS[name])  # the old path: stacked weights scanned over
    assert _sliced_block_weights(unstacked, FNS[name]) == set()


def _slice_copies(name: str, which: str) -> list[hlo_audit.WeightCopy]:
    return [c for c in hlo_audit.weight_copies(hlo(name, which)) if c.kind == "slice"]


@pytest.mark.parametrize("name", list(FNS))
def test_hlo_copies_no_weight_slice(name):
    old = _slice_copies(name, "stacked")
    # The CPU backend materialises the slices of the stacked weights that feed its GEMMs (as the GPU does).
    assert sum(c.bytes for c in old) > 0
    assert {"gating", "linear"} <= {c.weight.split(".")[-1] for c in old}
    assert _slice_copies(name, "unstacked") == []


def test_hlo_decode_loop_copies_weights_per_token_only_when_stacked():
    old = [c for c in _slice_copies("infer", "stacked") if c.in_loop]
    assert old and all("streams[0]" in c.weight for c in old)  # the backbone's weights, every token
    new = hlo_audit.weight_copies(hlo("infer", "unstacked"))
    assert [c for c in new if c.in_loop and c.kind == "slice"] == []


def test_audit_parses_and_attributes():
    text = hlo("prefill", "stacked")
    comps, entry = hlo_audit.parse(text)
    assert comps.get(entry)
    copies = hlo_audit.weight_copies(text)
    assert copies and all(c.weight.startswith("m.") for c in copies)
    assert hlo_audit.shape_bytes("bf16[2,3]{1,0}") == 12 and hlo_audit.shape_bytes("(f32[2])") == 0
    with pytest.raises(ValueError, match="ENTRY"):
        hlo_audit.parse("no hlo here")


@pytest.mark.parametrize("name", ["sample_actions", "infer"])
def test_hlo_fused_layout_copies_no_vision_weight(name):
    """The fused SigLIP's output projection is a 2-D GEMM on its `(n·h, w)` weight: no per-call
    transpose of it (a 3-D einsum on the reshaped weight made XLA copy every layer's O on each call)."""
    copies = hlo_audit.weight_copies(hlo(name, "unstacked"))
    assert [c.weight for c in copies if c.weight.startswith("m.vision.blocks")] == []


def test_unstacked_cache_is_per_layer():
    """An unstacked model's prefill returns one buffer per layer (no stack of the whole cache after the
    prefix, no slice of it per layer and per decoded token), with the stacked model's values."""
    stacked, unstacked = models()
    obs, _ = _inputs(stacked)
    a, b = prefill(stacked, obs)[2], prefill(unstacked, obs)[2]
    assert not a.per_layer and b.per_layer and len(b.k) == stacked.llm.depth
    assert b.capacity == a.capacity
    np.testing.assert_allclose(np.asarray(b.stacked().k), np.asarray(a.k), rtol=1e-5, atol=1e-5)
    padded = b.with_capacity(a.capacity + 3)
    assert padded.per_layer and padded.capacity == a.capacity + 3 and int(padded.end) == a.capacity
