"""Every household task: traceable / vmappable MJX reset and step, finite states, rubric range,
scripted expert >= 95 %, random policy near zero, determinism (C MuJoCo backend for rollouts)."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from embodiments.sim import experts, host, household, tasks
from recipes import evaluate

NAMES = household.names()


@functools.cache
def task(name):
    return household.make(name, image_size=8)


@pytest.mark.parametrize("name", NAMES)
def test_reset_step_trace_under_vmap(name):
    t = task(name)
    keys = jax.random.split(jax.random.key(0), 3)
    state = jax.eval_shape(jax.vmap(t.reset), keys)
    action = jax.ShapeDtypeStruct((3, t.action_dim), np.float32)
    nxt = jax.eval_shape(jax.vmap(t.step), state, action)
    assert nxt.data.qpos.shape == (3, t.mj_model.nq)
    rub = jax.eval_shape(jax.vmap(t.rubric), nxt)
    assert rub["points"].shape == (3,)
    with pytest.raises(ValueError, match="action: expected shape"):
        jax.eval_shape(
            t.step,
            jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype), state),
            jax.ShapeDtypeStruct((t.action_dim + 1,), np.float32),
        )


@pytest.mark.parametrize("name", NAMES)
def test_expert_succeeds_random_fails(name):
    t = task(name)
    res = evaluate.run(
        evaluate.EvalConfig(task=name, n_episodes=4, video_episodes=0, image_size=8),
        evaluate.expert_policy(t),
        task=t,
    )
    r = res["rubric"]
    assert np.all((r["points"] >= 0) & (r["points"] <= r["max_points"]))
    assert r["success"].mean() >= 0.95, r
    assert np.all(r["points"] == r["max_points"])
    assert np.all(r["missed_grasps"] == 0) and np.all(r["missed_before_pick"] == 0)  # every grasp holds
    rnd = evaluate.run(
        evaluate.EvalConfig(task=name, n_episodes=4, execute=10, horizon=40, video_episodes=0, image_size=8),
        evaluate.random_policy(t, horizon=10),
        task=t,
    )
    assert rnd["rubric"]["points"].mean() <= 0.25 * r["max_points"][0]
    assert not rnd["rubric"]["success"].any()


@pytest.mark.parametrize("name", NAMES)
def test_same_seed_same_episode_and_finite(name):
    t = task(name)
    runs = []
    for _ in range(2):
        sim = host.HostSim(t)
        s = sim.reset(jax.random.split(jax.random.key(3), 2))
        ex = jax.jit(jax.vmap(experts.expert(t)))
        for _ in range(8):
            s = sim.step(s, np.asarray(ex(s)[0]))
        runs.append(s)
    for a, b in zip(jax.tree.leaves(runs[0]), jax.tree.leaves(runs[1]), strict=True):
        np.testing.assert_array_equal(a, b)
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(runs[0]) if x.dtype.kind == "f")
    other = host.HostSim(t).reset(jax.random.split(jax.random.key(4), 2))
    assert not np.allclose(other.data.qpos, runs[0].data.qpos)
    prompt = t.prompt(jax.tree.map(lambda x: x[0], runs[0].layout), int(runs[0].target[0]))
    assert isinstance(prompt, str) and len(prompt) > 10


def test_fixed_palette_keeps_fixture_colours_and_varies_items():
    keys = jax.random.split(jax.random.key(5), 4)
    fixed = household.make("dishes_in_sink", image_size=8, palette="fixed")
    rand = task("dishes_in_sink")
    fixture = np.array([fixed.mj_model.geom_contype[g] == 1 for g in range(fixed.model.ngeom)])
    fixture[np.asarray(fixed.item_geom)] = False
    lay_f = jax.vmap(lambda k: fixed.initial(k)[0])(keys)
    lay_r = jax.vmap(lambda k: rand.initial(k)[0])(keys)
    rgba_f, rgba_r = np.asarray(lay_f.geom_rgba), np.asarray(lay_r.geom_rgba)
    np.testing.assert_array_equal(
        rgba_f[:, fixture], np.broadcast_to(fixed.mj_model.geom_rgba[fixture], rgba_f[:, fixture].shape)
    )
    assert np.ptp(rgba_r[:, fixture, :3], axis=0).max() > 0.1  # random palettes differ between scenes
    assert np.ptp(rgba_f[:, np.asarray(fixed.item_geom), :3], axis=0).max() > 0  # items still vary
    np.testing.assert_array_equal(np.asarray(lay_f.body_pos), np.asarray(lay_r.body_pos))  # same layouts
    with pytest.raises(ValueError, match=r"TaskConfig\.palette"):
        household.make("dishes_in_sink", image_size=8, palette="pastel")


def test_fixed_fixtures_sit_at_the_range_centre_and_the_rest_still_varies():
    keys = jax.random.split(jax.random.key(6), 4)
    fixed = household.make("items_in_drawer", image_size=8, fixed_fixtures=("cabinet",))
    rand = household.make("items_in_drawer", image_size=8)
    lay_f = jax.vmap(lambda k: fixed.initial(k)[0])(keys)
    lay_r = jax.vmap(lambda k: rand.initial(k)[0])(keys)
    cab, sink = fixed.fixture_body["cabinet"], fixed.fixture_body["sink"]
    centre = np.mean(np.asarray(tasks.FIXTURE_RANGES["cabinet"]), axis=1)
    np.testing.assert_allclose(np.asarray(lay_f.body_pos[:, cab, :2]), np.broadcast_to(centre, (4, 2)))
    assert np.ptp(np.asarray(lay_r.body_pos[:, cab, :2]), axis=0).min() > 0.01  # sampled: it moves
    # The other draws are untouched: the sink lies where it does without the option.
    np.testing.assert_array_equal(np.asarray(lay_f.body_pos[:, sink]), np.asarray(lay_r.body_pos[:, sink]))
    with pytest.raises(ValueError, match=r"TaskConfig\.fixed_fixtures.*sofa"):
        household.make("items_in_drawer", image_size=8, fixed_fixtures=("sofa",))


def test_dishes_expert_takes_the_nearest_item_first():
    t = task("dishes_in_sink")
    states = host.HostSim(t).reset(jax.random.split(jax.random.key(2), 6))
    _, _, item = jax.jit(jax.vmap(experts.expert(t)))(states)
    dist = np.linalg.norm(np.asarray(jax.jit(jax.vmap(t.item_pos))(states))[:, :, :2], axis=-1)
    np.testing.assert_array_equal(np.asarray(item), dist.argmin(-1))
    assert len(set(np.asarray(item).tolist())) > 1  # not simply item 0 every time


def test_language_following_items_have_distinct_colours():
    from embodiments.sim import scene

    keys = jax.random.split(jax.random.key(3), 64)
    allowed = jax.numpy.arange(4)
    cats, cols, _ = jax.vmap(lambda k: scene.sample_items(k, 5, allowed, True, True))(keys)
    cols = np.asarray(cols)
    assert all(len(set(row)) == 5 for row in cols.tolist())  # no colour twice in a scene
    assert len(set(np.asarray(cats).ravel().tolist())) > 1
    # Without the flag, 64 scenes of 5 items repeat some colour (the old, shape-dependent design).
    _, cols2, _ = jax.vmap(lambda k: scene.sample_items(k, 5, allowed, True, False))(keys)
    assert any(len(set(row)) < 5 for row in np.asarray(cols2).tolist())
    with pytest.raises(ValueError, match="distinct_colours"):
        scene.sample_items(keys[0], 7, allowed, True, True)


@functools.cache
def _tiago_eval_scenes():
    """32 unseen laundry scenes at reset. C MuJoCo's reset (`HostSim`) gives MJX's state without
    compiling MJX's forward pass, which took ~55 s of each camera test on the CPU."""
    t = household.make("laundry_in_basket", split="eval", image_size=16)
    return t, host.HostSim(t).reset(jax.random.split(jax.random.key(3), 32))


