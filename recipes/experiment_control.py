"""End-effector control for the main job's tasks (the Panda's and the mobile TIAGo's), and the demos /
baselines that go with it.

Why: with joint targets a tiny model must learn the Panda's inverse kinematics from 32 px images and
a coarsely binned joint state, and in the measured runs it reached within 2 cm (xy) of the items
but stayed 4-40 cm too high: the hand's height is a function of seven joints. In end-effector
control the state is the grasp site's position (its height is read directly) and the action is the
site's target position (absolute, world frame) plus the gripper; every control step the simulator
moves towards it with the scripted experts' damped least-squares step (`experts.ik`: at most 4 cm,
grasp axis down, null space towards the home posture), so the same expert, acting in targets
(`experts.expert(cartesian=True)`), replays its joint-space demos exactly. A target is constant
while the hand travels to it (the item's position, the point above the sink), which per-step
Cartesian steps are not (measured: per-step steps did not help, see the README). The TIAGo's arm
works the same way in its base frame, with its base velocity in front (session 10: its laundry task
first beat random with it).

- `make_task(name, control, ...)`: the household task, as is (``joint``) or end-effector controlled
  (``ee``: action ``[x, y, z, gripper]``, the grasp site's target; state ``[x, y, z, gripper]`` of
  the grasp site, both in the robot base frame, which is the world frame of the static Panda; the
  mobile TIAGo's action and state put its body-frame base velocity first,
  ``[vx, vy, yaw rate, x, y, z, gripper]``, and its targets move with the base);
- `generate_demos`: scripted-expert episodes in the task's control mode; for `language_following`
  the training demos name a uniformly random item (the eval scenes name the farthest one: a model
  that learnt "take the farthest" from the demos would follow by a shortcut, not by the prompt);
- `random_policy` / `expert_policy` in the task's control mode.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from embodiments.sim import demos, experts, household
from embodiments.sim.tasks import State, Task, lenient

CONTROLS = ("joint", "ee")
# The control mode names of `embodiments.spec.CONTROL_MODES` (what episode files record) per CONTROLS.
EPISODE_CONTROL_MODE = {"joint": "joint", "ee": "end_effector"}
# Tasks whose training demos name a uniformly random item (`generate_demos`; their eval scenes name the
# farthest one).
RANDOM_TARGET_TASKS = ("language_following",)
# The box the Panda's grasp site visits in the demos (1 % / 99 % quantiles, rounded out): counter,
# sink and drawer; the random policy's targets are uniform in it.
WORKSPACE = ((0.25, -0.5, 0.4), (0.7, 0.5, 0.95))
# The same for the TIAGo's grasp site in its base frame (floor to the home posture's height); its
# base velocities are drawn within `recipes.evaluate.RANDOM_BASE`, as in joint control.
MOBILE_WORKSPACE = ((0.15, -0.2, 0.0), (0.5, 0.2, 0.75))


class _EndEffector:
    """Mixin over a static-arm task: grasp-site targets in, grasp-site position out."""

    control = "ee"

    @property
    def action_dim(self) -> int:
        return 4

    @lenient
    def decide(self, state: State, action: Float[Array, " a"]):
        if action.shape != (4,):
            raise ValueError(f"action: expected shape (4,) (x, y, z, gripper), got {action.shape}")
        # NaN targets give NaN joint targets, which the base class holds and counts.
        joints = experts.ik(self, state, action[:3])  # type: ignore[arg-type]
        return self.joint_view.decide(state, jnp.concatenate([joints, action[3:]]))  # type: ignore[attr-defined]

    @lenient
    def proprio(self, state: State) -> Float[Array, " s"]:
        d = state.data
        grip = 1.0 - d.qpos[self.finger_qadr[:1]] / self.robot.gripper_open  # type: ignore[attr-defined]
        return jnp.concatenate([d.site_xpos[self.site], grip])  # type: ignore[attr-defined]


class _MobileEndEffector:
    """Mixin over a mobile-manipulator task: body-frame base velocity and grasp-site targets in the
    robot's base frame in (`[vx, vy, yaw rate, x, y, z, gripper]`); the base velocity and the grasp
    site in the base frame out (same layout). A base-frame target moves with the robot: the hand holds
    its place on the robot while it drives."""

    control = "ee"

    @property
    def action_dim(self) -> int:
        return 7

    @lenient
    def decide(self, state: State, action: Float[Array, " a"]):
        if action.shape != (7,):
            raise ValueError(
                f"action: expected shape (7,) (vx, vy, yaw rate, x, y, z, gripper), got {action.shape}"
            )
        target = experts.to_world(self, state, action[3:6])  # type: ignore[arg-type]
        joints = experts.ik(self, state, target)  # type: ignore[arg-type]
        return self.joint_view.decide(  # type: ignore[attr-defined]
            state, jnp.concatenate([action[:3], joints, action[6:]])
        )

    @lenient
    def proprio(self, state: State) -> Float[Array, " s"]:
        joint = self.joint_view.proprio(state)  # type: ignore[attr-defined]
        site = experts.to_base(self, state, state.data.site_xpos[self.site])  # type: ignore[attr-defined]
        return jnp.concatenate([joint[:3], site, joint[-1:]])


def make_task(name: str, control: str = "joint", *, n_items: int | None = None, **overrides) -> Task:
    """`household.make(name, **overrides)`, end-effector controlled when `control == "ee"`;
    `n_items` replaces the scene's item count (a simpler scene)."""
    if control not in CONTROLS:
        raise ValueError(f"control: expected one of {CONTROLS}, got {control!r}")
    if n_items is not None:
        scene_cfg = household.config(name).scene
        overrides["scene"] = dataclasses.replace(scene_cfg, n_items=n_items)
    task = household.make(name, **overrides)
    if control == "joint":
        return task
    mixin = _MobileEndEffector if task.robot.holonomic_base else _EndEffector
    cls = type(f"EndEffector{type(task).__name__}", (mixin, type(task)), {})
    ee = cls.__new__(cls)
    ee.__dict__ = task.__dict__
    # The joint-controlled task sharing the same models and fields: its `decide` (grasp assist,
    # NaN guard, ctrl) takes the joint targets that the Cartesian step was turned into.
    ee.joint_view = task
    return ee


