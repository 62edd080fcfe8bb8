"""Can a main-job VLM learn where a named item is, from web data alone?

    python scripts/probe_where.py RUN_DIR OUT_DIR [--steps N] [--wd-scenes N] [--test 64]

RUN_DIR is a `pi05 run` directory made with `Preset.subtask_where` (its WD items include "where is the
red cup?" -> "back left"). This trains the run's model from scratch on its WD data only (captions, VQA,
boxes and the "where" questions; text loss, no actions) for N steps, optionally with N extra rendered
`language_following` scenes (`experiment_data.scene_web_items`), then asks "where is ...?" about
every uniquely named item of `--test` unseen evaluation scenes, decoding greedily (`--distinct-colours`:
extra and test scenes with every item a different colour). It prints the share
right, against always giving the most common answer (the 3 x 3 slots are not equally likely), and
writes `OUT_DIR/probe_where.json`. It isolates the binding the main job's language following needs
(a name in the prompt to a few pixels of the image) from the actions.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

from recipes import experiment_data, experiment_train
from recipes import stages as stage_recipes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--wd-scenes", type=int, default=0)
    ap.add_argument("--test", type=int, default=64)
    ap.add_argument("--model", default="{}", help="ModelSize overrides as JSON, e.g. '{\"depth\": 4}'")
    ap.add_argument(
        "--distinct-colours",
        action="store_true",
        help="extra and test scenes with every item a different colour (TaskConfig.distinct_colours)",
    )
    a = ap.parse_args()

    from probe_vqa import ask  # scripts/ is on sys.path when run as a script

    from recipes.experiment import Preset

    p = Preset.from_dict(json.loads((a.run / "preset.json").read_text()))
    p = dataclasses.replace(p, model=dataclasses.replace(p.model, **json.loads(a.model)))
    if not p.subtask_where:
        raise SystemExit(f"{a.run}: its preset has no subtask_where, so its WD has no 'where' questions")
    meta = json.loads((a.run / "data/meta.json").read_text())
    stats = json.loads((a.run / "tokenizers/stats.json").read_text())
    from pi05 import fast as fast_mod

    fast = fast_mod.load(a.run / "tokenizers/fast")
    data_dir = a.run / "data"
    extra_cfg = {"distinct_colours": True} if a.distinct_colours else {}
    if a.wd_scenes:
        lf = p.make_task("language_following", **extra_cfg)
        # The run's data linked into OUT_DIR/data, plus the extra scenes' WD as one more "task" (whose
        # robot episodes, never read by a WD-only stage, are language_following's).
        data_dir = a.out / "data"
        data_dir.mkdir(parents=True, exist_ok=True)
        for f in (a.run / "data").iterdir():
            if not (data_dir / f.name).exists():
                (data_dir / f.name).symlink_to(f.resolve())
        if not (data_dir / "ME-probe").exists():
            (data_dir / "ME-probe").symlink_to((a.run / "data" / "ME-language_following").resolve())
        extra = experiment_data.scene_web_items(lf, a.wd_scenes, seed=4242, size=p.image_size, where="probe")
        experiment_data._save_web(data_dir / "WD-probe.npz", extra)
        info = {**meta["tasks"]["language_following"], "openings": 0}
        meta = {"tasks": {**meta["tasks"], "probe": info}}
    stage = dataclasses.replace(
        stage_recipes.get("pretrain"), name="probe_where", kinds=("WD",), weights=(("WD", 1.0),)
    )
    t0 = time.perf_counter()
    experiment_train.train_stage(
        p,
        stage,
        out_dir=a.out / "train",
        data_dir=data_dir,
        data_meta=meta,
        stats=stats,
        fast=fast,
        steps=a.steps,
    )
    train_s = time.perf_counter() - t0
    model = experiment_train.load_model(p, a.out / "train")
    layout = experiment_train.prompt_layout(p)
    test_task = p.make_task("language_following", split=p.eval_split, **extra_cfg)
    items = experiment_data.scene_web_items(test_task, a.test, seed=99, size=p.image_size, where="test")
    items = [it for it in items if it["prompt"].startswith("where is")]
    answers = ask(model, layout, items)
    targets = [it["target"] for it in items]
    right = sum(x == t for x, t in zip(answers, targets, strict=True))
    common = max(set(targets), key=targets.count)
    res = {
        "run": str(a.run),
        "steps": a.steps,
        "wd_scenes": a.wd_scenes,
        "distinct_colours": a.distinct_colours,
        "model": dataclasses.asdict(p.model),
        "train_s": round(train_s, 1),
        "questions": len(items),
        "right": right,
        "always_common": targets.count(common),
        "common": common,
        "answers": {x: answers.count(x) for x in sorted(set(answers))},
    }
    print(json.dumps(res, indent=1))
    (a.out / "probe_where.json").write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
