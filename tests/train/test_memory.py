"""Train-step memory: LoRA merges per layer (no stacked merged weight, no base cotangent), same maths.

A small π0.5 (dummy sizes, a wide MLP so the stacked weights dominate) is enough: the tests compare the
lazy LoRA path with the merge-everything-up-front path that it replaced.
"""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

from pi05.train import LoRARule, TrainConfig, Trainer, add_lora, lazy, losses, materialize
from recipes import zoo

RULES = (
    LoRARule(pattern=r"llm\.blocks\.streams\.0\.(q|kv|o|mlp\.gating|mlp\.linear)$", rank=4, alpha=4.0),
    LoRARule(pattern=r"llm\.blocks\.streams\.1\.(q|kv|o|mlp\.gating|mlp\.linear)$", rank=2, alpha=4.0),
)


def small_config():
    cfg = zoo.config("pi05-dummy")
    rep = dataclasses.replace
    return rep(
        cfg,
        vision=rep(cfg.vision, image_size=28),
        backbone=rep(cfg.backbone, mlp_dim=1024, depth=2),
        expert=rep(cfg.expert, mlp_dim=512, depth=2),
        max_token_len=16,
        action_horizon=4,
        remat="full",
    )


def batch(cfg, b=2):
    rng = np.random.default_rng(0)
    s, n = cfg.vision.image_size, cfg.max_token_len
    target = np.arange(n)[None, :] >= n - 4
    target = np.broadcast_to(target, (b, n))
    data = {
        "images": {c: rng.uniform(-1, 1, (b, s, s, 3)).astype(np.float32) for c in cfg.cameras},
        "image_masks": {c: np.ones((b,), bool) for c in cfg.cameras},
        "state": rng.normal(size=(b, cfg.state_dim)).astype(np.float32),
        "tokens": rng.integers(1, cfg.vocab_size, (b, n)).astype(np.int32),
        "token_mask": np.ones((b, n), bool),
        "token_ar_mask": target,
        "token_loss_mask": target,
        "token_expert_mask": ~target,
        "actions": rng.normal(size=(b, cfg.action_horizon, cfg.action_dim)).astype(np.float32),
        "flow_mask": np.ones((b,), bool),
    }
    return jax.tree.map(jnp.asarray, data)


def build(cfg):
    """The model with its zero-initialised matrices (adaRMS modulations: gates 0, so no gradient reaches
    the expert's blocks) made random."""
    model = zoo.build(cfg, key=jr.key(0))
    leaves, treedef = jax.tree.flatten(model)
    keys = jr.split(jr.key(7), len(leaves))
    leaves = [
        0.05 * jr.normal(k, x.shape) if eqx.is_inexact_array(x) and x.ndim >= 2 and not jnp.any(x) else x
        for k, x in zip(keys, leaves, strict=True)
    ]
    return jax.tree.unflatten(treedef, leaves)


def wrapped_model(cfg):
    wrapped = add_lora(build(cfg), RULES, key=jr.key(1))
    # Non-zero b, so the adapters change the output (b starts at zero).
    b = tuple(0.05 * jr.normal(jr.key(2 + i), x.shape) for i, x in enumerate(wrapped.b))
    return eqx.tree_at(lambda w: w.b, wrapped, b)


LOSS = losses.vla_loss(ce_weight=1.0, flow_weight=10.0)


def factor_loss(merge, wrapped, data):
    def f(ab):
        model = merge(eqx.tree_at(lambda w: (w.a, w.b), wrapped, ab))
        return LOSS(model, data, jr.key(3))[0]

    return f


def test_lazy_lora_matches_the_merged_model_loss_and_factor_gradients():
    cfg = small_config()
    wrapped, data = wrapped_model(cfg), batch(cfg)
    ab = (wrapped.a, wrapped.b)
    ref, gref = jax.jit(jax.value_and_grad(factor_loss(materialize, wrapped, data)))(ab)
    got, g = jax.jit(jax.value_and_grad(factor_loss(lazy, wrapped, data)))(ab)
    assert np.isfinite(float(ref)) and float(ref) > 0
    np.testing.assert_allclose(float(got), float(ref), rtol=1e-5)
    for x, y in zip(jax.tree.leaves(g), jax.tree.leaves(gref), strict=True):
        assert float(jnp.max(jnp.abs(y))) > 0  # every factor gets a gradient
        np.testing.assert_allclose(x, y, rtol=2e-4, atol=1e-6)


def _temp_bytes(merge, wrapped, data):
    ab = jax.eval_shape(lambda: (wrapped.a, wrapped.b))
    step = jax.jit(jax.grad(factor_loss(merge, wrapped, data)))
    return step.lower(ab).compile().memory_analysis().temp_size_in_bytes