def control_of(task: Task) -> str:
    return getattr(task, "control", "joint")


def relative_dims(action_dim: int, holonomic: bool, control: str = "joint") -> np.ndarray:
    """Mask of the action dims trained relative to the chunk's first state (openpi's DeltaActions):
    the joint targets (not base velocities, not the gripper); none in ``ee`` control, whose
    targets are absolute positions in the base frame (an item does not move with the hand)."""
    m = np.zeros(action_dim, bool)
    if control == "ee":
        return m
    m[:-1] = True
    if holonomic:
        m[:3] = False
    return m


def hand_noise(task: Task, n: int, scale: float, *, seed: int, rho: float = 0.8):
    """A `demos.rollout` perturbation for the end-effector Panda: temporally correlated noise on the
    executed hand target (an AR(1) process per episode, correlation `rho` per control step, stationary
    std s per axis with s drawn uniform in [0, `scale`] m per episode, so some demos stay nearly clean),
    never on the gripper. It fades out as the expert's target comes near the hand (none within 2 cm,
    all of it from 10 cm): the transit wanders off the expert's path, the final approach and the grasp
    stay as precise as the expert's (whose grasp needs the hand within 1.2 cm)."""
    if control_of(task) != "ee" or task.robot.holonomic_base:
        raise ValueError(
            f"hand noise: expected an end-effector controlled static arm, got {task.config.name!r} "
            f"({control_of(task)} control, {task.robot.name})"
        )
    if not scale >= 0:
        raise ValueError(f"hand noise: expected a scale >= 0 (m), got {scale}")
    rng = np.random.default_rng(seed)
    std = rng.uniform(0.0, scale, (n, 1))
    noise = std * rng.normal(size=(n, 3))  # the process starts in its stationary distribution

    def perturb(t: int, actions: np.ndarray, state: State) -> np.ndarray:
        nonlocal noise
        if t:
            noise = rho * noise + np.sqrt(1.0 - rho**2) * std * rng.normal(size=(n, 3))
        site = np.asarray(state.data.site_xpos)[:, task.site]
        far = np.linalg.norm(actions[:, :3] - site, axis=1, keepdims=True)
        out = np.array(actions, copy=True)
        out[:, :3] += np.clip((far - 0.02) / 0.08, 0.0, 1.0) * noise
        return out

    return perturb


