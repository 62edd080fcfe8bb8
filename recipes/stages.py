"""Training stages of the π0.5 recipe, its baselines and ablations: each a few lines over ``BASE``.

    python -m recipes.train pretrain --steps 200 --out-dir runs/pretrain
    python -m recipes.train posttrain --init-from runs/pretrain --out-dir runs/posttrain

- ``pretrain``: all pre-training sources (MM, ME, CE, HL, WD), FAST action tokens, α = 0 (CE only);
- ``posttrain``: the expert re-initialised at random, α = 10, mixture without CE and with VI;
- ``pi0``: flow only (no FAST targets, no state in the prompt), robot data only, the π0 model;
- ``pi0-fast+flow``: the hybrid, FAST tokens and flow together, robot data only;
- ``no-WD`` / ``no-ME`` / ``no-CE`` / ``no-HL``: pre-training without that source; ``no-VI``:
  post-training without verbal instructions.

Mixture weights are per kind (the paper does not publish them; these favour the target robot data).
"""

from __future__ import annotations

import dataclasses
import difflib

from pi05.train import LoopConfig, OptimConfig, TrainConfig

PRETRAIN_KINDS = ("MM", "ME", "CE", "HL", "WD")
POSTTRAIN_KINDS = ("MM", "ME", "HL", "WD", "VI")
ROBOT_KINDS = ("MM", "ME", "CE")
DEFAULT_WEIGHTS = {"MM": 3.0, "ME": 2.0, "CE": 2.0, "HL": 1.0, "WD": 1.0, "VI": 1.0}
# Every array of the flow expert: its Gemma stream (index 1), its final norm, the action head.
EXPERT = r"^(head\.|llm\.blocks\.streams\.1\.|llm\.final_norms\.1\.)"


@dataclasses.dataclass(frozen=True, kw_only=True)
class Stage:
    name: str
    model: str = "pi05-dummy"
    kinds: tuple[str, ...] = PRETRAIN_KINDS
    weights: tuple[tuple[str, float], ...] = tuple(DEFAULT_WEIGHTS.items())
    ce_weight: float = 1.0
    flow_weight: float = 0.0
    fast_targets: bool = True
    state_in_prompt: bool = True
    # Tasks whose examples keep the state in the prompt although `state_in_prompt` is off (the main
    # job's `Preset.proprio_tasks`; the task is read from the example's source name).
    state_tasks: tuple[str, ...] = ()
    # Which real state dims the prompt shows (`pi05.data.transforms.Tokenize.state_dims`; None: all).
    prompt_state_dims: tuple[int, ...] | None = None
    reinit: tuple[str, ...] = ()
    image_size: int | None = 28  # small images for CPU runs; None keeps the model's encoder size
    max_token_len: int | None = 64
    batch_size: int = 8
    steps: int = 100
    train: TrainConfig = dataclasses.field(
        default_factory=lambda: TrainConfig(
            optim=OptimConfig(peak_lr=1e-3, warmup_steps=10, decay_steps=1_000)
        )
    )
    augment: bool = True
    log_every: int = 5
    save_every: int = 50

    def __post_init__(self):
        bad = [k for k in self.kinds if k not in DEFAULT_WEIGHTS]
        if bad:
            raise ValueError(f"Stage.kinds: unknown kinds {bad}; expected some of {list(DEFAULT_WEIGHTS)}")
        if not self.kinds:
            raise ValueError("Stage.kinds: expected at least one source kind")
        if self.ce_weight < 0 or self.flow_weight < 0 or self.ce_weight + self.flow_weight == 0:
            raise ValueError(
                f"Stage loss weights: need ce >= 0, flow >= 0, not both 0; got "
                f"{self.ce_weight}, {self.flow_weight}"
            )

    def loop(self, out_dir: str, **overrides) -> LoopConfig:
        base = dict(out_dir=out_dir, steps=self.steps, log_every=self.log_every, save_every=self.save_every)
        return LoopConfig(**{**base, **overrides})


BASE = Stage(name="base")
STAGES: dict[str, Stage] = {}


def _add(stage: Stage) -> Stage:
    STAGES[stage.name] = stage
    return stage


def without(stage: Stage, kind: str, name: str) -> Stage:
    return dataclasses.replace(stage, name=name, kinds=tuple(k for k in stage.kinds if k != kind))


PRETRAIN = _add(dataclasses.replace(BASE, name="pretrain"))
POSTTRAIN = _add(
    dataclasses.replace(BASE, name="posttrain", kinds=POSTTRAIN_KINDS, flow_weight=10.0, reinit=(EXPERT,))
)
PI0 = _add(
    dataclasses.replace(
        BASE,
        name="pi0",
        model="pi0-dummy",
        kinds=ROBOT_KINDS,
        ce_weight=0.0,
        flow_weight=1.0,
        fast_targets=False,
        state_in_prompt=False,
    )
)
HYBRID = _add(dataclasses.replace(BASE, name="pi0-fast+flow", kinds=ROBOT_KINDS, flow_weight=1.0))
for _kind in ("WD", "ME", "CE", "HL"):
    _add(without(PRETRAIN, _kind, f"no-{_kind}"))
_add(without(POSTTRAIN, "VI", "no-VI"))


def get(name: str) -> Stage:
    if name not in STAGES:
        near = difflib.get_close_matches(name, list(STAGES), n=3)
        raise ValueError(f"stage: unknown name {name!r}; nearest {near}; all: {sorted(STAGES)}")
    return STAGES[name]


def names() -> list[str]:
    return sorted(STAGES)
