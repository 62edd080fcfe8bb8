"""The main job's training step: ms per step of a run's model on batches of its own data.

    python benchmarks/main_job_step.py RUN_DIR [--stage posttrain] [--steps 80] [--repeats 2] [--tag _x]

RUN_DIR is a `pi05 run` directory (``preset.json``, ``data/``, ``tokenizers/``). The benchmark builds the
stage's loader and a fresh model of the run's preset as `recipes.experiment_train.train_stage` does,
draws 8 batches into memory (so the loader's threads are not timed: `benchmarks/main_job_loader.py`
times those), compiles the step, then times ``--steps`` steps ``--repeats`` times, each blocking on its
result. On a 2-core CPU the spread between repeats is ~10 %, and more between processes: compare two
commits by running this alternately, e.g. from a `git worktree` of the older one with
``PYTHONPATH=<worktree>``. Writes ``benchmarks/results/main_job_step<tag>.json``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # runs from a checkout as a script too
from benchmarks import common


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path)
    ap.add_argument("--stage", default="posttrain", choices=["pretrain", "posttrain"])
    ap.add_argument("--steps", type=int, default=80)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--tag", default="")
    args = ap.parse_args(argv)
    if args.steps < 1 or args.repeats < 1:
        raise SystemExit(f"--steps / --repeats: expected >= 1, got {args.steps} / {args.repeats}")
    import jax
    import jax.random as jr

    import pi05
    from pi05 import fast as fast_mod
    from pi05.train import OptimConfig, TrainConfig, Trainer
    from pi05.train.losses import vla_loss
    from recipes import experiment, experiment_train, zoo

    p = experiment.Preset.from_dict(json.loads((args.run / "preset.json").read_text()))
    meta = json.loads((args.run / "data" / "meta.json").read_text())
    stats = json.loads((args.run / "tokenizers" / "stats.json").read_text())
    fast = fast_mod.load(args.run / "tokenizers" / "fast")
    st = experiment._stage_for(experiment.variant("pi05"), args.stage, p)
    cfg = experiment_train.model_config(p)
    loader = experiment_train.stage_loader(p, st, cfg, args.run / "data", meta, stats, fast)
    it = loader.iterate(0)
    batches = [next(it)[1] for _ in range(8)]  # as training sees them (image pipeline included)
    it.close()
    trainer = Trainer(
        zoo.build(cfg, key=jr.key(p.seed)),
        vla_loss(ce_weight=st.ce_weight, flow_weight=st.flow_weight),
        TrainConfig(optim=OptimConfig(peak_lr=p.lr, warmup_steps=20, decay_steps=1000, ema_decay=None)),
    )
    state = trainer.init()
    t0 = time.perf_counter()
    state, m = trainer.step(state, batches[0])
    jax.block_until_ready(m)
    compile_s = time.perf_counter() - t0
    for i in range(1, 4):
        state, m = trainer.step(state, batches[i])
    jax.block_until_ready(m)
    ms = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        for i in range(args.steps):
            state, m = trainer.step(state, batches[i % len(batches)])
        jax.block_until_ready(m)
        ms.append((time.perf_counter() - t0) / args.steps * 1e3)
    res = {
        "run": str(args.run),
        "preset": p.name,
        "stage": args.stage,
        "batch_size": p.batch_size,
        "steps": args.steps,
        "compile_s": compile_s,
        "ms_per_step": ms,
        "ms_per_step_median": statistics.median(ms),
        "examples_per_s": p.batch_size / statistics.median(ms) * 1e3,
        "pi05": str(Path(pi05.__file__).resolve().parent),
    }
    print(
        f"{p.name} {args.stage}: {' / '.join(f'{x:.1f}' for x in ms)} ms per step of {p.batch_size} "
        f"(compile {compile_s:.1f} s; pi05 from {res['pi05']})"
    )
    print("saved", common.save(f"main_job_step{args.tag}", res))
    return res


if __name__ == "__main__":
    main()
