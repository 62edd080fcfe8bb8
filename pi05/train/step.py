"""The train state and the one jitted, sharded train step.

``Trainer(model, loss_fn, config, mesh)`` splits the model into arrays (the state) and the static
rest (closed over), decides which arrays train (freeze rules, LoRA), and compiles one step::

    state, metrics = trainer.step(state, batch)

``loss_fn(model, batch, key) -> (loss, metrics)`` is any scalar loss; the π0.5 one is
``pi05.train.losses.vla_loss``. The step key is ``fold_in(seed key, step)``, so a resumed run draws
the same noise and times as an uninterrupted one. Master weights stay float32; with
``compute_dtype="bfloat16"`` the loss sees a bfloat16 copy (the cast is inside the differentiated
function, so gradients come back in float32). The state buffers are donated.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import optax
from jax.sharding import Mesh

from pi05.train import filters, lora, optim, sharding

PyTree = Any
LossFn = Callable[[PyTree, PyTree, jax.Array], tuple[jax.Array, dict[str, jax.Array]]]


@dataclasses.dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """What the train step needs; the stage recipe holds one of these."""

    optim: optim.OptimConfig = dataclasses.field(default_factory=optim.OptimConfig)
    seed: int = 0
    compute_dtype: str | None = None
    freeze: tuple[str, ...] = ()
    train_only: tuple[str, ...] | None = None
    lora: tuple[lora.LoRARule, ...] = ()
    fsdp: int = 1
    fsdp_min_size: int = 2**12
    # Differentiate with respect to the compute-dtype copy: gradients come back in that dtype (half the
    # memory of float32 gradients); the update still applies to the float32 master weights.
    grads_in_compute_dtype: bool = False
    # Gradient accumulation: the batch is split into this many equal strided microbatches (every k-th
    # row, `strided_microbatches`: a local split under data parallelism), run one after
    # another (`lax.scan`), their gradients summed, then one optimizer update. Activations live for one
    # microbatch only, so a step can go without remat (which replays the forward pass) and still fit.
    # The loss is the mean of the microbatches' losses (a masked mean, such as the flow term over the
    # examples with actions, is taken per microbatch); gradients are summed in their own dtype (bf16
    # with `grads_in_compute_dtype`).
    microbatches: int = 1

    def __post_init__(self):
        if not (isinstance(self.microbatches, int) and self.microbatches >= 1):
            raise ValueError(f"TrainConfig.microbatches: expected an integer >= 1, got {self.microbatches!r}")
        if self.compute_dtype not in (None, "float32", "bfloat16", "float16"):
            raise ValueError(
                f"TrainConfig.compute_dtype: expected None, 'float32', 'bfloat16' or 'float16', "
                f"got {self.compute_dtype!r}"
            )


class TrainState(eqx.Module):
    step: jax.Array
    rng: jax.Array
    params: PyTree
    opt_state: PyTree
    ema: PyTree


def cast_floating(tree: PyTree, dtype: Any) -> PyTree:
    return jax.tree.map(lambda x: x.astype(dtype) if eqx.is_inexact_array(x) else x, tree)


def _standard_promotion(f, *args):
    with jax.numpy_dtype_promotion("standard"):
        return f(*args)


def strided_microbatches(batch: PyTree, k: int) -> PyTree:
    """``[n, ...]`` leaves as ``[k, n / k, ...]``, microbatch ``i`` holding rows ``i, i + k, i + 2k, ...``.

    Strided, not contiguous: under data parallelism each device holds a contiguous block of the batch's
    rows, and every strided microbatch takes ``n / (k · devices)`` rows from each block, so the split is
    a local reshape on every device (a contiguous split would put microbatch 0 on the first devices
    only and move rows between them). The rows' order inside a step does not change the step.
    """
    return jax.tree.map(lambda a: jnp.swapaxes(a.reshape(a.shape[0] // k, k, *a.shape[1:]), 0, 1), batch)


class Trainer:
    """Holds the static half of the model, the trainable mask and the compiled step."""

    def __init__(self, model: PyTree, loss_fn: LossFn, config: TrainConfig, mesh: Mesh | None = None):
        self.config = config
        self.mesh = sharding.make_mesh(config.fsdp) if mesh is None else mesh
        key = jr.key(config.seed)
        if config.lora:
            model = lora.add_lora(model, config.lora, key=jr.fold_in(key, 1))
        params, self.static = eqx.partition(model, eqx.is_array)
        filters.check_patterns_match(params, "freeze", config.freeze)
        freeze = config.freeze + (model.frozen_patterns() if isinstance(model, lora.LoRA) else ())
        self.mask = filters.trainable_mask(params, freeze=freeze, train_only=config.train_only)
        if filters.count_params(params, self.mask) == 0:
            raise ValueError("TrainConfig.freeze/train_only: no parameter is left trainable")
        self._params = params
        self.loss_fn = loss_fn
        self.tx = optim.optimizer(config.optim)
        self.schedule = optim.schedule(config.optim)
        self._step = None

    # -- state ---------------------------------------------------------------------------------
    def _init(self, params: PyTree) -> TrainState:
        trainable = eqx.filter(params, self.mask)
        ema = trainable if self.config.optim.ema_decay is not None else None
        return TrainState(
            step=jnp.zeros((), jnp.int32),
            rng=jr.key_data(jr.key(self.config.seed)),
            params=params,
            opt_state=_standard_promotion(self.tx.init, trainable),
            ema=ema,
        )

    def abstract_state(self) -> TrainState:
        """Shapes, dtypes and shardings of the state (the restore target for checkpoints)."""
        shapes = jax.eval_shape(self._init, self._params)
        shard = self.state_shardings(shapes)
        return jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), shapes, shard)

    def state_shardings(self, state: PyTree) -> PyTree:
        return sharding.tree_shardings(state, self.mesh, self.config.fsdp_min_size)

    def init(self, *, donate: bool = False) -> TrainState:
        shard = self.state_shardings(jax.eval_shape(self._init, self._params))
        params = jax.device_put(self._params, shard.params)
        if donate:
            # The state's params reuse the model's buffers instead of doubling the memory; the model
            # passed to the Trainer is unusable afterwards.
            self._params = jax.eval_shape(lambda p: p, self._params)
            return jax.jit(self._init, out_shardings=shard, donate_argnums=0)(params)
        return jax.jit(self._init, out_shardings=shard)(params)

    def model(self, state: TrainState, *, use_ema: bool = False) -> PyTree:
        """The model (LoRA merged) from a state; ``use_ema`` takes the EMA of the trainable arrays."""
        params = state.params
        if use_ema:
            if state.ema is None:
                raise ValueError("model(use_ema=True): this run has OptimConfig.ema_decay=None")
            params = eqx.combine(state.ema, eqx.filter(params, self.mask, inverse=True))
        return lora.materialize(eqx.combine(params, self.static))

    # -- step ----------------------------------------------------------------------------------
    def _step_fn(self, state: TrainState, batch: PyTree) -> tuple[TrainState, dict[str, jax.Array]]:
        key = jr.fold_in(jr.wrap_key_data(state.rng), state.step)
        diff, nondiff = eqx.partition(state.params, self.mask)
        dtype = self.config.compute_dtype

        low = dtype is not None and self.config.grads_in_compute_dtype

        def f(diff, batch, key):
            # LoRA weights merge where the model reads them (per layer, inside the scan), not up front.
            model = lora.lazy(eqx.combine(diff, nondiff, self.static))
            if dtype is not None:
                model = cast_floating(model, jnp.dtype(dtype))
            loss, metrics = self.loss_fn(model, batch, key)
            return loss.astype(jnp.float32), metrics

        x = cast_floating(diff, jnp.dtype(dtype)) if low else diff
        (loss, aux), grads = self._value_and_grad(f, x, batch, key)
        # optax's internals (bias correction, schedules) mix Python floats with int32 counters, which
        # the strict dtype-promotion mode of the tests rejects; the promotion there is benign.
        with jax.numpy_dtype_promotion("standard"):
            updates, opt_state = self.tx.update(grads, state.opt_state, diff)
            lr = jnp.asarray(self.schedule(state.step), jnp.float32)
        diff = optax.apply_updates(diff, updates)
        ema = state.ema
        if ema is not None:
            d = self.config.optim.ema_decay
            ema = jax.tree.map(lambda e, p: d * e + (1.0 - d) * p, ema, diff)
        new = TrainState(
            step=state.step + 1,
            rng=state.rng,
            params=eqx.combine(diff, nondiff),
            opt_state=opt_state,
            ema=ema,
        )
        metrics = {
            "loss": loss,
            "grad_norm": optax.tree.norm(grads),
            "param_norm": optax.tree.norm(diff),
            "lr": lr,
            **{k: jnp.mean(v) for k, v in aux.items()},
        }
        return new, metrics

    def _value_and_grad(self, f, x: PyTree, batch: PyTree, key: jax.Array):
        """``(loss, aux), grads`` of ``f(x, batch, key)``, over `TrainConfig.microbatches` in turn."""
        k = self.config.microbatches
        vg = jax.value_and_grad(f, has_aux=True)
        if k == 1:
            return vg(x, batch, key)
        n = int(jax.tree.leaves(batch)[0].shape[0])
        if n % k:
            raise ValueError(
                f"TrainConfig.microbatches: the batch of {n} does not split into {k} equal parts"
            )
        micro = strided_microbatches(batch, k)

        def body(acc, xs):
            i, mb = xs
            (loss, aux), g = vg(x, mb, jr.fold_in(key, i))
            return jax.tree.map(jnp.add, acc, g), (loss, aux)

        zeros = jax.tree.map(jnp.zeros_like, x)
        grads, (losses, aux) = jax.lax.scan(body, zeros, (jnp.arange(k), micro))
        grads = jax.tree.map(lambda g: g / k, grads)
        return (jnp.mean(losses), jax.tree.map(lambda a: jnp.mean(a, axis=0), aux)), grads

    def step(self, state: TrainState, batch: PyTree) -> tuple[TrainState, dict[str, jax.Array]]:
        """One optimizer step on a numpy (process-local) or already-placed batch."""
        if self._step is None:
            shard = self.state_shardings(state)
            self._step = jax.jit(
                self._step_fn,
                in_shardings=(shard, sharding.batch_sharding(self.mesh)),
                out_shardings=(shard, sharding.replicated(self.mesh)),
                donate_argnums=(0,),
            )
        leaves = jax.tree.leaves(batch)
        if leaves and not isinstance(leaves[0], jax.Array):
            sharding.check_batch_size(int(leaves[0].shape[0]), self.mesh)
            batch = sharding.put_batch(batch, self.mesh)
        return self._step(state, batch)
