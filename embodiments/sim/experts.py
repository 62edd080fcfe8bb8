"""Scripted experts: reactive waypoint logic -> damped least-squares IK -> joint targets.

Each expert is a pure function of the (privileged) task state: it reads where the items, fixtures
and the hand are and picks the current waypoint, so it needs no memory and recovers from a missed
grasp. It also returns the subtask it is doing (`kind`, `item`), turned into text by
`subtask_text` ("pick up the red cup", "open the drawer") — the high-level annotation of demos.
The IK uses the joint axes and anchors of the kinematic chain (`xaxis`, `xanchor`), so the same
code runs on MJX data and on host copies of C MuJoCo data.

The experts also act in end-effector space (`expert(task, cartesian=True)`): the action is then
the waypoint itself, the grasp site's target position (the base frame: the world frame of the static
Panda; the mobile TIAGo's own, its base velocity before it) plus the gripper, so a task that turns
targets into joint targets through `ik` (recipes.experiment_control) replays the joint-space
expert's arm motions (the Panda's exactly).
"""

from __future__ import annotations

import jax.numpy as jnp
import mujoco
import numpy as np
from jaxtyping import Array, Float

from embodiments.sim import household, scene
from embodiments.sim.tasks import State, Task, lenient

PICK, PLACE, OPEN, CLOSE, DRIVE, DONE = range(6)
DOWN = jnp.array([0.0, 0.0, -1.0])
PICK_TEXT = "pick up the "  # the pick subtask's words before the item (parsed by the main job's report)


ROW_WORDS = ("front", "middle", "back")  # by `tasks.SLOT_X`: the row nearest the robot is the front
COLUMN_WORDS = ("right", "middle", "left")  # by `tasks.SLOT_Y`, as the robot faces +x


def where_words(xy) -> str:
    """The counter slot nearest a base-frame xy in words: its row, then its column ("back left")."""
    from embodiments.sim.tasks import SLOT_X, SLOT_Y

    x, y = float(xy[0]), float(xy[1])
    if not (np.isfinite(x) and np.isfinite(y)):
        raise ValueError(f"where_words: expected a finite xy, got {(x, y)}")
    row = int(np.argmin([abs(x - s) for s in SLOT_X]))
    col = int(np.argmin([abs(y - s) for s in SLOT_Y]))
    return f"{ROW_WORDS[row]} {COLUMN_WORDS[col]}"


def pick_item(subtask: str) -> str | None:
    """The item a pick subtask names ("pick up the red cup [back left]" -> "red cup"), else None."""
    if not subtask.startswith(PICK_TEXT):
        return None
    words = subtask[len(PICK_TEXT) :].split()
    if len(words) >= 4 and words[-2] in ROW_WORDS and words[-1] in COLUMN_WORDS:
        words = words[:-2]
    return " ".join(words)


def subtask_text(task: Task, kind: int, item: int, layout, item_xy=None) -> str:
    """Host-side text of a subtask label (`layout` fields as numpy, one episode). With
    `task.config.subtask_where`, a pick also names the slot of the item at `item_xy` (base frame; the
    demos pass where the item started the episode)."""
    desc = task.describe(layout.item_category[item], layout.item_colour[item])
    goal = {"dishes_in_sink": "sink", "language_following": "sink", "items_in_drawer": "drawer"}
    pick = f"{PICK_TEXT}{desc}"
    if task.config.subtask_where and int(kind) == PICK:
        if item_xy is None:
            name = task.config.name
            raise ValueError(f"subtask_text: task {name!r} has subtask_where, so item_xy is needed")
        pick = f"{pick} {where_words(item_xy)}"
    return [
        pick,
        f"put the {desc} in the {goal.get(task.config.name, 'basket')}",
        "open the drawer",
        "close the drawer",
        f"go to the {desc}",
        "done",
    ][int(kind)]


def _chain(task: Task):
    m = task.mj_model
    r = task.robot
    names = ([r.torso_joint] if r.torso_joint else []) + list(r.arm_joints)
    ids = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in names])
    return ids, np.asarray(m.jnt_type[ids] == mujoco.mjtJoint.mjJNT_SLIDE)


EE_STEP = 0.04  # the largest Cartesian step of the grasp site per control step (m)


