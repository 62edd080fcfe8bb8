"""Train step: loss falls, freeze / LoRA / EMA / bf16 compute / schedule do what they say."""

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

from pi05.train import LoRARule, OptimConfig, TrainConfig, Trainer, add_lora, materialize, schedule
from pi05.train.filters import trainable_mask
from tests.train.tiny import Loader, Tiny, loss_fn

OPT = OptimConfig(peak_lr=3e-2, warmup_steps=2, decay_steps=60, ema_decay=0.9)


def run(config, steps=30, model=None):
    trainer = Trainer(Tiny(jr.key(0)) if model is None else model, loss_fn, config)
    state, loader, losses = trainer.init(), Loader(), []
    for s in range(steps):
        state, m = trainer.step(state, loader.batch(s))
        losses.append(float(m["loss"]))
    return trainer, state, losses


def test_loss_falls_and_metrics_are_finite():
    _, _, losses = run(TrainConfig(optim=OPT))
    assert np.all(np.isfinite(losses))
    assert np.mean(losses[-5:]) < 0.5 * np.mean(losses[:3]), losses


def test_schedule_warmup_then_cosine():
    cfg = OptimConfig(peak_lr=1.0, end_lr=0.1, warmup_steps=10, decay_steps=110)
    lr = schedule(cfg)
    assert float(lr(0)) == pytest.approx(1 / 11)
    assert float(lr(10)) == pytest.approx(1.0)
    assert float(lr(60)) == pytest.approx(0.1 + 0.9 * 0.5, rel=1e-5)  # half-way through the cosine
    assert float(lr(110)) == pytest.approx(0.1)


def test_freeze_keeps_matched_arrays_fixed():
    _, state, _ = run(TrainConfig(optim=OPT, freeze=(r"^w1$", "scale")), steps=5)
    init = Tiny(jr.key(0))
    np.testing.assert_array_equal(state.params.w1, init.w1)
    np.testing.assert_array_equal(state.params.scale, init.scale)
    assert not np.allclose(state.params.w2, init.w2)
    assert state.ema.w1 is None and state.ema.w2 is not None


def test_misspelt_freeze_pattern_raises():
    with pytest.raises(ValueError, match="freeze: pattern 'nope' matches no parameter"):
        Trainer(Tiny(jr.key(0)), loss_fn, TrainConfig(optim=OPT, freeze=("nope",)))


def test_train_only_and_int_leaves_never_train():
    tree = {"a": jnp.ones(3), "b": jnp.ones(2), "idx": jnp.arange(3)}
    m = trainable_mask(tree, train_only=("a", "idx"))
    assert m == {"a": True, "b": False, "idx": False}


def test_ema_is_exponential_average_of_params():
    cfg = TrainConfig(optim=OptimConfig(peak_lr=1e-2, warmup_steps=0, decay_steps=10, ema_decay=0.5))
    trainer = Trainer(Tiny(jr.key(0)), loss_fn, cfg)
    s0 = trainer.init()
    w0 = np.asarray(s0.params.w2)
    s1, _ = trainer.step(s0, Loader().batch(0))
    w1 = np.asarray(s1.params.w2)
    np.testing.assert_allclose(s1.ema.w2, 0.5 * w0 + 0.5 * w1, rtol=1e-6)
    ema_model = trainer.model(s1, use_ema=True)
    np.testing.assert_allclose(ema_model.w2, s1.ema.w2)


def test_lora_starts_at_base_and_trains_only_factors():
    base = Tiny(jr.key(0))
    wrapped = add_lora(base, [LoRARule(pattern="w1", rank=2, alpha=4.0)], key=jr.key(1))
    np.testing.assert_array_equal(materialize(wrapped).w1, base.w1)
    assert wrapped.a[0].shape == (8, 2) and wrapped.b[0].shape == (2, 64)
    cfg = TrainConfig(optim=OPT, lora=(LoRARule(pattern="w1", rank=2, alpha=4.0),))
    trainer, state, losses = run(cfg, steps=10, model=base)
    np.testing.assert_array_equal(state.params.base.w1, base.w1)  # base weight frozen
    merged = trainer.model(state)
    delta = np.asarray(merged.w1 - base.w1)
    assert np.abs(delta).max() > 1e-4 and np.linalg.matrix_rank(delta, tol=1e-6) <= 2
    expect = 2.0 * np.asarray(state.params.a[0]) @ np.asarray(state.params.b[0])
    np.testing.assert_allclose(delta, expect, rtol=1e-4, atol=1e-6)
    assert losses[-1] < losses[0]