def test_tiago_head_camera_sees_the_floor_from_the_first_frame():
    """The head camera sat inside the head links' capsules and saw only them; the head also started
    level and tilted down only under its servo. At reset it now looks down at the floor."""
    import mujoco

    task, states = _tiago_eval_scenes()
    st = jax.tree.map(lambda x: x[0], states)
    m = task.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(st.data.qpos)
    mujoco.mj_forward(m, d)
    cid = task.cams["base_0_rgb"]
    view = -d.cam_xmat[cid].reshape(3, 3)[:, 2]
    assert view[2] < -0.5  # tilted down (head_2_joint held at -0.75 from the start)
    hit = np.zeros(1, np.int32)
    groups = np.array([1, 1, 1, 0, 0, 0], np.uint8)  # what the ray-cast renderer sees
    dist = mujoco.mj_ray(m, d, d.cam_xpos[cid], view, groups, 1, -1, hit)
    assert dist > 0.5 and m.geom_bodyid[hit[0]] == 0, (dist, hit)  # the floor (a world geom), not the head
    img = np.asarray(jax.jit(task.images)(st)["base_0_rgb"])
    floor = np.asarray(st.layout.geom_rgba)[hit[0], :3] * 2 - 1
    assert np.abs(img[8, 8] - floor).max() < 0.7  # the image centre has the floor's colour (shaded)


