"""Does a main-job model answer the WD questions about its own training images?

    python scripts/probe_vqa.py RUN_DIR [pretrain|posttrain]

Loads `RUN_DIR/train/pi05/<stage>` of a `pi05 run` directory and asks it the colour, left-right
and count questions of the first 48 WD items of `dishes_in_sink` and `language_following`. It decodes
greedily and prints how many answers are right against always giving the most common answer. A
vision pathway that learnt nothing from the pixels scores at or below that baseline.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np

import pi05
from pi05.prompt import batch
from recipes import experiment, experiment_data, experiment_train


def load_preset(run: Path) -> experiment.Preset:
    pj = json.loads((run / "preset.json").read_text())
    model = experiment.ModelSize(**pj.pop("model"))
    pj["tasks"] = tuple(tuple(t) for t in pj["tasks"])
    pj["eval_tasks"] = tuple(pj["eval_tasks"])
    return experiment.Preset(**pj, model=model)


def ask(model, layout, items: list[dict]) -> list[str]:
    cfg = model.config
    b, size = len(items), cfg.vision.image_size
    toks = batch([layout.vqa(it["prompt"]) for it in items])
    base = np.stack([it["images"]["base_0_rgb"] for it in items]).astype(np.float32) / 127.5 - 1
    images = {
        c: jnp.asarray(base) if c == "base_0_rgb" else jnp.zeros((b, size, size, 3)) for c in cfg.cameras
    }
    obs = pi05.Observation.make(
        images,
        np.zeros((b, cfg.state_dim), np.float32),
        toks.tokens,
        image_masks={c: np.full(b, c == "base_0_rgb") for c in cfg.cameras},  # WD items have one camera
        token_mask=toks.token_mask,
        token_ar_mask=toks.token_ar_mask,
        token_loss_mask=toks.token_loss_mask,
        token_expert_mask=toks.token_expert_mask,
    )
    text = layout.text
    gen = pi05.generate(model, obs, max_new_tokens=6, eos_id=text.eos_id)
    rows = zip(np.asarray(gen.tokens), np.asarray(gen.lengths), strict=True)
    return [
        text.decode([int(t) for t in r[:n] if t != text.eos_id and t < text.vocab_size]).strip()
        for r, n in rows
    ]


def main() -> None:
    run = Path(sys.argv[1])
    stage = sys.argv[2] if len(sys.argv) > 2 else "posttrain"
    p = load_preset(run)
    model = experiment_train.load_model(p, run / "train" / "pi05" / stage)
    layout = experiment_train.prompt_layout(p)
    items = [
        it
        for t in ("dishes_in_sink", "language_following")
        for it in experiment_data.load_web(run / f"data/WD-{t}.npz")
    ]
    for kind in ("what colour", "which item", "how many"):
        sel = [it for it in items if it["prompt"].startswith(kind)][:48]
        answers = ask(model, layout, sel)
        targets = [it["target"] for it in sel]
        right = sum(a == t for a, t in zip(answers, targets, strict=True))
        common = max(set(targets), key=targets.count)
        print(
            f"{kind!r}: {right}/{len(sel)} right; always {common!r}: {targets.count(common)}/{len(sel)}; "
            f"e.g. {list(zip(answers[:4], targets[:4], strict=True))}"
        )


if __name__ == "__main__":
    main()