def ee_step(task: Task, state: State, target: Float[Array, "3"], gain: float = 1.0) -> Float[Array, "3"]:
    """The Cartesian step towards `target` that `ik` takes: the error, at most EE_STEP * gain long."""
    err = target - state.data.site_xpos[task.site]
    step = EE_STEP * gain
    return err * jnp.minimum(1.0, step / jnp.maximum(jnp.linalg.norm(err), 1e-6))


def ik(task: Task, state: State, target: Float[Array, "3"], gain: float = 1.0) -> Float[Array, " j"]:
    """Joint targets (torso + arm) one control step towards `target`, grasp axis pointing down."""
    d = state.data
    ids, slide = _chain(task)
    site = d.site_xpos[task.site]
    z = d.site_xmat[task.site][:, 2]
    axis, anchor = d.xaxis[ids], d.xanchor[ids]
    s = jnp.asarray(slide)[:, None]
    jp = jnp.where(s, axis, jnp.cross(axis, site - anchor))
    jr = jnp.where(s, 0.0, axis)
    jac = jnp.concatenate([jp, jr], axis=1).T  # (6, j)
    vp = ee_step(task, state, target, gain)
    twist = jnp.concatenate([vp, 0.5 * jnp.cross(z, DOWN)])
    jjt = jac @ jac.T + 1e-3 * jnp.eye(6)
    dq = jac.T @ jnp.linalg.solve(jjt, twist)
    q = d.qpos[task.arm_qadr]
    home = jnp.asarray(task.home)
    null = (home - q) - jac.T @ jnp.linalg.solve(jjt, jac @ (home - q))
    dq = jnp.clip(dq + 0.1 * null, -0.15, 0.15)
    return q + 1.6 * dq


def _pick_place(task: Task, state: State, item: Array, goal: Array, clear_z: float):
    """Waypoint and gripper for moving `item` to above `goal` (xy) and dropping it."""
    d = state.data
    site = d.site_xpos[task.site]
    p = d.xpos[task.item_body][item]
    half_z = state.layout.geom_size[task.item_geom][item, 2]
    grasp = p + jnp.array([0.0, 0.0, 1.0]) * jnp.maximum(half_z - 0.015, 0.0)
    holding = state.held == item
    above = jnp.linalg.norm(site[:2] - p[:2]) < 0.012
    hover = jnp.concatenate([p[:2], jnp.maximum(grasp[2:] + 0.1, site[2:])])
    at_grasp = jnp.linalg.norm(site - grasp) < 0.012
    fingers_closed = d.qpos[task.finger_qadr[0]] < 0.25 * task.robot.gripper_open
    # A funnel rather than hover-then-drop: the height above the grasp point shrinks with the
    # sideways error, so the descent is gradual (behaviour cloning smoothed the drop into hovering).
    xy_err = jnp.linalg.norm(site[:2] - p[:2])
    funnel = jnp.concatenate([p[:2], grasp[2:] + jnp.clip(2.5 * xy_err - 0.005, 0.0, 0.1)])
    reach = jnp.where(above, grasp, jnp.where(site[2] < grasp[2] + 0.1, funnel, hover))
    over_goal = jnp.linalg.norm(site[:2] - goal[:2]) < 0.02
    high = site[2] > clear_z - 0.03
    carry = jnp.where(
        high,
        jnp.concatenate([goal[:2], jnp.full(1, clear_z)]),
        jnp.concatenate([site[:2], jnp.full(1, clear_z)]),
    )
    target = jnp.where(holding, carry, reach)
    grip = jnp.where(holding, ~(over_goal & high), at_grasp & ~fingers_closed)
    return target, grip.astype(jnp.float32), jnp.where(holding, PLACE, PICK)


def _arm_action(task: Task, state: State, target, grip, cartesian: bool = False):
    move = target if cartesian else ik(task, state, target)
    return jnp.concatenate([move, grip[None]])


def _home(task: Task, state: State, cartesian: bool):
    """The action once done: back to the home joints, or (Cartesian) stay where the hand is, open."""
    if cartesian:
        return jnp.concatenate([state.data.site_xpos[task.site], jnp.zeros(1)])
    return jnp.concatenate([jnp.asarray(task.home), jnp.zeros(1)])


