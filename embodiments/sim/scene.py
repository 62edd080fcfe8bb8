"""Procedural household scenes: counter, sink basin, drawer cabinet, basket, items.

The model structure is fixed per task (same fixtures, a fixed number of item bodies) so one
compiled MJX step serves every episode; per episode we change `body_pos` of the fixture bodies,
`geom_size` / `geom_rgba` of items and fixtures, and item poses (free-joint `qpos`). These
per-episode model fields live in the task state and are swapped into the model inside `vmap`.

Splits: a scene id seeds the fixture layout and palette; `train` uses ids 0..9999, `eval` and
`eval_ood` ids from 10000 on (unseen layouts). `eval_ood` also draws items from categories
never used in training. Contacts: only items collide, and only with fixtures and the floor
(contype / conaffinity bits), which keeps MJX's contact set small.
"""

from __future__ import annotations

import dataclasses

import jax
import mujoco
import numpy as np
from jaxtyping import Array, Float, Int, PRNGKeyArray

from embodiments.sim import robots

BOX = mujoco.mjtGeom.mjGEOM_BOX
ITEM_BITS = dict(contype=2, conaffinity=1)  # items touch fixtures, never each other
FIXTURE_BITS = dict(contype=1, conaffinity=2)


@dataclasses.dataclass(frozen=True, kw_only=True)
class Category:
    name: str
    half: tuple[float, float, float]  # half extents of the box, metres
    ood: bool = False
    cloth: bool = False  # grasped anywhere over its footprint (the grasp assist); rigid items near the centre


CATEGORIES = (
    Category(name="cup", half=(0.03, 0.03, 0.045)),
    Category(name="bowl", half=(0.05, 0.05, 0.025)),
    Category(name="plate", half=(0.065, 0.065, 0.01)),
    Category(name="block", half=(0.025, 0.025, 0.025)),
    Category(name="towel", cloth=True, half=(0.08, 0.06, 0.012)),
    Category(name="shirt", cloth=True, half=(0.1, 0.07, 0.015)),
    Category(name="mug", half=(0.035, 0.035, 0.04), ood=True),
    Category(name="tray", half=(0.07, 0.045, 0.012), ood=True),
    Category(name="carton", half=(0.03, 0.02, 0.05), ood=True),
    Category(name="sock", cloth=True, half=(0.06, 0.03, 0.01), ood=True),
)
CLOTH = np.array([c.cloth for c in CATEGORIES])  # by category index
COLOURS = (
    ("red", (0.85, 0.1, 0.1)),
    ("green", (0.1, 0.7, 0.2)),
    ("blue", (0.15, 0.3, 0.9)),
    ("yellow", (0.95, 0.85, 0.1)),
    ("purple", (0.6, 0.2, 0.75)),
    ("orange", (1.0, 0.55, 0.05)),
)
SPLITS = {"train": (0, 10_000, False), "eval": (10_000, 20_000, False), "eval_ood": (10_000, 20_000, True)}

CATEGORY_HALF = np.array([c.half for c in CATEGORIES], np.float32)
COLOUR_RGB = np.array([c for _, c in COLOURS], np.float32)


def category_ids(names: tuple[str, ...], ood_names: tuple[str, ...]) -> dict[bool, np.ndarray]:
    idx = {c.name: i for i, c in enumerate(CATEGORIES)}
    return {False: np.array([idx[n] for n in names]), True: np.array([idx[n] for n in ood_names])}


@dataclasses.dataclass(frozen=True, kw_only=True)
class SceneConfig:
    """Which fixtures a task's scene has; the structure is fixed, the layout is sampled."""

    robot: str = "panda"
    counter: bool = True
    sink: bool = True
    drawer: bool = False
    basket: bool = False
    n_items: int = 2
    counter_height: float = 0.45

    def __post_init__(self):
        if self.robot not in robots.ROBOTS:
            raise ValueError(
                f"SceneConfig.robot: expected one of {sorted(robots.ROBOTS)}, got {self.robot!r}"
            )
        if not 1 <= self.n_items <= 8:
            raise ValueError(f"SceneConfig.n_items: expected 1..8, got {self.n_items}")


def _box(body, name: str, half, pos, rgba=(0.7, 0.7, 0.7, 1.0), bits=FIXTURE_BITS):
    return body.add_geom(name=name, type=BOX, size=list(half), pos=list(pos), rgba=list(rgba), **bits)


