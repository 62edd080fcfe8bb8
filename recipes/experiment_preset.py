"""The main job's presets: `ModelSize`, `Preset` (every field of a run: tasks, data, model, training,
evaluation) and the named `PRESETS` (tiny on a CPU, small and base on a GPU). `recipes.experiment`
re-exports them; `Preset.from_dict` reads a run directory's ``preset.json`` back.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from typing import Any


@dataclasses.dataclass(frozen=True, kw_only=True)
class ModelSize:
    width: int = 64
    depth: int = 2
    mlp_dim: int = 128
    expert_width: int = 64
    expert_mlp_dim: int = 128
    heads: int = 4
    head_dim: int = 16
    vision_width: int = 32
    vision_depth: int = 1
    patch_size: int = 8


@dataclasses.dataclass(frozen=True, kw_only=True)
class Preset:
    """Everything a main job run depends on. Override fields with `dataclasses.replace` or `scaled`."""

    name: str
    tasks: tuple[tuple[str, str], ...]  # (task, kind): kind in ME / CE (Panda) or MM (TIAGo)
    eval_tasks: tuple[str, ...]
    demos: int  # expert episodes per task
    task_demos: dict[str, int] = dataclasses.field(default_factory=dict)  # per-task override of demos
    eval_episodes: int
    eval_split: str = "eval"
    eval_horizon: dict[str, int] = dataclasses.field(default_factory=dict)  # control steps; default: task's
    image_size: int = 32
    # Panda (ME / CE) control: "ee" (Cartesian grasp-site steps, see recipes.experiment_control) or
    # "joint" (absolute joint targets); the mobile TIAGo (MM) always uses joint targets.
    control: str = "ee"
    task_items: dict[str, int] = dataclasses.field(default_factory=dict)  # per-task item count override
    # "random" (fixtures tinted per scene) or "fixed" (fixture colours fixed; items, layout, light vary)
    palette: str = "random"
    # Fixtures ("sink", "cabinet") placed at the centre of their range in every scene, training and
    # evaluation alike (`TaskConfig.fixed_fixtures`; items, colours and light still vary).
    fixed_fixtures: tuple[str, ...] = ()
    # Episode openings: per task, this many more training scenes recorded for their first
    # `opening_steps` control steps only (the approach and grasp: where the policy must find the item in
    # the image), a cheap way to show the model many more scenes. They join the task's robot data
    # (and HL, WD) at `opening_share` of the full demos' mixture weight.
    openings: dict[str, int] = dataclasses.field(default_factory=dict)
    # Scene-only web data: per task, this many more training scenes rendered once (no rollout) and
    # turned into WD items (caption, colour / count / left VQA, detection boxes). Rendering is ~80
    # scenes/s on 2 CPU cores against ~1 demo opening/s, so this is the cheap way to show the
    # backbone the thousands of scenes that grounding a named item needs (scripts/probe_vision.py).
    wd_scenes: dict[str, int] = dataclasses.field(default_factory=dict)
    # Tasks whose pick subtasks (and WD "where is ...?" items) name the item's counter slot ("pick up
    # the red cup back left", `TaskConfig.subtask_where`): the high level then grounds the named item
    # as text, trained by cross-entropy on HL and WD, and the low level goes to a named place.
    subtask_where: tuple[str, ...] = ()
    # Tasks whose scenes give every item a different colour (`TaskConfig.distinct_colours`), training
    # and evaluation alike: the prompt's colour then names one item, where a 2-3 px shape at 32 px
    # cannot (README "main job": scripts/probe_vision.py found a named item only with distinct colours).
    distinct_colours: tuple[str, ...] = ()
    # Per task whose training prompts name a random item (`language_following`): each demo and opening
    # scene is recorded this many times, each naming a different item
    # (`experiment_control.generate_demos`), so the same pixels call for different actions and only
    # the prompt tells them apart.
    target_repeats: dict[str, int] = dataclasses.field(default_factory=dict)
    # Per end-effector task: DART-style noise on the executed hand targets of its demos and openings
    # (m; each episode's std uniform in [0, scale], `experiment_control.hand_noise`), the expert's own
    # actions recorded: the demos then show how the expert corrects from off-path states.
    demo_noise: dict[str, float] = dataclasses.field(default_factory=dict)
    opening_steps: int = 30
    # Per-task override of `opening_steps` (the TIAGo's laundry pick ends ~60-100 steps in: its drive
    # to the item alone takes 24-44).
    task_opening_steps: dict[str, int] = dataclasses.field(default_factory=dict)
    opening_share: float = 0.5
    keep_done: int = 3  # idle "done" steps kept at the end of each demo
    # The robot state in π0.5's prompt (discretised), in training and at evaluation. Off, π0.5 sees only
    # images and text (README "main job": the state as a shortcut); π0's state vector is unaffected.
    proprio: bool = True
    # With `proprio=False`: tasks whose prompts keep the state anyway, in training (their robot, HL and
    # VI sources) and at evaluation; e.g. the drawer, where the hand's position and the gripper tell the
    # phase of the opening (session 14: with 12 drawer demos it did not lift the tiny drawer's score;
    # session 15: with 64 it did, the tiny default).
    proprio_tasks: tuple[str, ...] = ()
    # Which of the robot's real state dims those prompts show (None: all); `(-1,)`: the gripper alone,
    # the last dim of every simulated robot's state. The high level then sees whether the hand has
    # closed, which the base camera's 32 px barely show, without the arm's position that the low level
    # would extrapolate (README "main job", session 21).
    prompt_state_dims: tuple[int, ...] | None = None
    # With `proprio`: the probability that a training example's prompt leaves the state out
    # (`pi05.data.transforms.Tokenize.state_dropout`), so the model must also find the items in the
    # images; evaluation always gives the state.
    state_dropout: float = 0.0
    # The Panda's (ME / CE tasks') start: home joints + uniform noise of this many radians per joint
    # (`TaskConfig.start_jitter`), in training and unseen scenes alike; 0 starts every episode at home.
    start_jitter: float = 0.0
    # The wrist camera as a second image (π0.5's robots have one); False: the base / head camera only,
    # in the simulation (half the ray casting of demos and evaluation) and in the model (half the
    # image tokens).
    wrist_camera: bool = True
    model: ModelSize = dataclasses.field(default_factory=ModelSize)
    # Layers and flow steps as straight-line code instead of `lax.scan` (`VLAConfig.unroll`): the tiny
    # preset's CPU train step is ~10 % faster unrolled; weights and results are the same either way.
    unroll: bool = False
    max_token_len: int = 96
    state_bins: int = 32
    action_horizon: int = 10
    # The largest robot's: in "ee" control the TIAGo's base 3 + grasp site 3 + gripper 1; "joint"
    # control needs 12 (base 3, torso 1, arm 7, gripper 1).
    action_dim: int = 7
    execute: int = 5
    flow_steps: int = 5
    # Classifier-free guidance on the language at evaluation (`pi05.infer(guidance=...)`; 0: none), and
    # the share of post-training examples whose text the expert does not see (it learns the images-only
    # velocity that guidance steers away from; 0: always sees it).
    guidance: float = 0.0
    text_dropout: float = 0.0
    max_subtask_tokens: int = 12
    batch_size: int = 32
    weights: dict[str, float] = dataclasses.field(default_factory=dict)  # mixture weight per kind, override
    # Pre-training's weights per kind on top of `weights` (e.g. WD up: where the backbone learns to
    # localise items by their boxes as location tokens, before the expert exists).
    pretrain_weights: dict[str, float] = dataclasses.field(default_factory=dict)
    # Per-task factor on the mixture weights of that task's robot, HL and VI sources (openings too): a
    # task with few demos (the drawer, the TIAGo) can get its share back without changing the kinds'.
    task_weights: dict[str, float] = dataclasses.field(default_factory=dict)
    pretrain_steps: int = 200
    posttrain_steps: int = 700
    lr: float = 1e-3
    # An exponential moving average of the weights in the stages that train the flow expert
    # (post-training, π0), evaluated in place of the last step's (`OptimConfig.ema_decay`; openpi's π0
    # configs use 0.99); None: the last step's weights. The last step's stay in ``model_last.eqx``.
    ema_decay: float | None = None
    augment: bool = False
    # The training loader's worker processes (`pi05.data.mixture.Loader.processes`); 0: two threads,
    # which share one interpreter lock (enough beside a CPU train step on 2 cores); None: by the
    # machine, none below 8 cores, else half of them up to 8 (`auto_processes`). The same batches
    # either way.
    loader_processes: int | None = None
    dtype: str = "float32"
    save_every: int = 200
    fast_vocab: int = 256
    seed: int = 0

    def __post_init__(self):
        bad = [k for _, k in self.tasks if k not in ("ME", "CE", "MM")]
        if bad:
            raise ValueError(f"Preset.tasks: kinds must be ME, CE or MM, got {bad}")
        missing = sorted(set(self.eval_tasks) - {t for t, _ in self.tasks})
        if missing:
            raise ValueError(f"Preset.eval_tasks: {missing} have no demonstrations in Preset.tasks")
        if self.image_size % self.model.patch_size:
            raise ValueError(
                f"Preset.image_size: expected a multiple of model.patch_size={self.model.patch_size}, "
                f"got {self.image_size}"
            )
        kinds = dict(self.tasks)
        bad_where = sorted(t for t in self.subtask_where if kinds.get(t) not in ("ME", "CE"))
        if bad_where:
            raise ValueError(
                f"Preset.subtask_where: expected static-arm (ME / CE) tasks of Preset.tasks, whose items sit "
                f"in the counter slots, got {bad_where}"
            )
        bad_tw = {t: w for t, w in self.task_weights.items() if not w > 0}
        if bad_tw:
            raise ValueError(f"Preset.task_weights: expected factors > 0, got {bad_tw}")
        for field in (
            "openings",
            "wd_scenes",
            "task_weights",
            "task_opening_steps",
            "proprio_tasks",
            "distinct_colours",
            "target_repeats",
            "demo_noise",
        ):
            unknown = sorted(set(getattr(self, field)) - {t for t, _ in self.tasks})
            if unknown:
                raise ValueError(f"Preset.{field}: {unknown} are not in Preset.tasks")
        bad_dn = {
            t: v for t, v in self.demo_noise.items() if not (isinstance(v, int | float) and 0 <= v <= 0.2)
        }
        if bad_dn:
            raise ValueError(f"Preset.demo_noise: expected scales in [0, 0.2] m, got {bad_dn}")
        kinds = dict(self.tasks)
        mobile = sorted(t for t in self.demo_noise if kinds.get(t) == "MM")
        if mobile or (self.demo_noise and self.control != "ee"):
            raise ValueError(
                "Preset.demo_noise: expected end-effector controlled static-arm tasks (control 'ee', not "
                f"MM), got {sorted(self.demo_noise)} with control {self.control!r}"
            )
        if self.openings and self.opening_steps < 1:
            raise ValueError(f"Preset.opening_steps: expected >= 1, got {self.opening_steps}")
        bad_os = {t: n for t, n in self.task_opening_steps.items() if not (isinstance(n, int) and n >= 1)}
        if bad_os:
            raise ValueError(f"Preset.task_opening_steps: expected integers >= 1, got {bad_os}")
        from embodiments.sim import household
        from embodiments.sim.tasks import check_fixture_names
        from recipes.experiment_control import RANDOM_TARGET_TASKS

        items = {t: self.task_items.get(t) or household.config(t).scene.n_items for t in self.target_repeats}
        bad_tr = {
            t: r
            for t, r in self.target_repeats.items()
            if t not in RANDOM_TARGET_TASKS or not (isinstance(r, int) and 1 <= r <= items[t])
        }
        if bad_tr:
            raise ValueError(
                f"Preset.target_repeats: expected tasks of {RANDOM_TARGET_TASKS} (whose demos name a random "
                f"item) with 1 to their item count ({items}) repeats, got {bad_tr}"
            )

        check_fixture_names(self.fixed_fixtures, "Preset.fixed_fixtures")
        if self.control not in ("ee", "joint"):
            raise ValueError(f"Preset.control: expected 'ee' or 'joint', got {self.control!r}")
        mobile = "MM" in kinds.values()
        dims = {("ee", False): 4, ("ee", True): 7, ("joint", False): 8, ("joint", True): 12}
        need = dims[self.control, mobile]
        if self.action_dim < need:
            raise ValueError(
                f"Preset.action_dim: {self.control!r} control of these tasks needs at least {need} "
                f"(the largest robot's action), got {self.action_dim}"
            )
        from pi05.data.transforms import check_state_dims

        check_state_dims(self.prompt_state_dims, "Preset.prompt_state_dims")
        if not 0.0 <= self.state_dropout < 1.0:
            raise ValueError(f"Preset.state_dropout: expected in [0, 1), got {self.state_dropout!r}")
        if not 0.0 <= self.text_dropout < 1.0:
            raise ValueError(f"Preset.text_dropout: expected in [0, 1), got {self.text_dropout!r}")
        if self.guidance < 0.0:
            raise ValueError(f"Preset.guidance: expected >= 0, got {self.guidance!r}")
        if self.ema_decay is not None and not 0.0 < self.ema_decay < 1.0:
            raise ValueError(f"Preset.ema_decay: expected in (0, 1) or None, got {self.ema_decay!r}")
        lp = self.loader_processes
        if lp is not None and (isinstance(lp, bool) or not isinstance(lp, int) or lp < 0):
            raise ValueError(f"Preset.loader_processes: expected an int >= 0 or None, got {lp!r}")
        if not 1 <= self.execute <= self.action_horizon:
            raise ValueError(f"Preset.execute: expected in [1, {self.action_horizon}], got {self.execute}")

    @classmethod
    def from_dict(cls, d: dict) -> Preset:
        """The inverse of `dataclasses.asdict` (what `run` writes to ``preset.json``)."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"Preset.from_dict: unknown fields {unknown}")
        d = dict(d)
        d["tasks"] = tuple(tuple(t) for t in d["tasks"])
        d["eval_tasks"] = tuple(d["eval_tasks"])
        d["subtask_where"] = tuple(d.get("subtask_where", ()))
        d["proprio_tasks"] = tuple(d.get("proprio_tasks", ()))
        d["fixed_fixtures"] = tuple(d.get("fixed_fixtures", ()))
        d["distinct_colours"] = tuple(d.get("distinct_colours", ()))
        if d.get("prompt_state_dims") is not None:
            d["prompt_state_dims"] = tuple(d["prompt_state_dims"])
        if "model" in d:
            d["model"] = ModelSize(**d["model"])
        return cls(**d)

    def state_in_prompt_for(self, task: str) -> bool:
        """Whether π0.5's prompts of this task carry the robot state (`proprio`, `proprio_tasks`)."""
        return self.proprio or task in self.proprio_tasks

    def demos_for(self, task: str) -> int:
        return self.task_demos.get(task, self.demos)

    def opening_steps_for(self, task: str) -> int:
        return self.task_opening_steps.get(task, self.opening_steps)

    def control_for(self, kind: str) -> str:
        """The control mode of a task kind: the preset's, for every robot (the mobile TIAGo too)."""
        return self.control

    def make_task(self, name: str, **overrides):
        """The preset's version of a household task: control mode, item count, image size."""
        from recipes import experiment_control

        kind = dict(self.tasks)[name]
        return experiment_control.make_task(
            name,
            self.control_for(kind),
            n_items=self.task_items.get(name),
            image_size=self.image_size,
            palette=self.palette,
            fixed_fixtures=self.fixed_fixtures,
            subtask_where=name in self.subtask_where,
            distinct_colours=name in self.distinct_colours,
            wrist_camera=self.wrist_camera,
            **({"start_jitter": self.start_jitter} if self.start_jitter and kind in ("ME", "CE") else {}),
            **overrides,
        )

    def scaled(self, steps: float = 1.0, data: float = 1.0) -> Preset:
        """The same run with fewer steps / episodes (CI's shortened main job)."""
        s = lambda x, f, lo: max(lo, round(x * f))
        return dataclasses.replace(
            self,
            pretrain_steps=s(self.pretrain_steps, steps, 2),
            posttrain_steps=s(self.posttrain_steps, steps, 2),
            demos=s(self.demos, data, 2),
            task_demos={t: s(n, data, 2) for t, n in self.task_demos.items()},
            openings={t: s(n, data, 2) for t, n in self.openings.items()},
            wd_scenes={t: s(n, data, 2) for t, n in self.wd_scenes.items()},
            eval_episodes=s(self.eval_episodes, data, 2),
        )

    def overridden(self, assignments: Sequence[str]) -> Preset:
        """The preset with ``field=value`` assignments applied (`pi05 run --set`): ``posttrain_steps=2700``,
        ``model.patch_size=4``, ``task_weights={"items_in_drawer": 6}``. Values are JSON (a bare word is a
        string); a list becomes a tuple where the field holds one. The preset's own checks then run."""
        top: dict[str, Any] = {}
        model: dict[str, Any] = {}
        types = {f.name: f.type for f in dataclasses.fields(self)}
        fields = set(types)
        model_fields = {f.name for f in dataclasses.fields(self.model)}
        for a in assignments:
            key, sep, text = a.partition("=")
            key = key.strip()
            if not sep or not key:
                raise ValueError(f"preset override: expected field=value, got {a!r}")
            try:
                value = json.loads(text)
            except json.JSONDecodeError:
                value = text
            if key.startswith("model."):
                name = key.removeprefix("model.")
                if name not in model_fields:
                    raise ValueError(
                        f"preset override {a!r}: ModelSize has no field {name!r} "
                        f"(fields: {sorted(model_fields)})"
                    )
                model[name] = value
                continue
            if key not in fields or key == "model":
                raise ValueError(
                    f"preset override {a!r}: Preset has no field {key!r} (use model.<name> for the model; "
                    f"fields: {sorted(fields - {'model'})})"
                )
            if isinstance(value, list) and (
                isinstance(getattr(self, key), tuple) or "tuple" in str(types[key])
            ):
                value = tuple(tuple(v) if isinstance(v, list) else v for v in value)
            top[key] = value
        if model:
            top["model"] = dataclasses.replace(self.model, **model)
        return dataclasses.replace(self, **top)


