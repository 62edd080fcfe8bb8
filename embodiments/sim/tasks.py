"""Household tasks as pure `reset(key) -> State` / `step(State, action) -> State` over MJX data.

Notable features / deviations:
- Grasping is a kinematic attach: when the gripper is commanded closed while its fingers are still
  open enough to hold something and the `grasp` site is within reach of an item (4 cm of a rigid
  item's centre in xy; anywhere over a cloth item's footprint), the item follows
  the site (its free-joint pose is overwritten after every physics step, velocity zeroed) until the
  gripper is commanded open. The drawer handle works the same way: while held, the drawer's
  position servo tracks the hand along the slide axis. No finger contact physics is involved.
- Actions are absolute joint targets (arm, torso), body-frame base velocity (mobile robot) and a
  gripper command in [0, 1] (1 = closed); layout: [base 3][torso 1][arm][gripper 1] (what exists).
  NaN actions never enter the physics: they are replaced by "hold the current state" and counted
  in `State.nan_actions`, which the evaluator turns into an error.
- Rubrics score points like the paper's (for example +1 per item picked, +1 per item in the sink);
  `rubric(state)` returns points, max points, success and language following.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray
from mujoco import mjx

from embodiments.sim import render, robots, scene

# Scenes per group of `Task.observe_batch` on the CPU (2 and 4 were fastest for 64 scenes of 32 px).
CPU_OBSERVE_GROUP = 4
# Where each movable fixture's body is placed per scene: uniform (x, y) ranges in metres.
FIXTURE_RANGES = {"sink": ((0.5, 0.6), (-0.42, -0.33)), "cabinet": ((0.55, 0.65), (0.33, 0.42))}


def check_fixture_names(names, field: str) -> None:
    """Raises a ValueError naming `field` when `names` holds a fixture without a `FIXTURE_RANGES` entry."""
    bad = sorted(set(names) - set(FIXTURE_RANGES))
    if bad:
        raise ValueError(f"{field}: expected names among {sorted(FIXTURE_RANGES)}, got {bad}")


def lenient(fn):
    """MJX is not written for strict dtype / rank promotion (which our tests switch on)."""

    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        with jax.numpy_dtype_promotion("standard"), jax.numpy_rank_promotion("allow"):
            return fn(*args, **kwargs)

    return wrapped


@dataclasses.dataclass(frozen=True, kw_only=True)
class TaskConfig:
    """A task: scene, item categories (in-distribution and OOD), horizon and control rate."""

    name: str
    scene: scene.SceneConfig
    categories: tuple[str, ...]
    ood_categories: tuple[str, ...]
    horizon: int  # control steps per episode
    control_hz: float | None = None  # None: the robot's registry record rate (Panda 15 Hz, TIAGo 20 Hz)
    image_size: int = 32
    split: str = "train"
    distinct_items: bool = False
    # Every item a different colour: at 32 px an item is a few pixels, so its colour is what can tell it
    # apart; a category alone (cup vs bowl) is a shape of 2-3 pixels.
    distinct_colours: bool = False
    # "random": every fixture (counter, sink, walls, ...) gets a random tint per scene (domain
    # randomisation); "fixed": fixtures keep the scene's default colours, items and light still vary.
    palette: str = "random"
    # Fixtures ("sink", "cabinet") that sit at the centre of their placement range in every scene
    # instead of a sampled spot (items, colours and light still vary): the drawer's handle is hidden
    # behind the cabinet's top from the base camera, so a policy that cannot see it must know where it is.
    fixed_fixtures: tuple[str, ...] = ()
    # Pick subtasks also say where the item is ("pick up the red cup back left": the counter slot's row
    # and column, `experts.where_words`), so the high level grounds the named item in text and the low
    # level goes to a named place (the subtask as a spatial step, as embodied chain-of-thought does).
    subtask_where: bool = False
    # The arm starts at its home joints plus uniform noise of this many radians per joint (0: always
    # home). With one start pose the hand's position alone tells a policy which way a demo is heading
    # (a straight line from home to the item), so it can copy the state instead of looking.
    start_jitter: float = 0.0
    # Render the wrist camera too (the robot's two cameras); False: the base (fixed / head) camera
    # only, half the ray casting, and `Task.cameras` lists that one.
    wrist_camera: bool = True

    def __post_init__(self):
        if self.palette not in ("random", "fixed"):
            raise ValueError(f"TaskConfig.palette: expected 'random' or 'fixed', got {self.palette!r}")
        check_fixture_names(self.fixed_fixtures, "TaskConfig.fixed_fixtures")
        if self.split not in scene.SPLITS:
            raise ValueError(f"TaskConfig.split: expected one of {sorted(scene.SPLITS)}, got {self.split!r}")
        if self.horizon < 1:
            raise ValueError(f"TaskConfig.horizon: expected >= 1, got {self.horizon}")
        if not 0.0 <= self.start_jitter <= 0.5:
            raise ValueError(f"TaskConfig.start_jitter: expected 0-0.5 rad, got {self.start_jitter}")


@dataclasses.dataclass(frozen=True, kw_only=True)
class State:
    """One episode's full state (vmap adds a leading batch axis to every field)."""

    data: mjx.Data
    layout: scene.Layout
    held: Int[Array, ""]  # item index attached to the hand, -1 for none
    held_offset: Float[Array, "3"]
    handle_held: Bool[Array, ""]
    handle_offset: Float[Array, ""]
    drawer_target: Float[Array, ""]
    picked: Bool[Array, " n"]
    first_picked: Int[Array, ""]
    opened: Bool[Array, ""]
    target: Int[Array, ""]  # the named item (language following) or 0
    t: Int[Array, ""]
    nan_actions: Int[Array, ""]
    # Grasps on nothing: control steps at which the gripper is commanded closed from (nearly) fully
    # open fingers with no item and no drawer handle within reach (all of them / before the first pick).
    missed_grasps: Int[Array, ""]
    missed_before_pick: Int[Array, ""]