def test_panda_keeps_its_capsules():
    """The camera rule drops capsules only around a robot-mounted base camera (the Panda's is fixed in
    the world), so the Panda's geometry, and every Panda image, is unchanged."""
    from embodiments.sim import robots

    assert robots.build_robot(robots.ROBOTS["panda"]).compile().ngeom == 12


def test_laundry_item_and_basket_start_in_the_head_cameras_view():
    """The item and the basket are in the head camera's picture at the start (before, the item lay
    anywhere around the robot: 8 % of eval scenes had it within the camera's view), so a policy that
    sees only the current frame can find both."""
    task, st = _tiago_eval_scenes()
    cid = task.cams["base_0_rgb"]
    half = np.tan(np.deg2rad(task.mj_model.cam_fovy[cid]) / 2)
    d = st.data  # the fixtures' per-scene positions are in the data, not mj_model
    for i in range(32):
        rot = d.cam_xmat[i, cid].reshape(3, 3)  # camera axes in the world: x right, y up, -z forward
        for body in (task.item_body[0], task.fixture_body["basket"]):
            p = rot.T @ (d.xpos[i, body] - d.cam_xpos[i, cid])
            assert p[2] < 0, "behind the camera"
            u, v = p[0] / -p[2], p[1] / -p[2]
            assert abs(u) < 0.8 * half and abs(v) < 0.8 * half, (i, body, u, v, half)
        item, basket = d.xpos[i, task.item_body[0], :2], d.xpos[i, task.fixture_body["basket"], :2]
        assert 0.8 <= np.linalg.norm(item) <= 1.05 and np.linalg.norm(basket - item) >= 0.45


@functools.cache
def _reset_once(name):
    """A task and its MJX reset state, compiled once for all the cases that share it (eager, the
    reset took ~50 s per case on the CPU)."""
    t = task(name)
    return t, jax.jit(t.reset)(jax.random.key(4))


@pytest.mark.parametrize(("name", "offset", "grabbed"), [
    ("laundry_in_basket", 0.05, True),  # cloth: anywhere over its footprint (towel / shirt half y >= 6 cm)
    ("laundry_in_basket", 0.10, False),  # past the footprint's edge + 1 cm
    ("dishes_in_sink", 0.05, False),  # rigid: within 4 cm of the centre only
    ("dishes_in_sink", 0.03, True),
])  # fmt: skip
def test_grasp_assist_takes_cloth_anywhere_over_it(name, offset, grabbed):
    task, st = _reset_once(name)
    d = st.data
    item = task.item_body[0]
    site = d.xpos[item] + d.xmat[item] @ jnp.array([0.0, offset, 0.0])  # sideways in the item's frame
    st = dataclasses.replace(st, data=d.replace(site_xpos=d.site_xpos.at[task.site].set(site)))
    action = task.hold_action(st.data).at[-1].set(1.0)  # close the gripper
    after, _ = task.decide(st, action)
    assert (int(after.held) == 0) == grabbed


def test_start_jitter_varies_the_arm_start_and_the_expert_still_succeeds():
    home = household.make("dishes_in_sink", image_size=8)
    jit = household.make("dishes_in_sink", image_size=8, start_jitter=0.3)
    keys = jax.random.split(jax.random.key(4), 6)
    q0 = np.asarray(jax.vmap(home.initial)(keys)[1])[:, home.arm_qadr]
    q1 = np.asarray(jax.vmap(jit.initial)(keys)[1])[:, jit.arm_qadr]
    np.testing.assert_allclose(q0, np.broadcast_to(home.home, q0.shape), atol=1e-6)
    off = q1 - home.home
    assert np.all(np.abs(off) <= 0.3 + 1e-6) and off.std(0).min() > 0.05  # every joint moves, per episode
    res = evaluate.run(
        evaluate.EvalConfig(task="dishes_in_sink", n_episodes=4, video_episodes=0, image_size=8),
        evaluate.expert_policy(jit),
        task=jit,
    )
    assert res["rubric"]["success"].all()
    with pytest.raises(ValueError, match="start_jitter"):
        household.make("dishes_in_sink", image_size=8, start_jitter=0.9)