def _container(body, prefix: str, half_xy, height: float, wall: float = 0.01, rgba=(0.7, 0.7, 0.7, 1.0)):
    """An open-top box: floor + four walls, inner floor at the body origin."""
    hx, hy = half_xy
    _box(body, f"{prefix}_floor", (hx, hy, wall), (0, 0, -wall), rgba)
    _box(body, f"{prefix}_wall_n", (hx, wall, height / 2), (0, hy, height / 2), rgba)
    _box(body, f"{prefix}_wall_s", (hx, wall, height / 2), (0, -hy, height / 2), rgba)
    _box(body, f"{prefix}_wall_e", (wall, hy, height / 2), (hx, 0, height / 2), rgba)
    _box(body, f"{prefix}_wall_w", (wall, hy, height / 2), (-hx, 0, height / 2), rgba)


# Fixture geometry shared by the builder and the tasks' region tests (metres).
SINK_HALF, SINK_DEPTH = (0.13, 0.16), 0.1
BASKET_HALF, BASKET_HEIGHT = (0.2, 0.2), 0.25
DRAWER_HALF, DRAWER_HEIGHT, DRAWER_TRAVEL = (0.1, 0.12), 0.08, 0.2
DRAWER_RGBA = (0.1, 0.08, 0.07, 1.0)


def build(config: SceneConfig) -> mujoco.MjModel:
    """Compiles robot + fixtures + `n_items` free item bodies into one MuJoCo model."""
    robot = robots.ROBOTS[config.robot]
    spec = robots.build_robot(robot)  # sets the robot's timestep (a divisor of its control period)
    spec.option.iterations, spec.option.ls_iterations = 4, 4
    spec.add_material(name="dummy")  # mjx.ray indexes mat_rgba, which must not be empty
    world = spec.worldbody
    world.add_light(pos=[0.3, 0, 3.0], dir=[0, 0, -1], diffuse=[0.8] * 3)
    world.add_geom(
        name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[5, 5, 0.1], rgba=[0.55, 0.5, 0.45, 1]
    )
    floor = spec.geom("floor")
    floor.contype, floor.conaffinity = FIXTURE_BITS["contype"], FIXTURE_BITS["conaffinity"]
    h = config.counter_height
    if robot.holonomic_base:
        world.add_camera(name="overview", pos=[-1.2, -1.8, 2.2], xyaxes=[0.8, -0.6, 0, 0.35, 0.45, 0.82])
    else:
        spec.body(robot.root_body).pos = [0, 0, h]
        world.add_camera(name="overview", pos=[1.6, -1.2, h + 1.1], xyaxes=[0.6, 0.8, 0, -0.35, 0.27, 0.9])
    if robot.base_camera_mount is None:  # the record's external camera: fixed in the world
        # Framed on the counter's item slots and the sink (x 0.3-0.75, y -0.45-0.17), looking 60 deg
        # down: at 32 px an item is 4-7 px (the wider 60 deg view from 1.35 m made it a 2-3 px blob).
        # With a drawer, on the slots and the cabinet instead (y -0.2-0.55; farther back and wider, an
        # item ~0.73x as large): the sink's framing left the cabinet, its handle and the open drawer
        # out of the picture (session 18), so only the robot state could tell where the handle was and
        # whether the drawer had opened.
        pos, fovy = ([1.0, 0.13, h + 0.8], 48) if config.drawer else ([0.88, -0.14, h + 0.69], 42)
        world.add_camera(name=robot.base_camera, pos=pos, xyaxes=[0, 1, 0, -0.866, 0, 0.5], fovy=fovy)
    if config.counter:
        counter = world.add_body(name="counter", pos=[0.6, 0, h])
        _box(counter, "counter_top", (0.4, 0.7, 0.02), (0, 0, -0.02), rgba=(0.8, 0.75, 0.65, 1))
        _box(counter, "counter_leg", (0.35, 0.65, h / 2 - 0.02), (0, 0, -h / 2), rgba=(0.5, 0.4, 0.3, 1))
        _box(world, "pedestal", (0.12, 0.12, h / 2), (0, 0, h / 2), rgba=(0.3, 0.3, 0.3, 1), bits={})
    if config.sink:
        sink = world.add_body(name="sink", pos=[0.55, -0.35, h + 0.01])
        _container(sink, "sink", SINK_HALF, SINK_DEPTH)
    if config.drawer:
        cab = world.add_body(name="cabinet", pos=[0.6, 0.35, h + 0.02])
        hx, hy = DRAWER_HALF
        _box(cab, "cabinet_top", (hx + 0.02, hy + 0.02, 0.01), (0, 0, DRAWER_HEIGHT + 0.07))
        drawer = cab.add_body(name="drawer", pos=[0, 0, 0.01])
        drawer.add_joint(name="drawer_slide", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[-1, 0, 0])
        j = spec.joint("drawer_slide")
        j.range, j.limited = [0, DRAWER_TRAVEL], mujoco.mjtLimited.mjLIMITED_TRUE
        j.damping = [20.0, 0, 0]
        drawer.mass, drawer.inertia = 1.0, [0.01] * 3
        # Dark wood against the grey cabinet top: at 32 px the open drawer is then a dark patch beside
        # the top (the mean pixel change of opening 1.2 -> 5.9 levels of 255 in the base camera); no item
        # colour is this dark.
        _container(drawer, "drawer", DRAWER_HALF, DRAWER_HEIGHT, rgba=DRAWER_RGBA)
        _box(drawer, "drawer_handle", (0.015, 0.04, 0.012), (-hx - 0.03, 0, DRAWER_HEIGHT * 0.6), bits={})
        drawer.add_site(name="handle", pos=[-hx - 0.03, 0, DRAWER_HEIGHT * 0.6])
        a = spec.add_actuator(name="drawer_servo", target="drawer_slide", trntype=mujoco.mjtTrn.mjTRN_JOINT)
        a.set_to_position(kp=300.0)
    if config.basket:
        basket = world.add_body(name="basket", pos=[1.5, 1.0, 0.01])
        _container(basket, "basket", BASKET_HALF, BASKET_HEIGHT)
    for i in range(config.n_items):
        item = world.add_body(name=f"item{i}", pos=[2.0 + 0.3 * i, -2.0, 0.05])
        item.add_freejoint(name=f"item{i}")
        # The largest size any category can take, so compiled bounding volumes stay conservative
        # when the per-episode `geom_size` shrinks the item.
        _box(item, f"item{i}", tuple(CATEGORY_HALF.max(0) * 1.15), (0, 0, 0), bits=ITEM_BITS)
        spec.geom(f"item{i}").density = 300.0
    return spec.compile()