jax.tree_util.register_dataclass(State)


class Task:
    """Base class: the shared physics, grasp assist, observation and helpers; subclasses place items
    (`_place`), score (`_points`) and write prompts."""

    max_points: int

    def __init__(self, config: TaskConfig):
        self.config = config
        self.robot = robots.ROBOTS[config.scene.robot]
        self.mj_model = scene.build(config.scene)
        self.model = mjx.put_model(self.mj_model)
        m, r = self.mj_model, self.robot
        self.n_items = config.scene.n_items
        dt = m.opt.timestep
        hz = r.control_hz if config.control_hz is None else config.control_hz
        # The robot's timestep divides its own rate exactly; another rate is rounded to whole steps.
        self.substeps = r.substeps if config.control_hz is None else max(1, round(1.0 / (hz * dt)))
        self.control_hz = 1.0 / (self.substeps * dt)
        self.site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "grasp")
        self.site_body = int(m.site_bodyid[self.site])
        jid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)
        aid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, n)
        bid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n)
        shown = (r.base_camera, r.wrist_camera) if config.wrist_camera else (r.base_camera,)
        self.cams = {c: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, c) for c in shown}
        arm = ([r.torso_joint] if r.torso_joint else []) + list(r.arm_joints)
        self.arm_qadr = np.array([m.jnt_qposadr[jid(j)] for j in arm])
        self.arm_dadr = np.array([m.jnt_dofadr[jid(j)] for j in arm])
        self.arm_act = np.array([aid(j) for j in arm])
        self.finger_qadr = np.array([m.jnt_qposadr[jid(j)] for j in r.gripper_joints])
        self.finger_act = np.array([aid(j) for j in r.gripper_joints])
        self.base_act = (
            np.array([aid(j) for j in ("base_x", "base_y", "base_yaw")]) if r.holonomic_base else None
        )
        self.base_dadr = (
            np.array([m.jnt_dofadr[jid(j)] for j in ("base_x", "base_y", "base_yaw")])
            if r.holonomic_base
            else None
        )
        self.base_qadr = (
            np.array([m.jnt_qposadr[jid(j)] for j in ("base_x", "base_y", "base_yaw")])
            if r.holonomic_base
            else None
        )
        self.fixed_act = [(aid(j), v) for j, v in r.fixed_joints]
        # ... and their positions at reset: the head starts at its held tilt, not level (the first
        # frames of the head camera then see the floor, as every later one does).
        self.fixed_qadr = np.array([m.jnt_qposadr[jid(j)] for j, _ in r.fixed_joints], np.int32)
        self.fixed_q = np.array([v for _, v in r.fixed_joints], np.float32)
        self.arm_range = m.jnt_range[[jid(j) for j in arm]].astype(np.float32)
        self.home = np.asarray(r.home, np.float32)
        self.item_qadr = np.array([m.jnt_qposadr[jid(f"item{i}")] for i in range(self.n_items)])
        self.item_dadr = np.array([m.jnt_dofadr[jid(f"item{i}")] for i in range(self.n_items)])
        self.item_geom = np.array(
            [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"item{i}") for i in range(self.n_items)]
        )
        self.item_body = np.array([bid(f"item{i}") for i in range(self.n_items)])
        self.fixture_body = {
            n: bid(n) for n in ("sink", "cabinet", "drawer", "basket", "counter") if bid(n) >= 0
        }
        self.drawer = config.scene.drawer
        if self.drawer:
            self.drawer_qadr = int(m.jnt_qposadr[jid("drawer_slide")])
            self.drawer_act = aid("drawer_servo")
            self.handle_site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "handle")
        cats = scene.category_ids(config.categories, config.ood_categories)
        self.allowed = jnp.asarray(cats[scene.SPLITS[config.split][2]])
        self.descriptions = [f"{c} {cat.name}" for c, _ in scene.COLOURS for cat in scene.CATEGORIES]

    # ----- shapes -----------------------------------------------------------------------------
    @property
    def action_dim(self) -> int:
        return self.robot.action_dim

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(self.cams)

    # ----- reset ------------------------------------------------------------------------------
    def _fixtures(self, key: PRNGKeyArray, body_pos: Array) -> Array:
        """Per-scene fixture placement (`FIXTURE_RANGES`; `TaskConfig.fixed_fixtures` at the centre)."""
        k = jax.random.split(key, 2 * len(FIXTURE_RANGES))
        for i, (name, ranges) in enumerate(FIXTURE_RANGES.items()):
            if name not in self.fixture_body:
                continue
            fixed = name in self.config.fixed_fixtures
            xy = [
                (lo + hi) / 2 if fixed else jax.random.uniform(k[2 * i + j], (), minval=lo, maxval=hi)
                for j, (lo, hi) in enumerate(ranges)
            ]
            body_pos = body_pos.at[self.fixture_body[name], :2].set(jnp.asarray(xy, jnp.float32))
        return body_pos

    def _layout(self, key: PRNGKeyArray) -> tuple[scene.Layout, PRNGKeyArray]:
        m = self.model
        k_scene, k_items = scene.scene_key(key, self.config.split)
        k_fix, k_pal, k_light = jax.random.split(k_scene, 3)
        k_cat, k_rest = jax.random.split(k_items)
        body_pos = self._fixtures(k_fix, m.body_pos)
        cat, col, scale = scene.sample_items(
            k_cat, self.n_items, self.allowed, self.config.distinct_items, self.config.distinct_colours
        )
        size = m.geom_size.at[self.item_geom].set(jnp.asarray(scene.CATEGORY_HALF)[cat] * scale[:, None])
        rgba = m.geom_rgba.at[self.item_geom, :3].set(jnp.asarray(scene.COLOUR_RGB)[col])
        # Fixture palette per scene: every non-item, non-robot geom gets a tinted random colour.
        tint = jax.random.uniform(k_pal, (m.ngeom, 3), minval=0.35, maxval=0.95)
        fixture = np.array([self.mj_model.geom_contype[g] == 1 for g in range(m.ngeom)])
        fixture[self.item_geom] = False
        if self.config.palette == "random":
            rgba = rgba.at[:, :3].set(jnp.where(jnp.asarray(fixture)[:, None], tint, rgba[:, :3]))
        light = jnp.array([0.3, -0.2, 1.0]) + jax.random.uniform(k_light, (3,), minval=-0.3, maxval=0.3)
        layout = scene.Layout(
            body_pos=body_pos,
            geom_size=size,
            geom_rgba=rgba,
            item_category=cat,
            item_colour=col,
            light=light / jnp.linalg.norm(light),
        )
        return layout, k_rest

    def model_for(self, layout: scene.Layout) -> mjx.Model:
        """The MJX model with this episode's fixture positions, sizes and colours."""
        return self.model.replace(
            body_pos=layout.body_pos, geom_size=layout.geom_size, geom_rgba=layout.geom_rgba
        )

    def _place(self, key: PRNGKeyArray, layout: scene.Layout) -> tuple[Array, Array]:
        """Item xyz [n, 3] and the named target index; subclasses implement."""
        raise NotImplementedError

    @lenient
    def initial(self, key: PRNGKeyArray) -> tuple[scene.Layout, Array, Array]:
        """Layout, initial qpos and named target of the episode of `key` (no physics)."""
        layout, k_place = self._layout(key)
        item_xyz, target = self._place(k_place, layout)
        qpos = self.model.qpos0
        home = jnp.asarray(self.home, jnp.float32)
        if self.config.start_jitter > 0:
            j = self.config.start_jitter
            home = home + jax.random.uniform(jax.random.fold_in(k_place, 11), home.shape, minval=-j, maxval=j)
            home = jnp.clip(home, self.arm_range[:, 0], self.arm_range[:, 1])  # within the joint limits
        qpos = qpos.at[self.arm_qadr].set(home)
        qpos = qpos.at[self.finger_qadr].set(self.robot.gripper_open)
        if len(self.fixed_qadr):
            qpos = qpos.at[self.fixed_qadr].set(self.fixed_q)
        yaw = jax.random.uniform(jax.random.fold_in(k_place, 7), (self.n_items,), minval=-0.5, maxval=0.5)
        quat = jnp.stack([jnp.cos(yaw / 2), 0 * yaw, 0 * yaw, jnp.sin(yaw / 2)], -1)
        for i in range(self.n_items):
            qpos = qpos.at[self.item_qadr[i] : self.item_qadr[i] + 7].set(
                jnp.concatenate([item_xyz[i], quat[i]])
            )
        return layout, qpos, jnp.asarray(target, jnp.int32)

    @lenient
    def initial_state(self, data, layout: scene.Layout, target: Array) -> State:
        f32 = lambda x: jnp.asarray(x, jnp.float32)
        return State(
            data=data,
            layout=layout,
            held=jnp.asarray(-1, jnp.int32),
            held_offset=jnp.zeros(3),
            handle_held=jnp.asarray(False),
            handle_offset=f32(0.0),
            drawer_target=f32(0.0),
            picked=jnp.zeros(self.n_items, bool),
            first_picked=jnp.asarray(-1, jnp.int32),
            opened=jnp.asarray(False),
            target=target,
            t=jnp.asarray(0, jnp.int32),
            nan_actions=jnp.asarray(0, jnp.int32),
            missed_grasps=jnp.asarray(0, jnp.int32),
            missed_before_pick=jnp.asarray(0, jnp.int32),
        )

    @lenient
    def reset_ctrl(self, d) -> Array:
        return self._ctrl(d, self.hold_action(d), jnp.zeros(()), False)

    @lenient
    def reset(self, key: PRNGKeyArray) -> State:
        """A new episode from a key (same key, same episode)."""
        layout, qpos, target = self.initial(key)
        m = self.model_for(layout)
        d = mjx.make_data(m).replace(qpos=qpos)
        d = mjx.forward(m, d.replace(ctrl=self.reset_ctrl(d)))
        return self.initial_state(d, layout, target)

    # ----- step -------------------------------------------------------------------------------
    @lenient
    def hold_action(self, d: mjx.Data) -> Float[Array, " a"]:
        """The action that keeps the robot where it is (used in place of NaN actions)."""
        parts = [jnp.zeros(3)] if self.robot.holonomic_base else []
        parts.append(d.qpos[self.arm_qadr])
        parts.append(1.0 - d.qpos[self.finger_qadr[:1]] / self.robot.gripper_open)
        return jnp.concatenate(parts)

    def _ctrl(self, d: mjx.Data, action: Array, drawer_target: Array, drawer: bool) -> Array:
        r = self.robot
        ctrl = d.ctrl
        i = 0
        if r.holonomic_base:
            lim = jnp.array(
                [r.max_linear, r.max_linear, r.max_angular]
            )  # the sim's clip (>= the record's limits)
            v = jnp.clip(action[:3], -lim, lim)
            yaw = d.qpos[self.base_qadr[2]]
            c, s = jnp.cos(yaw), jnp.sin(yaw)
            ctrl = ctrl.at[self.base_act].set(jnp.stack([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]]))
            i = 3
        n = len(self.arm_act)
        arm = jnp.clip(action[i : i + n], self.arm_range[:, 0], self.arm_range[:, 1])
        ctrl = ctrl.at[self.arm_act].set(arm)
        grip = jnp.clip(action[i + n], 0.0, 1.0)
        ctrl = ctrl.at[self.finger_act].set((1.0 - grip) * r.gripper_open)
        for a, v in self.fixed_act:
            ctrl = ctrl.at[a].set(v)
        if drawer:
            ctrl = ctrl.at[self.drawer_act].set(drawer_target)
        return ctrl

    @lenient
    def decide(self, state: State, action: Float[Array, " a"]) -> tuple[State, Array]:
        """Everything of a control step but the physics: NaN guard, grasp assist, drawer, ctrl."""
        if action.shape != (self.action_dim,):
            raise ValueError(f"action: expected shape ({self.action_dim},), got {action.shape}")
        d = state.data
        bad = ~jnp.all(jnp.isfinite(action))
        action = jnp.where(bad, self.hold_action(d), jnp.nan_to_num(action))
        closed = action[-1] > 0.5
        site = d.site_xpos[self.site]
        can_grab = d.qpos[self.finger_qadr[0]] > 0.25 * self.robot.gripper_open
        items = d.xpos[self.item_body]
        half = state.layout.geom_size[self.item_geom]
        rel = site - items
        # Cloth is grabbed anywhere over its footprint (+1 cm, in the item's frame); a rigid item
        # within 4 cm (xy) of its centre.
        quat = d.qpos[self.item_qadr[:, None] + np.arange(3, 7)]  # items turn about z only
        yaw = 2.0 * jnp.arctan2(quat[:, 3], quat[:, 0])
        c, s = jnp.cos(yaw), jnp.sin(yaw)
        local = jnp.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]], -1)
        cloth = jnp.asarray(scene.CLOTH)[state.layout.item_category]
        over = jnp.all(jnp.abs(local) < half[:, :2] + 0.01, axis=-1)
        near_xy = (jnp.linalg.norm(rel[:, :2], axis=-1) < 0.04) | (cloth & over)
        near = near_xy & (rel[:, 2] > -0.03) & (rel[:, 2] < half[:, 2] + 0.025)
        dist = jnp.where(near, jnp.linalg.norm(rel, axis=-1), jnp.inf)
        cand = jnp.argmin(dist).astype(jnp.int32)
        free_hand = (state.held < 0) & ~state.handle_held
        grab = free_hand & closed & can_grab & jnp.any(near)
        held = jnp.where(~closed, -1, jnp.where(grab, cand, state.held))
        held_offset = jnp.where(grab, items[cand] - site, state.held_offset)
        picked = state.picked | (jnp.arange(self.n_items) == held)
        first = jnp.where((state.first_picked < 0) & grab, cand, state.first_picked)
        handle_held, handle_offset, drawer_target = (
            state.handle_held,
            state.handle_offset,
            state.drawer_target,
        )
        hgrab = jnp.asarray(False)
        if self.drawer:
            q = d.qpos[self.drawer_qadr]
            hgrab = free_hand & ~grab & closed & can_grab
            hgrab &= jnp.linalg.norm(d.site_xpos[self.handle_site] - site) < 0.045
            handle_offset = jnp.where(hgrab, q + site[0], handle_offset)
            handle_held = closed & (handle_held | hgrab)
            target = jnp.clip(handle_offset - site[0], 0.0, scene.DRAWER_TRAVEL)
            drawer_target = jnp.where(handle_held, target, drawer_target)
        # A grasp attempt starts where the command turns closed on (nearly) fully open fingers: one
        # control step closes them past that, so each attempt counts once.
        attempt = free_hand & closed & (d.qpos[self.finger_qadr[0]] > 0.9 * self.robot.gripper_open)
        missed = (attempt & ~grab & ~hgrab).astype(jnp.int32)
        state = dataclasses.replace(
            state,
            held=held.astype(jnp.int32),
            held_offset=held_offset,
            handle_held=handle_held,
            handle_offset=handle_offset,
            drawer_target=drawer_target,
            picked=picked,
            first_picked=first.astype(jnp.int32),
            nan_actions=state.nan_actions + bad.astype(jnp.int32),
            missed_grasps=state.missed_grasps + missed,
            missed_before_pick=state.missed_before_pick + missed * (state.first_picked < 0),
        )
        return state, self._ctrl(d, action, drawer_target, self.drawer)

    @lenient
    def finish(self, state: State) -> State:
        """Bookkeeping after the physics of a control step."""
        opened = state.opened
        if self.drawer:
            opened = opened | (state.data.qpos[self.drawer_qadr] > 0.7 * scene.DRAWER_TRAVEL)
        return dataclasses.replace(state, opened=opened, t=state.t + 1)

    @lenient
    def step(self, state: State, action: Float[Array, " a"]) -> State:
        """One control step (`substeps` MJX physics steps) under `action`."""
        state, ctrl = self.decide(state, action)
        m = self.model_for(state.layout)
        held, offset = state.held, state.held_offset

        def substep(d, _):
            d = mjx.step(m, d)
            p = d.site_xpos[self.site] + offset
            adr = jnp.asarray(self.item_qadr)[jnp.maximum(held, 0)]
            dadr = jnp.asarray(self.item_dadr)[jnp.maximum(held, 0)]
            qpos = jnp.where(held >= 0, jax.lax.dynamic_update_slice(d.qpos, p, (adr,)), d.qpos)
            qvel = jnp.where(held >= 0, jax.lax.dynamic_update_slice(d.qvel, jnp.zeros(6), (dadr,)), d.qvel)
            return d.replace(qpos=qpos, qvel=qvel), None

        d, _ = jax.lax.scan(substep, state.data.replace(ctrl=ctrl), None, length=self.substeps)
        return self.finish(dataclasses.replace(state, data=d))

    # ----- observation ------------------------------------------------------------------------
    @lenient
    def proprio(self, state: State) -> Float[Array, " s"]:
        """Robot state in the action layout (base velocity in the body frame for mobile robots)."""
        d = state.data
        parts = []
        if self.robot.holonomic_base:
            v = d.qvel[self.base_dadr]
            yaw = d.qpos[self.base_qadr[2]]
            c, s = jnp.cos(yaw), jnp.sin(yaw)
            parts.append(jnp.stack([c * v[0] + s * v[1], -s * v[0] + c * v[1], v[2]]))
        parts.append(d.qpos[self.arm_qadr])
        parts.append(1.0 - d.qpos[self.finger_qadr[:1]] / self.robot.gripper_open)
        return jnp.concatenate(parts)

    @lenient
    def images(self, state: State) -> dict[str, Float[Array, "h w 3"]]:
        """Per-camera RGB in [-1, 1] (pi05.Observation's convention), ray cast."""
        m = self.model_for(state.layout)
        size = self.config.image_size
        out = {}
        for name, cid in self.cams.items():
            fovy = float(self.mj_model.cam_fovy[cid])
            img = render.ray_image(m, state.data, state.layout.geom_rgba, cid, fovy, size, state.layout.light)
            out[name] = img * 2.0 - 1.0
        return out

    @lenient
    def observe(self, state: State) -> dict:
        return {"images": self.images(state), "state": self.proprio(state)}

    def observe_batch(self, state: State) -> dict:
        """`observe` of a batch of states (leading axis). On an accelerator a `vmap`; on the CPU a
        `lax.map` over groups of `CPU_OBSERVE_GROUP` scenes, whose ray-cast temporaries ([rays, geoms]
        per scene) stay in cache: about 2x faster than one `vmap` over 64 scenes on 2 cores, and
        bit-equal (tests/sim/test_tasks.py)."""
        n = jax.tree.leaves(state)[0].shape[0]
        if jax.default_backend() != "cpu" or n <= CPU_OBSERVE_GROUP:  # one group: a plain vmap
            return jax.vmap(self.observe)(state)
        return jax.lax.map(self.observe, state, batch_size=CPU_OBSERVE_GROUP)

    # ----- rubric -----------------------------------------------------------------------------
    def item_pos(self, state: State) -> Float[Array, "n 3"]:
        return state.data.xpos[self.item_body]

    def in_container(self, state: State, body: str, half_xy, height: float) -> Bool[Array, " n"]:
        c = state.data.xpos[self.fixture_body[body]]
        p = self.item_pos(state)
        inside = jnp.all(jnp.abs(p[:, :2] - c[:2]) < jnp.asarray(half_xy, jnp.float32), axis=-1)
        inside &= (p[:, 2] > c[2] - 0.02) & (p[:, 2] < c[2] + height)
        return inside & (jnp.arange(self.n_items) != state.held)

    def _points(self, state: State) -> tuple[Array, Array, Array]:
        """(points, success, followed); subclasses implement."""
        raise NotImplementedError

    @lenient
    def rubric(self, state: State) -> dict[str, Array]:
        points, success, follow = self._points(state)
        return {
            "points": points.astype(jnp.float32),
            "max_points": jnp.asarray(self.max_points, jnp.float32),
            "success": success,
            "follow": follow,
            "picked": state.first_picked >= 0,  # any item picked up (the first pick decides "follow")
            "missed_grasps": state.missed_grasps,
            "missed_before_pick": state.missed_before_pick,
        }

    # ----- text -------------------------------------------------------------------------------
    def describe(self, category: int, colour: int) -> str:
        return f"{scene.COLOURS[int(colour)][0]} {scene.CATEGORIES[int(category)].name}"

    def prompt(self, layout: scene.Layout, target: int) -> str:
        """The task instruction of one episode (host side; `layout` fields as numpy)."""
        raise NotImplementedError


SLOT_X = (0.36, 0.48, 0.6)  # the counter slots' rows (base frame, m): nearest the robot first
SLOT_Y = (-0.14, -0.01, 0.12)  # and columns: the robot's right first


@functools.cache
def _slots() -> np.ndarray:
    """The 3 x 3 counter slots' xy (base frame)."""
    xs, ys = np.array(SLOT_X), np.array(SLOT_Y)
    return np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2).astype(np.float32)


def counter_positions(task: Task, key: PRNGKeyArray, layout: scene.Layout) -> Array:
    """Distinct jittered counter slots for the items, resting on the counter top."""
    k_perm, k_jit = jax.random.split(key)
    slots = jnp.asarray(_slots())[jax.random.permutation(k_perm, _slots().shape[0])[: task.n_items]]
    xy = slots + jax.random.uniform(k_jit, slots.shape, minval=-0.015, maxval=0.015)
    z = task.config.scene.counter_height + layout.geom_size[task.item_geom, 2] + 0.002
    return jnp.concatenate([xy, z[:, None]], -1)