def test_observe_batch_equals_vmap_of_observe():
    """The CPU's grouped `lax.map` (a batch of 6: one group short) gives the vmap's images and state."""
    t = task("dishes_in_sink")
    state = host.HostSim(t).reset(jax.random.split(jax.random.key(3), 6))
    want = jax.jit(jax.vmap(t.observe))(state)
    got = jax.jit(t.observe_batch)(state)
    assert jax.tree.structure(want) == jax.tree.structure(got)
    for a, b in zip(jax.tree.leaves(want), jax.tree.leaves(got), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert float(np.std(np.asarray(got["images"]["base_0_rgb"]))) > 0.01  # a real image, not a constant


def test_drawer_and_item_are_in_the_base_cameras_view_and_opening_shows():
    """The Panda's base camera was framed on the counter slots and the sink only: the cabinet, its
    handle and the open drawer lay outside the picture, and opening the drawer changed no pixel of it
    (session 18), so nothing but the robot state could tell where the handle was or whether the drawer
    had opened. With a drawer the camera now frames the slots and the cabinet, and the drawer is dark
    wood, so opening it makes a dark patch beside the cabinet's grey top."""
    import copy

    import mujoco

    from embodiments.sim import scene

    # The presets' fixed palette (a random one tints the drawer as well).
    t = household.make("items_in_drawer", split="eval", image_size=32, palette="fixed")
    cid = t.cams["base_0_rgb"]
    half = np.tan(np.deg2rad(t.mj_model.cam_fovy[cid]) / 2)
    st = host.HostSim(t).reset(jax.random.split(jax.random.key(5), 8))
    images = jax.jit(jax.vmap(t.images))
    m = copy.deepcopy(t.mj_model)
    opened = []
    for i in range(8):
        m.body_pos[:] = st.layout.body_pos[i]
        d = mujoco.MjData(m)
        d.qpos[:] = st.data.qpos[i]
        d.qpos[t.drawer_qadr] = 0.9 * scene.DRAWER_TRAVEL
        mujoco.mj_forward(m, d)
        rot = d.cam_xmat[cid].reshape(3, 3)  # camera axes in the world: x right, y up, -z forward
        handle = d.site_xpos[t.handle_site]  # where the hand pulls, the drawer open
        for p in (st.data.xpos[i, t.item_body[0]], handle, st.data.site_xpos[i, t.handle_site]):
            c = rot.T @ (p - d.cam_xpos[cid])
            u, v = c[0] / -c[2], c[1] / -c[2]
            assert c[2] < 0 and abs(u) < 0.9 * half and abs(v) < 0.9 * half, (i, p, u, v, half)
        opened.append(host.host_data(m, d))
    st_open = dataclasses.replace(st, data=jax.tree.map(lambda *x: np.stack(x), *opened))
    a, b = (np.asarray(images(s)["base_0_rgb"]) for s in (st, st_open))
    changed = (np.abs(a - b).max(-1) > 0.08).sum((1, 2))  # > 10 of 255 levels, in [-1, 1]
    assert changed.min() >= 16, changed  # of 1 024 pixels; the sink's framing: 0
    # ... and by enough to see at 32 px: the dark drawer against the grey cabinet top (session 19; the
    # grey drawer's opening moved the mean pixel by ~1.2 of 255 levels, this one by ~6).
    mean_change = np.abs(a - b).mean((1, 2, 3)) * 127.5
    assert mean_change.min() > 3.0, mean_change


def test_missed_grasps_count_each_grasp_on_nothing_once():
    """Holding the arm at home (high over the counter) and closing the gripper twice, with a pause to
    reopen: two grasps on nothing, both before any pick; the closed steps in between do not count."""
    t = task("dishes_in_sink")
    closed = [1.0] * 5 + [0.0] * 10 + [1.0] * 5  # 20 control steps
    calls = iter(range(len(closed)))

    def policy(obs, key):
        action = np.array(obs["state"], np.float32)  # hold the joints (the state's layout is the action's)
        action[:, -1] = closed[next(calls)]
        return action[:, None]

    res = evaluate.run(
        evaluate.EvalConfig(
            task="dishes_in_sink", n_episodes=2, execute=1, horizon=len(closed), video_episodes=0,
            image_size=8, backend="host",
        ),
        evaluate.blind(policy),
        task=t,
    )  # fmt: skip
    r = res["rubric"]
    assert not r["picked"].any()
    np.testing.assert_array_equal(r["missed_grasps"], [2, 2])
    np.testing.assert_array_equal(r["missed_before_pick"], [2, 2])