@dataclasses.dataclass(frozen=True, kw_only=True)
class Layout:
    """Per-episode randomisation, as arrays (one episode; vmap for batches)."""

    body_pos: Float[Array, "nbody 3"]
    geom_size: Float[Array, "ngeom 3"]
    geom_rgba: Float[Array, "ngeom 4"]
    item_category: Int[Array, " n"]
    item_colour: Int[Array, " n"]
    light: Float[Array, "3"]


jax.tree_util.register_dataclass(Layout)


def scene_key(key: PRNGKeyArray, split: str) -> tuple[PRNGKeyArray, PRNGKeyArray]:
    """Splits an episode key into (scene key from the split's scene ids, item key)."""
    if split not in SPLITS:
        raise ValueError(f"split: expected one of {sorted(SPLITS)}, got {split!r}")
    lo, hi, _ = SPLITS[split]
    k_id, k_items = jax.random.split(key)
    scene_id = jax.random.randint(k_id, (), lo, hi)
    return jax.random.fold_in(jax.random.key(20250), scene_id), k_items


def sample_items(
    key: PRNGKeyArray, n: int, allowed: Int[Array, " c"], distinct: bool, distinct_colours: bool = False
) -> tuple[Int[Array, " n"], Int[Array, " n"], Float[Array, " n"]]:
    """Categories, colours and size scales; `distinct` makes each (category, colour) unique and
    `distinct_colours` each colour (categories may then repeat)."""
    k_cat, k_col, k_scale = jax.random.split(key, 3)
    n_col = len(COLOURS)
    if distinct_colours:
        if n > n_col:
            raise ValueError(f"distinct_colours: expected at most {n_col} items (one per colour), got {n}")
        col = jax.random.permutation(k_col, n_col)[:n]
        cat = allowed[jax.random.randint(k_cat, (n,), 0, allowed.shape[0])]
    elif distinct:
        combos = jax.random.permutation(k_cat, allowed.shape[0] * n_col)[:n]
        cat, col = allowed[combos // n_col], combos % n_col
    else:
        cat = allowed[jax.random.randint(k_cat, (n,), 0, allowed.shape[0])]
        col = jax.random.randint(k_col, (n,), 0, n_col)
    return cat, col, jax.random.uniform(k_scale, (n,), minval=0.85, maxval=1.15)