def dishes_expert(task: household.DishesInSink, state: State, cartesian: bool = False):
    done = task.in_goal(state)
    # Nearest remaining item to the robot's base first: which item comes next is then a property of
    # the scene a policy can see, not of the items' hidden index order.
    dist = jnp.linalg.norm(task.item_pos(state)[:, :2], axis=-1)
    nearest = jnp.argmin(jnp.where(done, jnp.inf, dist))
    item = jnp.where(state.held >= 0, state.held, nearest).astype(jnp.int32)
    goal = state.data.xpos[task.fixture_body["sink"]]
    target, grip, kind = _pick_place(task, state, item, goal, task.config.scene.counter_height + 0.3)
    all_done = jnp.all(done)
    home = _home(task, state, cartesian)
    action = jnp.where(all_done, home, _arm_action(task, state, target, grip, cartesian))
    return action, jnp.where(all_done, DONE, kind), item


def drawer_expert(task: household.ItemsInDrawer, state: State, cartesian: bool = False):
    d = state.data
    q = task.drawer_q(state)
    inside = jnp.all(task.in_goal(state))
    handle = d.site_xpos[task.handle_site]
    site = d.site_xpos[task.site]
    travel = scene.DRAWER_TRAVEL
    # Drawer: hover above the handle, descend, close, then move the hand along the slide.
    q_goal = jnp.where(inside, 0.0, 0.9 * travel)
    moved = handle + jnp.array([-1.0, 0.0, 0.0]) * (q_goal - q)
    near_goal = jnp.abs(q - q_goal) < 0.015
    above = jnp.linalg.norm(site[:2] - handle[:2]) < 0.012
    at_handle = jnp.linalg.norm(site - handle) < 0.012
    hover = handle + jnp.array([0.0, 0.0, 0.1])
    h_target = jnp.where(state.handle_held, moved, jnp.where(above, handle, hover))
    h_grip = jnp.where(state.handle_held, ~near_goal, at_handle)
    drawer_xy = d.xpos[task.fixture_body["drawer"]] + jnp.array([-0.03, 0.0, 0.0])
    p_target, p_grip, _ = _pick_place(
        task, state, jnp.asarray(0), drawer_xy, task.config.scene.counter_height + 0.32
    )
    use_handle = state.handle_held | (
        (state.held < 0) & ((~inside & (q < 0.8 * travel)) | (inside & (q > 0.01)))
    )
    done = inside & (q <= 0.01) & ~state.handle_held
    target = jnp.where(use_handle, h_target, p_target)
    grip = jnp.where(use_handle, h_grip.astype(jnp.float32), p_grip)
    kind = jnp.where(use_handle, jnp.where(inside, CLOSE, OPEN), jnp.where(state.held >= 0, PLACE, PICK))
    home = _home(task, state, cartesian)
    action = jnp.where(done, home, _arm_action(task, state, target, grip, cartesian))
    return action, jnp.where(done, DONE, kind), jnp.asarray(0, jnp.int32)


def language_expert(task: household.LanguageFollowing, state: State, cartesian: bool = False):
    done = jnp.any(task.in_goal(state) & (jnp.arange(task.n_items) == state.target))
    goal = state.data.xpos[task.fixture_body["sink"]]
    target, grip, kind = _pick_place(task, state, state.target, goal, task.config.scene.counter_height + 0.3)
    home = _home(task, state, cartesian)
    action = jnp.where(done, home, _arm_action(task, state, target, grip, cartesian))
    return action, jnp.where(done, DONE, kind), state.target


def to_base(task: Task, state: State, p: Float[Array, "3"]) -> Float[Array, "3"]:
    """A world-frame point in the mobile robot's base frame (x ahead, z up from the floor)."""
    x, y, yaw = (state.data.qpos[i] for i in task.base_qadr)
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    dx, dy = p[0] - x, p[1] - y
    return jnp.stack([c * dx + s * dy, -s * dx + c * dy, p[2]])


def to_world(task: Task, state: State, p: Float[Array, "3"]) -> Float[Array, "3"]:
    """The inverse of `to_base`."""
    x, y, yaw = (state.data.qpos[i] for i in task.base_qadr)
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.stack([x + c * p[0] - s * p[1], y + s * p[0] + c * p[1], p[2]])