def generate_demos(
    task: Task,
    n: int,
    *,
    seed: int,
    random_target: bool | None = None,
    target_repeats: int = 1,
    noise: float = 0.0,
) -> tuple[list[dict], State]:
    """`n` scripted-expert episodes (numpy dicts as `embodiments.sim.demos.generate`) in the task's
    control mode, and the initial states. `random_target` (default: for `language_following` on the
    train split) names a uniformly random item instead of the farthest. `target_repeats` (random
    targets only) records each of `n` scenes that many times, each naming a different item: the same
    pixels then call for different actions, and only the prompt tells them apart (`n * target_repeats`
    episodes). `noise` > 0 (m): the executed hand targets carry `hand_noise` of that scale while the
    expert's actions are recorded (DART: the demos show corrections from off-path states)."""
    if random_target is None:
        random_target = task.config.name in RANDOM_TARGET_TASKS and task.config.split == "train"
    if target_repeats != 1 and not (random_target and 1 <= target_repeats <= task.n_items):
        raise ValueError(
            f"generate_demos target_repeats: expected 1, or 1-{task.n_items} (the scene's items) with random "
            f"targets, got {target_repeats} (random_target={random_target})"
        )
    rng, target = np.random.default_rng(seed), None
    if random_target and target_repeats == 1:
        target = rng.integers(0, task.n_items, n)
    elif random_target:  # one scene's repeats name distinct items: a permutation's first few
        target = np.concatenate([rng.permutation(task.n_items)[:target_repeats] for _ in range(n)])
    return demos.rollout(
        task,
        n * target_repeats,
        seed=seed,
        expert=task_expert(task),
        target=target,
        scene_repeats=target_repeats,
        perturb=hand_noise(task, n * target_repeats, noise, seed=seed + 1) if noise > 0 else None,
    )


def random_policy(task: Task, horizon: int = 1):
    """Uniform actions in the task's control mode: joint targets in the joint range (and base
    velocity), or grasp-site targets in `WORKSPACE` (the TIAGo: base velocity in +-`evaluate.RANDOM_BASE` and
    targets in `MOBILE_WORKSPACE`); the gripper uniform in [0, 1]."""
    from recipes import evaluate

    if control_of(task) == "joint":
        return evaluate.random_policy(task, horizon=horizon)
    box = MOBILE_WORKSPACE if task.robot.holonomic_base else WORKSPACE
    base = [evaluate.RANDOM_BASE] * 3 if task.robot.holonomic_base else []
    lo = np.array([*(-b for b in base), *box[0], 0.0], np.float32)
    hi = np.array([*base, *box[1], 1.0], np.float32)
    a = task.action_dim

    def policy(obs, key):
        b = obs["state"].shape[0]
        return jax.random.uniform(key, (b, horizon, a), minval=lo, maxval=hi)

    return evaluate.blind(policy)


def task_expert(task: Task):
    """The scripted expert in the task's control mode: `state -> (action, subtask kind, item)`."""
    return experts.expert(task, cartesian=control_of(task) == "ee")


def expert_policy(task: Task):
    """The scripted expert (privileged state) as a policy in the task's control mode, chunk length 1."""
    from recipes import evaluate

    ex = task_expert(task)
    fn = jax.jit(lambda state: jax.vmap(ex)(state)[0][:, None, :])
    return evaluate.blind(lambda obs, key: fn(obs["sim"]))
