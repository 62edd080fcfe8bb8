"""The four household tasks and their rubrics (points as in the paper's evaluations).

- `dishes_in_sink` (Panda): +1 per item picked, +1 per item in the sink; success: all in the sink.
- `items_in_drawer` (Panda): +1 drawer opened, +1 item picked, +1 item in the drawer, +1 drawer
  closed with the item inside; success: all four.
- `laundry_in_basket` (TIAGo, holonomic base): the item lies on the floor ~1 m ahead, the basket
  ~1.7 m ahead beyond it, both in the head camera's view; +1 picked, +1 in the basket; success: in
  the basket.
- `language_following` (Panda): five distinct items, the named one placed farthest from the robot
  (so ignoring the prompt and taking the nearest fails; a random pick follows 20 % of the time);
  +1 named item picked, +1 named item in the sink; follow: the first item picked is the named one;
  success: the named item in the sink and no other.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from jaxtyping import Array, PRNGKeyArray

from embodiments.sim import scene, tasks
from embodiments.sim.tasks import State, Task, TaskConfig

DISHES, DISHES_OOD = ("cup", "bowl", "plate"), ("mug", "tray")
SMALL, SMALL_OOD = ("cup", "block"), ("carton", "mug")
CLOTH, CLOTH_OOD = ("towel", "shirt"), ("sock",)


class DishesInSink(Task):
    max_points = 0

    def __init__(self, config: TaskConfig):
        super().__init__(config)
        self.max_points = 2 * self.n_items

    def _place(self, key, layout):
        return tasks.counter_positions(self, key, layout), 0

    def in_goal(self, state: State):
        return self.in_container(state, "sink", scene.SINK_HALF, scene.SINK_DEPTH)

    def _points(self, state):
        in_sink = self.in_goal(state)
        return jnp.sum(state.picked) + jnp.sum(in_sink), jnp.all(in_sink), jnp.asarray(True)

    def prompt(self, layout, target):
        return "put the dishes in the sink"


class ItemsInDrawer(Task):
    max_points = 4

    def _place(self, key, layout):
        return tasks.counter_positions(self, key, layout), 0

    def in_goal(self, state: State):
        hx, hy = scene.DRAWER_HALF
        return self.in_container(state, "drawer", (hx - 0.01, hy - 0.01), scene.DRAWER_HEIGHT + 0.02)

    def drawer_q(self, state: State):
        return state.data.qpos[self.drawer_qadr]

    def _points(self, state):
        inside = jnp.all(self.in_goal(state))
        closed = self.drawer_q(state) < 0.02
        points = state.opened.astype(jnp.int32) + jnp.all(state.picked) + inside + (inside & closed)
        return points, points == 4, jnp.asarray(True)

    def prompt(self, layout, target):
        return f"put the {self.describe(layout.item_category[0], layout.item_colour[0])} in the drawer"


class LaundryInBasket(Task):
    max_points = 2

    def _fixtures(self, key, body_pos):
        # The basket ahead, 1.5-1.9 m out and within 0.3 rad of the robot's heading.
        k_r, k_a = jax.random.split(key)
        r = jax.random.uniform(k_r, (), minval=1.5, maxval=1.9)
        a = jax.random.uniform(k_a, (), minval=-0.3, maxval=0.3)
        return body_pos.at[self.fixture_body["basket"], :2].set(jnp.stack([r * jnp.cos(a), r * jnp.sin(a)]))

    def _place(self, key, layout):
        # The item on the floor 0.8-1.05 m out, on the basket's side (within 0.3 rad of its bearing,
        # 0.35 rad of the heading): in the head camera's view at the start (60 degrees), and the basket
        # in view again once the robot stands at the item. The robot drives to the item, then on to the
        # basket; nothing needs searching for, so a policy without memory can do the task.
        k_r, k_a = jax.random.split(key)
        basket = layout.body_pos[self.fixture_body["basket"], :2]
        a_basket = jnp.arctan2(basket[1], basket[0])
        a = a_basket + jax.random.uniform(k_a, (self.n_items,), minval=-0.3, maxval=0.3)
        a = jnp.clip(a, -0.35, 0.35)
        r = jax.random.uniform(k_r, (self.n_items,), minval=0.8, maxval=1.05)
        z = layout.geom_size[self.item_geom, 2] + 0.002
        return jnp.stack([r * jnp.cos(a), r * jnp.sin(a), z], -1), 0

    def in_goal(self, state: State):
        return self.in_container(state, "basket", scene.BASKET_HALF, scene.BASKET_HEIGHT)

    def _points(self, state):
        inside = self.in_goal(state)
        return jnp.sum(state.picked) + jnp.sum(inside), jnp.all(inside), jnp.asarray(True)

    def prompt(self, layout, target):
        desc = self.describe(layout.item_category[0], layout.item_colour[0])
        return f"put the {desc} in the laundry basket"


class LanguageFollowing(Task):
    max_points = 2

    def _place(self, key: PRNGKeyArray, layout) -> tuple[Array, Array]:
        xyz = tasks.counter_positions(self, key, layout)
        # The robot base is at the origin; the named item is the farthest one.
        target = jnp.argmax(jnp.linalg.norm(xyz[:, :2], axis=-1))
        return xyz, target

    def in_goal(self, state: State):
        return self.in_container(state, "sink", scene.SINK_HALF, scene.SINK_DEPTH)

    def _points(self, state):
        in_sink = self.in_goal(state)
        is_t = jnp.arange(self.n_items) == state.target
        points = jnp.sum(state.picked & is_t) + jnp.sum(in_sink & is_t)
        success = jnp.any(in_sink & is_t) & ~jnp.any(in_sink & ~is_t)
        return points, success, state.first_picked == state.target

    def prompt(self, layout, target):
        return (
            f"put the {self.describe(layout.item_category[target], layout.item_colour[target])} in the sink"
        )


def _cfg(name, robot="panda", **kw) -> TaskConfig:
    return TaskConfig(name=name, scene=scene.SceneConfig(robot=robot, **kw.pop("scene")), **kw)


_CONFIGS = {
    "dishes_in_sink": (
        DishesInSink,
        dict(scene=dict(n_items=2), categories=DISHES, ood_categories=DISHES_OOD, horizon=140),
    ),
    "items_in_drawer": (
        ItemsInDrawer,
        dict(scene=dict(n_items=1, drawer=True), categories=SMALL, ood_categories=SMALL_OOD, horizon=170),
    ),
    "laundry_in_basket": (
        LaundryInBasket,
        dict(
            robot="tiago",
            scene=dict(n_items=1, counter=False, sink=False, basket=True),
            categories=CLOTH,
            ood_categories=CLOTH_OOD,
            horizon=150,  # the expert needs at most 97 (32 eval scenes)
        ),
    ),
    "language_following": (
        LanguageFollowing,
        dict(
            scene=dict(n_items=5),
            categories=("cup", "bowl", "block", "plate"),
            ood_categories=("mug", "carton", "tray"),
            horizon=80,
            distinct_items=True,
        ),
    ),
}


def names() -> tuple[str, ...]:
    return tuple(_CONFIGS)


def config(name: str, **overrides) -> TaskConfig:
    """The task's frozen config; `overrides` replace fields (for example split, image_size)."""
    if name not in _CONFIGS:
        raise ValueError(f"task: expected one of {names()}, got {name!r}")
    _, kw = _CONFIGS[name]
    kw = {k: dict(v) if isinstance(v, dict) else v for k, v in kw.items()}
    return dataclasses.replace(_cfg(name, **kw), **overrides)


def make(name_or_config: str | TaskConfig, **overrides) -> Task:
    """Builds a task (MuJoCo model compiled, MJX model on device)."""
    cfg = name_or_config if isinstance(name_or_config, TaskConfig) else config(name_or_config, **overrides)
    if isinstance(name_or_config, TaskConfig) and overrides:
        cfg = dataclasses.replace(cfg, **overrides)
    return _CONFIGS[cfg.name][0](cfg)