REACH = 0.45  # base-to-item distance at which TIAGo reaches the floor (found by trying)
# When the base counts as arrived (m from its goal, rad from facing the work): loose enough that the
# arm picks from a spread of base poses, so the demos show the hand following the item's place in the
# base frame rather than one memorisable spot (with 5 cm / 0.08 rad a policy that stopped 5 cm off
# reached for the usual spot and missed).
ARRIVE = (0.12, 0.25)
ARRIVE_BASKET = (0.05, 0.08)  # at the basket: the joint-space arm misses its centre from 12 cm off
# Where the TIAGo's end-effector expert holds the hand while it drives (base frame, m): in front of
# the torso, above the basket's rim (0.25 m), and reachable with the grasp axis down (the home
# posture's site is not, nor 0.4 m up: the IK stalls at ~0.36 m, found by trying).
STOW = (0.4, 0.0, 0.35)
CARRY_Z = {False: 0.55, True: 0.35}  # the height the item is carried over the basket at, by `cartesian`


def laundry_expert(task: household.LaundryInBasket, state: State, cartesian: bool = False):
    """Drive to where the floor item is in reach, pick it, drive to the basket, drop it. With
    `cartesian` the arm part of the action is the grasp site's target in the base frame (`STOW` while
    driving) instead of joint targets: `[vx, vy, yaw rate, x, y, z, gripper]`."""
    d = state.data
    holding = state.held >= 0
    done = jnp.all(task.in_goal(state))
    work = jnp.where(holding, d.xpos[task.fixture_body["basket"]], d.xpos[task.item_body][0])
    base = d.qpos[task.base_qadr]
    to_work = work[:2] - base[:2]
    dist = jnp.linalg.norm(to_work)
    yaw_goal = jnp.arctan2(to_work[1], to_work[0])
    base_goal = work[:2] - REACH * to_work / jnp.maximum(dist, 1e-6)
    err_w = base_goal - base[:2]
    c, s = jnp.cos(base[2]), jnp.sin(base[2])
    v = 2.0 * jnp.stack([c * err_w[0] + s * err_w[1], -s * err_w[0] + c * err_w[1]])
    dyaw = jnp.arctan2(jnp.sin(yaw_goal - base[2]), jnp.cos(yaw_goal - base[2]))
    tol_xy = jnp.where(holding, ARRIVE_BASKET[0], ARRIVE[0])
    tol_yaw = jnp.where(holding, ARRIVE_BASKET[1], ARRIVE[1])
    arrived = (jnp.linalg.norm(err_w) < tol_xy) & (jnp.abs(dyaw) < tol_yaw)
    # Commands as the sim runs them (it clips to the robot's limits): recorded unclipped, the demos'
    # 1 % / 99 % action range spent most of itself on speeds that never run.
    lim = task.robot.max_linear
    v = jnp.where(arrived, 0.0, jnp.clip(v, -lim, lim))
    w = jnp.where(arrived, 0.0, jnp.clip(2.5 * dyaw, -task.robot.max_angular, task.robot.max_angular))
    target, grip, kind = _pick_place(task, state, jnp.asarray(0), work, CARRY_Z[cartesian])
    grip = jnp.where(arrived, grip, holding.astype(jnp.float32))
    if cartesian:
        home = jnp.asarray(STOW)
        arm = jnp.where(arrived, to_base(task, state, target), home)
    else:
        home = jnp.asarray(task.home)
        arm = jnp.where(arrived, ik(task, state, target), home)
    action = jnp.concatenate([v, w[None], arm, grip[None]])
    hold = jnp.concatenate([jnp.zeros(3), home, jnp.zeros(1)])
    kind = jnp.where(done, DONE, jnp.where(arrived | holding, kind, DRIVE))
    return jnp.where(done, hold, action), kind, jnp.asarray(0, jnp.int32)


EXPERTS = {
    "dishes_in_sink": dishes_expert,
    "items_in_drawer": drawer_expert,
    "language_following": language_expert,
    "laundry_in_basket": laundry_expert,
}


def expert(task: Task, cartesian: bool = False):
    """The scripted expert of a task: `state -> (action, subtask kind, subtask item)`; `cartesian`:
    the arm acts in the grasp site's target xyz (m, base frame) instead of joint targets (Panda
    `[x, y, z, gripper]`; TIAGo `[vx, vy, yaw rate, x, y, z, gripper]`)."""
    return lenient(lambda state: EXPERTS[task.config.name](task, state, cartesian))