@pytest.mark.slow
def test_lazy_lora_needs_less_temporary_memory_than_merging_up_front():
    cfg = dataclasses.replace(small_config(), dtype="bfloat16")
    wrapped = wrapped_model(cfg)
    bf16 = jax.tree.map(lambda x: x.astype(jnp.bfloat16) if eqx.is_inexact_array(x) else x, wrapped.base)
    wrapped = eqx.tree_at(lambda w: w.base, wrapped, bf16)  # a frozen bf16 base, float32 factors
    data = batch(cfg)
    merged, lazy_ = _temp_bytes(materialize, wrapped, data), _temp_bytes(lazy, wrapped, data)
    # Up front: every stacked weight merged (and its cotangent) for all layers at once.
    stacked = sum(
        x.size * x.dtype.itemsize for x in jax.tree.leaves(wrapped.base.llm.blocks) if eqx.is_array(x)
    )
    assert merged - lazy_ > 0.5 * stacked, (merged, lazy_, stacked)


@pytest.mark.slow
def test_trainer_lora_step_computes_no_stacked_base_sized_value():
    """No value of a stacked LoRA weight's shape is produced outside the layer scan (the merged weight
    or the base's cotangent), and the frozen base comes back unchanged."""
    cfg = small_config()
    model = jax.tree.map(lambda x: x.astype(jnp.bfloat16) if eqx.is_inexact_array(x) else x, build(cfg))
    tcfg = TrainConfig(compute_dtype="bfloat16", lora=RULES, train_only=(r"^(a|b)\.\d+$",))
    trainer = Trainer(model, LOSS, tcfg)
    state = trainer.init()
    data = batch(cfg)
    gating = np.asarray(state.params.base.llm.blocks.streams[0].mlp.gating)  # before donation
    jaxpr = jax.make_jaxpr(trainer._step_fn)(state, data)
    new, m = trainer.step(state, data)
    shapes = [v.aval.shape for e in jaxpr.jaxpr.eqns for v in e.outvars if hasattr(v.aval, "shape")]
    assert gating.shape not in shapes
    assert np.isfinite(float(m["loss"]))
    np.testing.assert_array_equal(new.params.base.llm.blocks.streams[0].mlp.gating, gating)


def test_bf16_adam_moments_halve_the_optimizer_state_and_follow_float32():
    from pi05.train import OptimConfig
    from tests.train.tiny import Loader, Tiny, loss_fn

    def run(**dtypes):
        opt = OptimConfig(peak_lr=3e-2, warmup_steps=2, decay_steps=60, ema_decay=None, **dtypes)
        trainer = Trainer(Tiny(jr.key(0)), loss_fn, TrainConfig(optim=opt))
        state, out = trainer.init(), []
        for s in range(15):
            state, m = trainer.step(state, Loader().batch(s))
            out.append(float(m["loss"]))
        size = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(state.opt_state))
        return state, np.array(out), size

    ref_state, ref, ref_size = run()
    state, got, size = run(mu_dtype="bfloat16", nu_dtype="bfloat16")
    nus = [x for x in jax.tree.leaves(state.opt_state) if x.ndim and x.dtype == jnp.bfloat16]
    assert len(nus) == 2 * len(jax.tree.leaves(ref_state.params))  # every mu and nu in bf16
    assert size < 0.55 * ref_size
    np.testing.assert_allclose(got, ref, rtol=2e-2)
    assert got[-1] < 0.5 * got[0]


def test_moment_dtype_is_checked():
    from pi05.train import OptimConfig

    with pytest.raises(ValueError, match=r"OptimConfig\.nu_dtype"):
        OptimConfig(nu_dtype="int8")


def _loss_of_params(remat: str):
    cfg = dataclasses.replace(small_config(), remat=remat)
    model, data = build(cfg), batch(cfg)
    params, static = eqx.partition(model, eqx.is_array)
    return (lambda p: LOSS(eqx.combine(p, static), data, jr.key(3))[0]), params


def test_remat_mlp_replays_fewer_matmuls():
    """The "mlp" policy (the GeGLU's gate and up saved, `checkpoint_name`) leaves fewer matmuls in the
    backward pass than "full" (which replays every layer) and more than "none". Traced only: remat
    never changes the maths (the gradients are JAX's to keep), only what is recomputed."""
    dots = {}
    for remat in ("none", "full", "mlp"):
        f, params = _loss_of_params(remat)
        dots[remat] = str(jax.make_jaxpr(jax.grad(f))(params)).count("dot_general")
    assert dots["none"] < dots["mlp"] < dots["full"], dots