_ALL = (
    ("dishes_in_sink", "ME"),
    ("language_following", "ME"),
    ("items_in_drawer", "CE"),
    ("laundry_in_basket", "MM"),
)
PRESETS = {
    # CPU, 2 cores, < 15 minutes: 32 px images in 4 px patches, a 2-layer model, short chunks.
    "tiny": Preset(
        name="tiny",
        tasks=_ALL,
        # Every task is evaluated; the mobile TIAGo (MM) has 12 demos, the drawer (CE) 64 (session 15:
        # 13-22 s more demo time than 12; README "main job" for what each task scores). The drawer's episodes
        # stop at 120 control steps (the expert needs at most 104), which keeps the run under 15 minutes.
        eval_tasks=tuple(t for t, _ in _ALL),
        eval_horizon={"items_in_drawer": 120},
        demos=12,
        task_demos={"dishes_in_sink": 64, "language_following": 64, "items_in_drawer": 64},
        # A from-scratch ViT needs many scenes to localise items (64 demo scenes: it memorises them):
        # 512 more scenes per Panda task recorded through the approach and grasp only, and fixture
        # colours fixed (items, layout and light still vary), see README "main job".
        palette="fixed",
        # ... and 256 laundry scenes recorded through the drive and the pick (64 control steps), and 128
        # drawer scenes through the opening (40 steps; session 19: the drawer's first runs above random
        # since session 15, with the cabinet fixed below).
        openings={
            "dishes_in_sink": 512,
            "language_following": 512,
            "laundry_in_basket": 256,
            "items_in_drawer": 128,
        },
        task_opening_steps={"laundry_in_basket": 64, "items_in_drawer": 40},
        opening_share=2.0,
        # The cabinet at the centre of its range in every scene (items, colours and light still vary):
        # the closed drawer's handle is hidden behind the cabinet's top from the base camera, and with
        # the scripted expert's subtasks the low level opened the drawer only with the cabinet fixed
        # (README "main job", session 19).
        fixed_fixtures=("cabinet",),
        # 4 px patches (session 17's default; 8 px before): an 8 px patch spans ~24 cm of the scene, room
        # for more than one item, and with it the low level picked the named item no more often than
        # chance; with 4 px it does in most picks (README "main job", sessions 16-17). The 2.3x
        # costlier step fits 15 minutes since the cross-entropy computes logits at targets only.
        model=ModelSize(vision_width=64, vision_depth=2, patch_size=4),
        # The base camera alone (session 14): half the ray casting and half the image tokens, so the
        # run fits 15 minutes; no state tokens in π0.5's prompts: with them the tiny model continues
        # the motion its state shows and does not look for the named item (README "main job").
        wrist_camera=False,
        proprio=False,
        # The drawer's prompts kept the state (sessions 15-17) while the base camera did not see the
        # cabinet; since session 18 it does, and without the state the default run passed four checks
        # (the drawer 0.01 ± 0.02), with it three (0.00): README "main job", session 18.
        proprio_tasks=(),
        weights={"ME": 4.0, "MM": 0.25, "CE": 0.25, "WD": 0.25, "VI": 0.25},
        # The drawer's sources (CE in pre-training, its HL frames in post-training, openings included) at
        # 2x their kinds' weight (~13 % of post-training; 4x with the openings: 24 %, and dishes and
        # language following fell to 0, session 19), the laundry's at 2x (with its openings: ~19 %).
        task_weights={"items_in_drawer": 2.0, "laundry_in_basket": 2.0},
        # 96 unseen scenes per task (32 until session 22): the CIs about half as wide, for ~1 more minute.
        eval_episodes=96,
        execute=2,  # closed loop: 2 of the 10 actions of each chunk run before the next call
        # Unrolled layers and 72 tokens: the CPU step is 1.6x faster than scanned at 96, and the time
        # goes to more post-training steps. Every Panda and HL example fits (at most 70 tokens); the
        # TIAGo's long prompt leaves some of its MM and VI chunks without FAST targets: they train the
        # flow loss only (counted per source: `fast_dropped_for_length` in each stage's summary).
        unroll=True,
        max_token_len=72,
        pretrain_steps=150,
        posttrain_steps=2700,  # 3 600 at 8 px patches (sessions 13-16)
        lr=1.5e-3,
        # The EMA of post-training's weights (session 22): against the last step's weights of the same
        # runs it raised 10 of 12 task scores over seeds 0-2 (mean +0.04 dishes, +0.04 drawer, +0.02
        # language following, 0.00 laundry) and passed the same checks (README "main job", session 22).
        ema_decay=0.99,
    ),
    # One GPU: 32 px images, a 6-layer width-256 model, many more demos and steps; the tiny preset's
    # lessons (session 23): fixed fixture colours, the cabinet fixed, cheap opening scenes for every
    # task, no state tokens in π0.5's prompts, the drawer's and laundry's sources at 2x, more of the
    # steps in post-training and the EMA of its weights. Unlike tiny, both cameras (the wrist camera
    # halved the tiny model's grasps on nothing, session 22; a GPU affords its tokens).
    "small": Preset(
        name="small",
        tasks=_ALL,
        eval_tasks=tuple(t for t, _ in _ALL),
        demos=256,
        palette="fixed",
        fixed_fixtures=("cabinet",),
        openings={
            "dishes_in_sink": 1024,
            "language_following": 1024,
            "laundry_in_basket": 512,
            "items_in_drawer": 256,
        },
        task_opening_steps={"laundry_in_basket": 64, "items_in_drawer": 40},
        opening_share=1.0,
        proprio=False,
        task_weights={"items_in_drawer": 2.0, "laundry_in_basket": 2.0},
        eval_episodes=64,
        image_size=32,
        model=ModelSize(
            width=256,
            depth=6,
            mlp_dim=1024,
            expert_width=128,
            expert_mlp_dim=512,
            heads=8,
            head_dim=32,
            vision_width=128,
            vision_depth=4,
            patch_size=4,
        ),
        max_token_len=96,
        state_bins=64,
        action_horizon=16,
        # 4 of each 16-step chunk run before the next call (session 10 ran 8: up to 32 cm open loop).
        execute=4,
        flow_steps=10,
        batch_size=64,
        # 4 000 + 8 000 steps (6 000 + 6 000 until session 22): π0 trains its expert for all of its
        # steps and was ahead on the drawer and the laundry (session 14); tiny pre-trains 150 of 2 850.
        pretrain_steps=4000,
        posttrain_steps=8000,
        lr=3e-4,
        ema_decay=0.99,
        # No image augmentation (session 11; sessions 8-10 used openpi's): the simulated cameras are
        # fixed, items must be found to within the 4 cm grasp assist at 32 px (1 px ~ 3 cm), and the
        # recipe's crop / rotation moves pixels by up to ~1.4 px and its colour jitter blurs the colours
        # that the prompts name. The tiny preset never augmented.
        augment=False,
        save_every=500,  # a device call resumes from the last checkpoint: ~70 s of steps at most are lost
    ),
    "base": Preset(
        name="base",
        tasks=_ALL,
        eval_tasks=tuple(t for t, _ in _ALL),
        demos=1024,
        eval_episodes=128,
        image_size=64,
        model=ModelSize(
            width=512,
            depth=12,
            mlp_dim=2048,
            expert_width=256,
            expert_mlp_dim=1024,
            heads=8,
            head_dim=64,
            vision_width=256,
            vision_depth=8,
            patch_size=8,
        ),
        max_token_len=128,
        state_bins=128,
        action_horizon=16,
        execute=8,
        flow_steps=10,
        batch_size=128,
        pretrain_steps=20000,
        posttrain_steps=20000,
        lr=2e-4,
        augment=True,
        dtype="bfloat16",
        save_every=2000,
    ),
}


def preset(name: str) -> Preset:
    if name not in PRESETS:
        raise ValueError(f"preset: expected one of {sorted(PRESETS)}, got {name!r}")
    return PRESETS[name]
