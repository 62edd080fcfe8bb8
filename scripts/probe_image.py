"""Does a trained main-job π0.5 look at the scene? Two tests on its own training frames.

    python scripts/probe_image.py RUN_DIR [--task dishes_in_sink] [--tmax 2] [--examples 128]

1. Loss: the post-trained model's FAST cross-entropy and flow MSE on early frames (t <= --tmax, the
   arm still at its start) of the task's robot demos, drawn through the training loader, with the true
   images, with every example's images taken from another example (another scene, same step of the
   task), and with grey images. A model that uses the scene has a higher loss with another scene's
   images; one whose loss does not move has learnt the task's average motion, not where the items are.
2. First chunk: on the first frames of the first demos (the scenes it trained on), the end of the
   predicted chunk (grasp-site target, xy) against the scripted expert's first target, next to the
   error of always predicting the expert's mean target. `--mode hierarchical` (default) decodes a
   subtask first, as the evaluation does; `--mode flat` conditions on the task prompt alone.

Both use the run's own data, stats and tokenizers (CPU is fine: ~1 min).
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

import numpy as np


def early_frames(run: Path, loaded, task: str, tmax: int, n: int, *, where: bool = False):
    """``n`` frames with t <= ``tmax`` of the task's robot sources, drawn by the run's post-training
    loader, as one transformed batch of numpy arrays (and each frame's ``episode#t=`` if ``where``)."""
    from pi05 import fast as fast_mod
    from pi05.data.mixture import META_KEYS, collate
    from recipes import experiment, experiment_train

    p, model, _, stats = loaded
    meta = json.loads((run / "data" / "meta.json").read_text())
    fast = fast_mod.load(run / "tokenizers" / "fast")
    st = experiment._stage_for(experiment.variant("pi05"), "posttrain", p)
    cfg = model.config
    loader = experiment_train.stage_loader(p, st, cfg, run / "data", meta, stats, fast)
    mix = loader.mixture
    robot = {s.name for s in mix.sources if task in s.name and s.name.split("-")[0] in ("ME", "CE", "MM")}
    exs, wheres, step = [], [], 0
    while len(exs) < n and step < 200_000:
        for i, s in enumerate(mix.draw(step)):
            if mix.sources[int(s)].name not in robot or len(exs) >= n:
                continue
            ex = mix.example(step, i, int(s))
            w = ex.pop("where")
            if int(re.search(r"#t=(\d+)", w).group(1)) <= tmax:
                exs.append({k: v for k, v in ex.items() if k not in ("source", "kind")})
                wheres.append(w.rsplit(" ", 1)[-1])
        step += 1
    if not exs:
        raise SystemExit(f"no frames with t <= {tmax} from {sorted(robot)}")
    parts = []
    for j in range(0, len(exs), 256):  # the transform in pieces: one collated batch of n is slow
        b = loader.batch_transform(collate(exs[j : j + 256], ["probe"] * len(exs[j : j + 256])), 0)
        parts.append({k: v for k, v in b.items() if k not in META_KEYS})
    import jax

    b = jax.tree.map(lambda *xs: np.concatenate(xs), *parts)
    print(f"{task}: {len(exs)} frames with t <= {tmax} (sources {sorted(robot)})")
    return (b, wheres) if where else b


def loss_terms_with(model, b):
    """FAST CE and flow MSE (means) with the batch's true images, another example's and grey ones."""
    import jax
    import jax.numpy as jnp

    import pi05
    from pi05.train.losses import to_observation

    b = jax.tree.map(jnp.asarray, b)
    noise = jax.random.normal(jax.random.key(0), b["actions"].shape)
    time = jnp.full((b["actions"].shape[0],), 0.5)

    @jax.jit
    def terms(images):
        obs = to_observation({**b, "images": images})
        r = pi05.loss_terms(model, obs, b["actions"], noise=noise, time=time)
        return r["ce"].mean(), r["flow"].mean()

    return {
        name: tuple(float(x) for x in terms(images))
        for name, images in (
            ("true", b["images"]),
            ("other", jax.tree.map(lambda x: jnp.roll(x, 1, 0), b["images"])),
            ("grey", jax.tree.map(jnp.zeros_like, b["images"])),
        )
    }


def loss_test(run: Path, loaded, task: str, tmax: int, n: int) -> None:
    b = early_frames(run, loaded, task, tmax, n)
    for name, (ce, fl) in loss_terms_with(loaded[1], b).items():
        print(f"  {name + ' images':16s} FAST CE {ce:.4f}   flow MSE {fl:.4f}")


def first_chunk(loaded, task_name: str, n: int, mode: str = "hierarchical") -> None:
    import jax

    from embodiments.sim import host, household
    from recipes import experiment_control, experiment_eval

    p, model, layout, stats = loaded
    task = p.make_task(task_name, split="train")
    if task.robot.holonomic_base:
        raise SystemExit("the first-chunk test is for the static arm's grasp-site targets")
    pol = experiment_eval.VLAPolicy(
        model, layout, stats, task, mode=mode, preset=p, chunk=p.action_horizon,
        state_in_prompt=p.state_in_prompt_for(task.config.name),
    )  # fmt: skip
    # The demos' own scenes: `experiment_data` seeds each task's demos so.
    keys = jax.random.split(jax.random.key(p.seed * 1000 + household.names().index(task_name)), n)
    state = host.HostSim(task).reset(keys)
    lay, _, target = jax.vmap(task.initial)(keys)
    prompts = [
        task.prompt(jax.tree.map(lambda x, i=i: np.asarray(x[i]), lay), int(target[i])) for i in range(n)
    ]
    obs = {**jax.jit(task.observe_batch)(state), "prompt": prompts, "sim": state}
    pred = np.mean([np.asarray(pol(obs, jax.random.key(s)))[:, -1, :2] for s in range(3)], 0)
    expert = np.asarray(experiment_control.expert_policy(task)({"sim": state}, None))[:, 0, :2]
    err = np.linalg.norm(pred - expert, axis=-1)
    mean_err = np.linalg.norm(expert - expert.mean(0), axis=-1)
    e = np.median(err) * 100
    print(f"{task_name}: first chunk ({mode}), {n} training scenes: policy vs expert xy {e:.1f} cm (median);")
    print(f"  always the mean target: {np.median(mean_err) * 100:.1f} cm")


def frame_args(doc: str, examples: int) -> argparse.ArgumentParser:
    """The run directory and which first frames (task, t <= tmax, how many): both probes' arguments."""
    ap = argparse.ArgumentParser(description=doc.split("\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--task", default="dishes_in_sink")
    ap.add_argument("--tmax", type=int, default=2)
    ap.add_argument("--examples", type=int, default=examples)
    return ap


def main() -> None:
    ap = frame_args(__doc__, 128)
    ap.add_argument("--scenes", type=int, default=32)
    ap.add_argument("--mode", default="hierarchical", choices=("hierarchical", "flat"), help="first chunk's")
    a = ap.parse_args()
    from recipes import experiment_latency

    loaded = experiment_latency.load_run(a.run)  # (preset, post-trained model, prompt layout, stats)
    loss_test(a.run, loaded, a.task, a.tmax, a.examples)
    first_chunk(loaded, a.task, a.scenes, a.mode)


if __name__ == "__main__":
    main()
