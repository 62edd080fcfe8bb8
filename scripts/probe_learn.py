"""Can the main job's model learn to look at the scene? A controlled test on a run's first frames.

    python scripts/probe_learn.py RUN_DIR [--task dishes_in_sink] [--tmax 2] [--steps 1500]
    python scripts/probe_learn.py RUN_DIR --zero-head     # the vision head as openpi initialises it
    python scripts/probe_learn.py RUN_DIR --model '{"patch_size": 4}'   # another model size

At the first control steps (t <= --tmax) the Panda is at its start in every scene, so its state tells
nothing: the chunk depends on where the items are, which only the images show. This trains a fresh
model of the run's preset (π0.5 head, post-training's loss weights and learning rate) on --examples
such frames of the task's robot data (drawn by the run's loader) for --steps steps, and every
--every steps prints its FAST CE and flow MSE on frames of held-out episodes (1 in 8, other scenes)
with their true images and with another frame's images. A model that uses the scene has a lower loss
with the true images. At the end it runs `scripts/probe_image.py`'s first-chunk test, flat (this
model never learnt subtasks): the end of its first chunk against the scripted expert's first target
(the item) on 32 training scenes. `probe_image.py` asks the same of a run's post-trained model.

`--zero-head` zero-initialises the SigLIP head (the projection into the decoder), as big_vision's
classifier head and openpi's init do; pi05 initialises it like every other dense layer (LeCun normal)
since session 12 because of this test.
"""

from __future__ import annotations

import dataclasses
import json
import time

import numpy as np


def main() -> None:
    from probe_image import frame_args

    ap = frame_args(__doc__, 4096)
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--every", type=int, default=500)
    ap.add_argument("--zero-head", action="store_true", help="zero-initialise the SigLIP head (old init)")
    ap.add_argument("--model", default="{}", help="JSON overrides of ModelSize")
    a = ap.parse_args()

    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import jax.random as jr
    from probe_image import early_frames, first_chunk, loss_terms_with

    from pi05.train import OptimConfig, TrainConfig, Trainer
    from pi05.train.losses import vla_loss
    from recipes import experiment, experiment_latency, experiment_train, zoo

    loaded = experiment_latency.load_run(a.run)
    p = loaded[0]
    batch, wheres = early_frames(a.run, loaded, a.task, a.tmax, a.examples, where=True)
    episodes = np.array([w.split("#")[0] for w in wheres])
    unique = np.unique(episodes)
    rng = np.random.default_rng(0)
    held = np.isin(episodes, rng.choice(unique, max(1, len(unique) // 8), replace=False))
    take = lambda idx: jax.tree.map(lambda x: x[idx], batch)
    train, test = take(np.flatnonzero(~held)), take(np.flatnonzero(held)[:256])
    n = len(train["actions"])
    print(
        f"{n} training frames; {len(test['actions'])} of {int(held.sum())} held out; {len(unique)} episodes"
    )

    size = dataclasses.replace(p.model, **json.loads(a.model))
    model = zoo.build(experiment_train.model_config(dataclasses.replace(p, model=size)), key=jr.key(p.seed))
    if a.zero_head:
        model = eqx.tree_at(lambda m: m.vision.head.kernel, model, jnp.zeros_like(model.vision.head.kernel))
    st = experiment._stage_for(experiment.variant("pi05"), "posttrain", p)
    optim = OptimConfig(peak_lr=p.lr, end_lr=p.lr / 10, warmup_steps=20, decay_steps=a.steps, ema_decay=None)
    loss = vla_loss(ce_weight=st.ce_weight, flow_weight=st.flow_weight)
    trainer = Trainer(model, loss, TrainConfig(optim=optim, seed=p.seed))
    state, t0 = trainer.init(), time.time()
    for k in range(1, a.steps + 1):
        state, metrics = trainer.step(state, take(rng.choice(n, p.batch_size, replace=False)))
        if k % a.every == 0 or k == a.steps:
            r = loss_terms_with(trainer.model(state), test)
            print(
                f"step {k:5d} ({time.time() - t0:.0f} s)  train CE {float(metrics['ce']):.3f} flow "
                f"{float(metrics['flow']):.4f} | held out, true / another scene's images: "
                f"CE {r['true'][0]:.3f} / {r['other'][0]:.3f}  flow {r['true'][1]:.4f} / {r['other'][1]:.4f}",
                flush=True,
            )
    # flat: the model learnt robot frames' prompts only, no decoded subtask
    first_chunk((p, trainer.model(state), loaded[2], loaded[3]), a.task, 32, mode="flat")


if __name__ == "__main__":
    main()
