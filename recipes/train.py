"""Run a training stage: ``python -m recipes.train STAGE [--overrides]``.

    python -m recipes.train pretrain --steps 60 --out-dir runs/pretrain
    python -m recipes.train posttrain --steps 60 --init-from runs/pretrain --out-dir runs/posttrain
    python -m recipes.train no-WD --batch-size 16 --lr 3e-4 --fsdp 2

    python -m recipes.train pretrain --source ME:panda:/data/panda:2.0 --source CE:aloha:/data/aloha_lerobot
    python -m recipes.train posttrain --mixture mix.json --init-from runs/pretrain --with-synthetic

Data: the synthetic mixture of ``pi05.data.synthetic`` (every source kind; what CI trains on), or
real sources (``--source KIND:EMBODIMENT:PATH[:WEIGHT]``, repeatable, and / or ``--mixture FILE``):
our episode directories and LeRobot v2.1 / v3.0 datasets, see ``recipes.train_data``. Sources whose
kind the stage does not train on are dropped (listed in ``summary.json``); ``--with-synthetic``
adds the synthetic sources of the stage's kinds (e.g. for WD / HL co-training next to robot data).
Writes ``OUT/metrics.jsonl``, ``OUT/loss.png``, ``OUT/checkpoints/<step>`` (state, config, loader
state, norm stats, FAST + text tokenizers) and ``OUT/model.eqx`` (final parameters, for
``--init-from``). Re-running with the same ``--out-dir`` resumes from the last checkpoint.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Annotated

import equinox as eqx
import jax.random as jr
import numpy as np
import tyro

from pi05.train.filters import reinit
from recipes import stages


@dataclasses.dataclass(frozen=True, kw_only=True)
class Args:
    stage: tyro.conf.Positional[str]
    out_dir: str = "runs/default"
    steps: int | None = None
    batch_size: int | None = None
    lr: float | None = None
    seed: int = 0
    model: str | None = None
    fsdp: int = 1
    init_from: str | None = None
    compute_dtype: str | None = None
    no_augment: bool = False
    progress: bool = True
    episodes_per_source: int = 6
    source: Annotated[tuple[str, ...], tyro.conf.UseAppendAction] = ()
    mixture: str | None = None
    with_synthetic: bool = False
    stats_episodes: int = 200
    fast_chunks: int = 4096

    @property
    def real(self) -> bool:
        return bool(self.source) or self.mixture is not None


def apply_overrides(stage: stages.Stage, args: Args) -> stages.Stage:
    train = dataclasses.replace(stage.train, seed=args.seed, fsdp=args.fsdp, compute_dtype=args.compute_dtype)
    if args.lr is not None:
        train = dataclasses.replace(train, optim=dataclasses.replace(train.optim, peak_lr=args.lr))
    out = dataclasses.replace(stage, train=train, augment=stage.augment and not args.no_augment)
    for field in ("steps", "batch_size", "model"):
        if getattr(args, field) is not None:
            out = dataclasses.replace(out, **{field: getattr(args, field)})
    return out


def model_config(stage: stages.Stage):
    from pi05.siglip import siglip_preset
    from recipes import zoo

    cfg = zoo.config(stage.model)
    if stage.image_size is not None:
        vision = dataclasses.replace(cfg.vision, image_size=stage.image_size)
        cfg = dataclasses.replace(
            cfg,
            vision=vision
            if vision.image_size % vision.patch_size == 0
            else siglip_preset("mu/14", image_size=stage.image_size),
        )
    if stage.max_token_len is not None:
        cfg = dataclasses.replace(cfg, max_token_len=stage.max_token_len)
    return cfg


def fit_fast(sources, stats, horizon, max_chunks: int = 4096):
    """FAST fitted on the normalised action chunks of the robot sources (at most ``max_chunks`` each,
    evenly spaced, so large datasets do not load every frame)."""
    from pi05 import fast
    from pi05.data.transforms import quantile_normalize

    chunks, dim = [], 0
    for s in sources:
        if s.name not in stats:
            continue
        q01, q99 = (np.asarray(stats[s.name]["actions"][k]) for k in ("q01", "q99"))
        n = len(s.dataset)
        for i in np.unique(np.linspace(0, n - 1, min(n, max_chunks)).round().astype(int)).tolist():
            a = quantile_normalize(s.dataset.get(i)["actions"], q01, q99)
            chunks.append(a)
            dim = max(dim, a.shape[1])
    chunks = [np.pad(c, ((0, 0), (0, dim - c.shape[1]))) for c in chunks]
    return fast.fit(np.stack(chunks), vocab_size=256, scale=10, time_horizon=horizon)


def build(stage: stages.Stage, args: Args):
    from pi05.data import synthetic
    from pi05.data.pipeline import make_loader
    from pi05.prompt import PromptConfig, PromptLayout
    from pi05.text import TextTokenizer
    from pi05.train import Trainer
    from pi05.train.losses import vla_loss
    from recipes import zoo

    cfg = model_config(stage)
    srcs, stats, rename, data_meta = [], {}, {}, {}
    if args.real:
        from recipes import train_data

        specs = [train_data.parse_source(t) for t in args.source]
        if args.mixture is not None:
            specs += train_data.load_mixture(args.mixture)
        real = train_data.build_sources(
            specs,
            horizon=cfg.action_horizon,
            slots=cfg.cameras,
            kinds=stage.kinds,
            stats_episodes=args.stats_episodes,
        )
        srcs, stats, rename = list(real.sources), dict(real.stats), real.rename
        data_meta = {
            "sources": [dataclasses.asdict(s) for s in real.specs],
            "dropped": real.dropped,
            "cameras": rename,
        }
        for d in real.dropped:
            print(f"recipes.train: dropped source {d}")
    if not args.real or args.with_synthetic:
        synth = synthetic.sources(
            horizon=cfg.action_horizon,
            episodes=args.episodes_per_source,
            seed=stage.train.seed,
            kinds=stage.kinds,
            weights=dict(stage.weights),
        )
        srcs += synth
        stats.update(synthetic.stats_for(synth))
    tok_path = Path(__import__("pi05").__file__).parent / "assets" / "text_tokenizer.model"
    layout = PromptLayout(TextTokenizer.from_file(tok_path), PromptConfig.small(max_len=cfg.max_token_len))
    fast_tok = fit_fast(srcs, stats, cfg.action_horizon, args.fast_chunks) if stage.fast_targets else None
    loader = make_loader(
        srcs,
        model_config=cfg,
        layout=layout,
        stats=stats,
        batch_size=stage.batch_size,
        seed=stage.train.seed,
        fast=fast_tok,
        state_in_prompt=stage.state_in_prompt,
        augment=stage.augment,
        rename=rename,
    )
    key = jr.key(stage.train.seed)
    model = zoo.build(cfg, key=key)
    if args.init_from is not None:
        model = eqx.tree_deserialise_leaves(Path(args.init_from) / "model.eqx", model)
        if stage.reinit:
            model = reinit(model, zoo.build(cfg, key=jr.fold_in(key, 17)), stage.reinit)
    trainer = Trainer(model, vla_loss(ce_weight=stage.ce_weight, flow_weight=stage.flow_weight), stage.train)
    assets = {"text_tokenizer.model": tok_path.read_bytes()}
    if fast_tok is not None:
        import tempfile

        with tempfile.TemporaryDirectory() as d:
            for f in Path(fast_tok.save(d)).iterdir():
                assets[f"fast/{f.name}"] = f.read_bytes()
    meta = {
        "stage": stage,
        "model_config": dataclasses.asdict(cfg),
        "norm_stats": stats,
        "weights": loader.mixture.weights(),
        "data": data_meta,
    }
    return trainer, loader, meta, assets


def run(args: Args):
    from pi05.train import fit

    stage = apply_overrides(stages.get(args.stage), args)
    trainer, loader, meta, assets = build(stage, args)
    result = fit(trainer, loader, stage.loop(args.out_dir, progress=args.progress), meta=meta, assets=assets)
    eqx.tree_serialise_leaves(Path(args.out_dir) / "model.eqx", trainer.model(result.state))
    last = result.history[-1] if result.history else {}
    summary = {
        "stage": stage.name,
        "steps": stage.steps,
        "final": last,
        "drawn": loader.state()["drawn_fraction"],
        "weights": loader.mixture.weights(),
        "resumed_from": result.resumed_from,
        "data": meta["data"],
    }
    (Path(args.out_dir) / "summary.json").write_text(json.dumps(summary, indent=1, default=str))
    return result


def main(argv: list[str] | None = None) -> None:
    run(tyro.cli(Args, args=argv))


if __name__ == "__main__":
    main()