def test_lora_on_stacked_weights_uses_leading_axes_as_batch():
    tree = {"layers": {"w": jnp.ones((3, 5, 7))}}
    wrapped = add_lora(tree, [LoRARule(pattern="layers", rank=2, alpha=2.0)], key=jr.key(0))
    assert wrapped.a[0].shape == (3, 5, 2) and wrapped.b[0].shape == (3, 2, 7)
    wrapped = eqx.tree_at(lambda t: t.b, wrapped, (jnp.ones((3, 2, 7)),))
    delta = materialize(wrapped)["layers"]["w"] - 1.0
    np.testing.assert_allclose(delta[1], wrapped.a[0][1] @ jnp.ones((2, 7)), rtol=1e-6)


def test_bf16_compute_keeps_float32_master_weights():
    _, state, losses = run(TrainConfig(optim=OPT, compute_dtype="bfloat16"), steps=20)
    assert state.params.w1.dtype == jnp.float32
    assert jax.tree.leaves(state.opt_state)[1].dtype == jnp.float32
    _, _, ref = run(TrainConfig(optim=OPT), steps=20)
    assert losses[0] == pytest.approx(ref[0], rel=2e-2)  # same maths at lower precision
    assert losses[0] != ref[0]  # ... and it really ran in bfloat16
    assert np.mean(losses[-3:]) < 0.6 * np.mean(losses[:3])


def test_weight_decay_only_on_matrices():
    cfg = OptimConfig(peak_lr=1e-1, warmup_steps=0, decay_steps=10, weight_decay=0.5, ema_decay=None)

    def zero_loss(model, batch, key):
        return 0.0 * jnp.sum(model(batch["x"])), {}

    trainer = Trainer(Tiny(jr.key(0)), zero_loss, TrainConfig(optim=cfg))
    s0 = trainer.init()
    w0, sc0 = np.asarray(s0.params.w1), np.asarray(s0.params.scale)
    s1, _ = trainer.step(s0, Loader().batch(0))
    np.testing.assert_allclose(s1.params.w1, w0 * (1 - 0.1 * 0.5), rtol=1e-6)
    np.testing.assert_array_equal(s1.params.scale, sc0)


def _noise_free_loss(model, batch, key):
    err = jnp.mean((model(batch["x"]).astype(jnp.float32) - batch["y"]) ** 2, axis=-1)
    return jnp.mean(err), {"mse": err}


def test_microbatches_give_the_full_batch_step():
    """Gradient accumulation over 4 microbatches = one step on the whole batch (a plain mean loss)."""
    out = []
    for k in (1, 4):
        trainer = Trainer(Tiny(jr.key(0)), _noise_free_loss, TrainConfig(optim=OPT, microbatches=k))
        state, loader, losses = trainer.init(), Loader(), []
        for s in range(3):
            state, m = trainer.step(state, loader.batch(s))
            losses.append(float(m["loss"]))
        out.append((trainer.model(state), losses))
    (a, la), (b, lb) = out
    np.testing.assert_allclose(la, lb, rtol=1e-5)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-4, atol=1e-6)
    # and the update is not a no-op: the weights moved
    assert not np.allclose(np.asarray(a.w1), np.asarray(Tiny(jr.key(0)).w1))


def test_microbatches_are_strided():
    """Microbatch i holds rows i, i + k, ...: each data-parallel device's block feeds every microbatch."""
    from pi05.train.step import strided_microbatches

    batch = {"a": np.arange(12).reshape(12, 1), "b": np.arange(24).reshape(12, 2)}
    micro = strided_microbatches(batch, 3)
    assert micro["a"].shape == (3, 4, 1) and micro["b"].shape == (3, 4, 2)
    for i in range(3):
        np.testing.assert_array_equal(micro["a"][i, :, 0], np.arange(i, 12, 3))
        np.testing.assert_array_equal(micro["b"][i], batch["b"][i::3])


def test_microbatches_must_split_the_batch():
    with pytest.raises(ValueError, match="microbatches"):
        TrainConfig(optim=OPT, microbatches=0)
    trainer = Trainer(Tiny(jr.key(0)), _noise_free_loss, TrainConfig(optim=OPT, microbatches=3))
    batch = Loader().batch(0)
    assert jax.tree.leaves(batch)[0].shape[0] % 3, "the test needs a batch that 3 does not divide"
    with pytest.raises(ValueError, match="does not split into 3"):
        trainer.step(trainer.init(), batch)
