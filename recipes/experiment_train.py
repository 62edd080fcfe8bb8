"""Stage 3 of the main job: pre-training and post-training on the generated data.

The model is a small π0.5 built from the preset (`model_config`); training reuses the library's
trainer, loop and loss (`pi05.train`), the stage recipes of `recipes.stages` (which kinds, which loss
weights, which arrays to re-initialise) and the standard transforms, with two changes that make the
hierarchical path trainable end to end:

- ``HL`` frames that carry an action chunk also train the flow expert in post-training, with the
  subtask target visible to the expert: exactly the sequence `pi05.infer` builds at rollout (task and
  state, "Subtask:", the decoded subtask, then the action chunk);
- ``WD`` items with boxes are tokenised as detection examples (location tokens), not as free text.
"""

from __future__ import annotations

import dataclasses
import json
import threading
from pathlib import Path
from typing import Any

import equinox as eqx
import jax.random as jr
import numpy as np

from pi05.data.episodes import DataError
from pi05.data.sources import Kind
from pi05.data.transforms import Tokenize
from recipes.experiment_data import source_task

CAMERAS = ("base_0_rgb", "left_wrist_0_rgb")


def model_config(preset, *, head: str = "pi05"):
    """The preset's VLA: a small SigLIP, a `depth`-layer Gemma backbone and expert (π0.5 or π0 head)."""
    from pi05.expert import Pi0HeadConfig, Pi05HeadConfig
    from pi05.gemma import GemmaConfig
    from pi05.siglip import SiglipConfig
    from pi05.vla import VLAConfig

    if head not in ("pi05", "pi0"):
        raise ValueError(f"model_config: head expected 'pi05' or 'pi0', got {head!r}")
    m = preset.model
    stream = lambda width, mlp: GemmaConfig(
        width=width, depth=m.depth, mlp_dim=mlp, num_heads=m.heads, num_kv_heads=1, head_dim=m.head_dim
    )
    a = preset.action_dim
    return VLAConfig(
        name=f"{head}-{preset.name}",
        vision=SiglipConfig(
            width=m.vision_width,
            depth=m.vision_depth,
            mlp_dim=4 * m.vision_width,
            num_heads=max(1, m.vision_width // 32),
            patch_size=m.patch_size,
            image_size=preset.image_size,
        ),
        backbone=stream(m.width, m.mlp_dim),
        expert=stream(m.expert_width, m.expert_mlp_dim),
        head=Pi05HeadConfig(action_dim=a) if head == "pi05" else Pi0HeadConfig(action_dim=a, state_dim=a),
        vocab_size=1024,
        cameras=CAMERAS if preset.wrist_camera else CAMERAS[:1],
        max_token_len=preset.max_token_len,
        unroll=preset.unroll,
        action_horizon=preset.action_horizon,
        action_dim=a,
        state_dim=a,
        dtype=preset.dtype,
    )


def prompt_layout(preset):
    from pi05.prompt import PromptConfig, PromptLayout
    from pi05.text import default

    return PromptLayout(
        default(),
        PromptConfig.small(max_len=preset.max_token_len, state_bins=preset.state_bins),
    )


class FlowOnlyCounter:
    """Thread-safe counts per source name (`SceneTokenize.flow_only`)."""

    def __init__(self):
        self._lock = threading.Lock()
        self._counts: dict[str, int] = {}

    def add(self, name: str) -> None:
        with self._lock:
            self._counts[name] = self._counts.get(name, 0) + 1

    def counts(self) -> dict[str, int]:
        with self._lock:
            return dict(sorted(self._counts.items()))

    def counters(self) -> dict[str, int]:  # `pi05.data.mixture.Counted`: a loader's worker processes
        return self.counts()

    def absorb(self, delta) -> None:
        with self._lock:
            for k, v in delta.items():
                self._counts[k] = self._counts.get(k, 0) + v


@dataclasses.dataclass(frozen=True)
class SceneTokenize(Tokenize):
    """`Tokenize` plus detection items (boxes -> location tokens) and expert-visible subtasks (HL)."""

    hl_flow: bool = False
    # Tasks whose examples keep their state in the prompt although `state_in_prompt` is off
    # (`Preset.proprio_tasks`); the task is read from the source name, "<kind>-<task>[-open]".
    state_tasks: tuple[str, ...] = ()
    # Examples per source whose FAST targets did not fit `max_token_len` (they train the flow loss only):
    # counted, so the run's summary shows what was dropped (the TIAGo's long prompt leaves its chunks
    # the least room). Shared by the loader's worker threads, hence the lock.
    flow_only: FlowOnlyCounter = dataclasses.field(default_factory=FlowOnlyCounter, compare=False)
    # The probability that the flow expert sees none of an example's text (`Preset.text_dropout`): it then
    # learns the images-only velocity that `pi05.infer(guidance=...)` steers away from.
    text_dropout: float = 0.0

    def __call__(self, ex, rng):
        out = self._tokenize(ex, rng)
        if self.text_dropout and "token_expert_mask" in out and rng.random() < self.text_dropout:
            out = {**out, "token_expert_mask": np.zeros_like(out["token_expert_mask"])}
        return out

    def _tokenize(self, ex, rng):
        kind = Kind(ex.get("kind", "ME"))
        if kind == Kind.WD and ex.get("boxes") is not None:
            out = dict(ex)
            out.update(self.layout.detection(ex["names"], ex["boxes"]).asdict())
            return out
        if (
            self.state_tasks
            and not self.state_in_prompt
            and source_task(ex.get("source")) in self.state_tasks
        ):
            return dataclasses.replace(self, state_in_prompt=True, state_tasks=())._tokenize(ex, rng)
        try:
            out = super().__call__(ex, rng)
        except DataError:
            if self.fast is None or kind == Kind.HL:
                raise
            # A chunk whose FAST tokens do not fit max_token_len trains the flow loss only.
            out = dataclasses.replace(self, fast=None)._tokenize(ex, rng)
            self.flow_only.add(str(ex.get("source", kind.value)))
        if kind == Kind.HL and self.hl_flow:
            out["token_expert_mask"] = out["token_mask"].copy()
        return out


@dataclasses.dataclass(frozen=True)
class HLFlow:
    """After `ToModel`: HL frames with a real action chunk train the flow loss too."""

    def __call__(self, ex, rng):
        if Kind(ex.get("kind", "ME")) == Kind.HL and np.asarray(ex["action_mask"]).any():
            return {**ex, "flow_mask": np.bool_(True)}
        return ex


def make_loader(
    preset, sources, cfg, layout, stats, fast, stage, *, seed: int, flow_only=None, episode_cache=None
):
    """The stage's loader; ``flow_only`` (a `FlowOnlyCounter`) counts examples whose FAST targets were
    dropped for length. `Preset.loader_processes` picks threads or worker processes (None: by the
    cores, `pi05.data.mixture.auto_processes`); the counters come back from the workers."""
    from pi05.data.augment import ImagePipeline
    from pi05.data.mixture import Loader, Mixture, auto_processes
    from pi05.data.transforms import Cameras, Compose, Normalize, PadTo, ToModel

    hl_flow = stage.flow_weight > 0
    tokenize = SceneTokenize(
        layout,
        fast=fast if stage.fast_targets else None,
        state_in_prompt=stage.state_in_prompt,
        state_dropout=preset.state_dropout if stage.state_in_prompt else 0.0,
        state_tasks=stage.state_tasks,
        state_dims=stage.prompt_state_dims,
        control_in_prompt=False,
        hl_flow=hl_flow,
        flow_only=flow_only if flow_only is not None else FlowOnlyCounter(),
        text_dropout=preset.text_dropout if hl_flow else 0.0,
    )
    steps = [
        Normalize(stats),
        Cameras(cfg.cameras, cfg.vision.image_size),
        PadTo(state_dim=cfg.state_dim, action_dim=cfg.action_dim, horizon=cfg.action_horizon),
        tokenize,
        ToModel(),
    ]
    if hl_flow:
        steps.append(HLFlow())
    mixture = Mixture(sources, batch_size=preset.batch_size, seed=seed, transform=Compose(steps))
    counted = [tokenize.flow_only, *(c for c in (fast, episode_cache) if hasattr(c, "absorb"))]
    procs = auto_processes() if preset.loader_processes is None else preset.loader_processes
    return Loader(
        mixture,
        prefetch=4,
        workers=2,
        processes=procs,
        counted=counted,
        batch_transform=ImagePipeline(augment=preset.augment, seed=seed),
    )


def stage_loader(
    preset, stage, cfg, data_dir: Path, data_meta: dict, stats, fast, *, episode_cache=None, flow_only=None
):
    """The loader a stage trains on: the run's sources of the stage's kinds and weights
    (`recipes.experiment_data.sources`) through `make_loader`, with the preset's seed."""
    from recipes import experiment_data

    srcs = experiment_data.sources(
        data_dir,
        data_meta,
        horizon=cfg.action_horizon,
        kinds=stage.kinds,
        weights=dict(stage.weights),
        opening_share=preset.opening_share,
        task_weights=preset.task_weights,
        episode_cache=episode_cache,
    )
    layout = prompt_layout(preset)
    return make_loader(
        preset,
        srcs,
        cfg,
        layout,
        stats,
        fast,
        stage,
        seed=preset.seed,
        flow_only=flow_only,
        episode_cache=episode_cache,
    )


def train_stage(
    preset,
    stage,
    *,
    out_dir: Path,
    data_dir: Path,
    data_meta: dict,
    stats: dict,
    fast,
    steps: int,
    init_from: Path | None = None,
    progress: bool = True,
    episode_cache=None,
) -> dict[str, Any]:
    """Train one stage into ``out_dir`` (resumes from its checkpoints); writes model.eqx and summary.json.

    ``episode_cache`` (a `pi05.data.episodes.EpisodeCache`) keeps the loaded episodes of every stage
    that shares it; without one each source keeps its last 64."""
    from pi05.fast_memo import MemoFast
    from pi05.train import LoopConfig, OptimConfig, TrainConfig, Trainer, fit
    from pi05.train.filters import reinit
    from pi05.train.losses import vla_loss
    from recipes import zoo

    done = out_dir / "summary.json"
    if done.exists():
        return json.loads(done.read_text())
    cfg = model_config(preset, head="pi0" if stage.name == "pi0" else "pi05")
    flow_only = FlowOnlyCounter()
    loader = stage_loader(
        preset, stage, cfg, data_dir, data_meta, stats, fast, episode_cache=episode_cache, flow_only=flow_only
    )
    key = jr.key(preset.seed)
    model = zoo.build(cfg, key=key)
    if init_from is not None:
        model = eqx.tree_deserialise_leaves(init_from / "model.eqx", model)
        if stage.reinit:
            model = reinit(model, zoo.build(cfg, key=jr.fold_in(key, 17)), stage.reinit)
    warmup = min(20, max(1, steps // 10))
    # The EMA only where the flow expert trains (post-training, π0): pre-training's 150 steps are too few
    # for an average that starts at the initial weights.
    ema = preset.ema_decay if stage.flow_weight > 0 else None
    optim = OptimConfig(
        peak_lr=preset.lr,
        end_lr=preset.lr / 10,
        warmup_steps=warmup,
        decay_steps=max(steps, warmup + 1),
        ema_decay=ema,
    )
    trainer = Trainer(
        model,
        vla_loss(ce_weight=stage.ce_weight, flow_weight=stage.flow_weight),
        TrainConfig(optim=optim, seed=preset.seed),
    )
    loop = LoopConfig(
        out_dir=str(out_dir),
        steps=steps,
        log_every=max(1, min(10, steps // 4)),
        save_every=max(1, preset.save_every),
        progress=progress,
    )
    meta = {"stage": stage, "model_config": cfg, "norm_stats": stats, "preset": preset.name}
    result = fit(trainer, loader, loop, meta=meta)
    # With the EMA, model.eqx (what the next stage and the evaluation load) holds the average and
    # model_last.eqx the last step's weights.
    eqx.tree_serialise_leaves(out_dir / "model.eqx", trainer.model(result.state, use_ema=ema is not None))
    if ema is not None:
        eqx.tree_serialise_leaves(out_dir / "model_last.eqx", trainer.model(result.state))
    hist = result.history
    summary = {
        "stage": stage.name,
        "steps": steps,
        "ema_decay": ema,
        "kinds": list(stage.kinds),
        "first": hist[0] if hist else {},
        "final": hist[-1] if hist else {},
        "wall_s": hist[-1].get("wall_s") if hist else None,
        "drawn": loader.state()["drawn_fraction"],
        "resumed_from": result.resumed_from,
        "data_wait_frac": hist[-1].get("data_wait_frac") if hist else None,
        # per source: examples (of this call's steps) whose FAST targets did not fit max_token_len
        "fast_dropped_for_length": flow_only.counts(),
    }
    if isinstance(fast, MemoFast):
        summary["fast_memo"] = fast.stats()
    if episode_cache is not None:
        summary["episode_cache"] = episode_cache.stats()
    done.write_text(json.dumps(summary, indent=1, default=str))
    return summary


def load_model(preset, path: Path, *, head: str = "pi05"):
    from recipes import zoo

    skeleton = zoo.build(model_config(preset, head=head), key=jr.key(0))
    return eqx.tree_deserialise_leaves(path / "model.eqx", skeleton)
