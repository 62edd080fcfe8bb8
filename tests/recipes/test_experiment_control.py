"""End-effector control of the main job's Panda tasks: same expert, Cartesian in, Cartesian out."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from embodiments.sim import experts, host
from recipes import evaluate, experiment_control


def test_ee_task_shapes_state_and_masks():
    task = experiment_control.make_task("dishes_in_sink", "ee", image_size=16)
    assert task.action_dim == 4 and experiment_control.control_of(task) == "ee"
    sim = host.HostSim(task)
    state = sim.reset(jax.random.split(jax.random.key(0), 2))
    s = np.asarray(jax.vmap(task.proprio)(state))
    site = np.asarray(state.data.site_xpos)[:, task.site]
    np.testing.assert_allclose(s[:, :3], site, atol=1e-6)  # the state is the grasp site, xyz
    assert not experiment_control.relative_dims(4, False, "ee").any()
    assert experiment_control.relative_dims(8, False).tolist() == [True] * 7 + [False]
    with pytest.raises(ValueError, match="shape"):
        task.decide(jax.tree.map(lambda x: x[0], state), np.zeros(8, np.float32))
    one = experiment_control.make_task("dishes_in_sink", "ee", n_items=1, image_size=8)
    assert one.n_items == 1 and one.max_points == 2
    with pytest.raises(ValueError, match="control"):
        experiment_control.make_task("dishes_in_sink", "velocity")


def test_mobile_ee_task_targets_ride_with_the_base():
    """The TIAGo in end-effector control: `[vx, vy, yaw rate, x, y, z, gripper]` with the grasp
    site's target in the base frame; the state is the base velocity, the site in the base frame and
    the gripper. Driving with a fixed base-frame target keeps the hand in place on the robot."""
    task = experiment_control.make_task("laundry_in_basket", "ee", image_size=8)
    assert task.action_dim == 7 and experiment_control.control_of(task) == "ee"
    sim = host.HostSim(task)
    state = sim.reset(jax.random.split(jax.random.key(0), 2))
    s = np.asarray(jax.vmap(task.proprio)(state))
    assert s.shape == (2, 7)
    np.testing.assert_allclose(s[:, 3:6], np.asarray(state.data.site_xpos)[:, task.site], atol=1e-5)
    with pytest.raises(ValueError, match=r"shape \(7,\)"):
        task.decide(jax.tree.map(lambda x: x[0], state), np.zeros(12, np.float32))
    target = np.array([*experts.STOW], np.float32)
    act = np.tile(np.array([0.0, 0.0, 0.0, *target, 0.0], np.float32), (2, 1))
    for _ in range(25):  # the hand reaches the stow point, standing
        state = sim.step(state, act)
    act[:, 0], act[:, 2] = 0.4, 0.5  # then drives forward while turning left
    for _ in range(10):
        state = sim.step(state, act)
    base = np.asarray(state.data.qpos)[:, task.base_qadr]
    assert np.all(base[:, 0] > 0.1) and np.all(base[:, 2] > 0.2)  # it moved and turned
    s = np.asarray(jax.vmap(task.proprio)(state))
    np.testing.assert_allclose(s[:, 3:6], np.tile(target, (2, 1)), atol=0.03)  # the hand rode along
    pol = experiment_control.random_policy(task, horizon=3)
    a = np.asarray(pol({"state": s}, jax.random.key(1)))
    assert a.shape == (2, 3, 7) and np.all(np.abs(a[..., :3]) <= evaluate.RANDOM_BASE)
    # The expert records base commands as the sim runs them (clipped to the robot's limits).
    ex = jax.jit(jax.vmap(experts.expert(task, cartesian=True)))
    state = sim.reset(jax.random.split(jax.random.key(2), 2))
    r = task.robot
    for _ in range(4):
        a = np.asarray(ex(state)[0])
        assert np.all(np.abs(a[:, :2]) <= r.max_linear + 1e-6)
        assert np.all(np.abs(a[:, 2]) <= r.max_angular + 1e-6)
        state = sim.step(state, a)


def test_cartesian_steps_move_the_hand_and_replay_the_joint_expert():
    joint = experiment_control.make_task("language_following", "joint", image_size=16)
    ee = experiment_control.make_task("language_following", "ee", image_size=16)
    keys = jax.random.split(jax.random.key(1), 2)
    sj, se = host.HostSim(joint), host.HostSim(ee)
    state_j, state_e = sj.reset(keys), se.reset(keys)
    ex_j = jax.jit(jax.vmap(experts.expert(joint)))
    ex_e = jax.jit(jax.vmap(experts.expert(ee, cartesian=True)))
    ec_lo, ec_hi = (np.asarray(w) for w in experiment_control.WORKSPACE)
    for _ in range(6):
        a_e = np.asarray(ex_e(state_e)[0])
        assert a_e.shape == (2, 4) and np.all((a_e[:, :3] > ec_lo) & (a_e[:, :3] < ec_hi))
        state_j = sj.step(state_j, np.asarray(ex_j(state_j)[0]))
        state_e = se.step(state_e, a_e)
    np.testing.assert_allclose(state_e.data.qpos, state_j.data.qpos, atol=1e-4)
    # A target above the hand raises it.
    z0 = state_e.data.site_xpos[:, ee.site, 2].copy()
    up = np.concatenate([state_e.data.site_xpos[:, ee.site] + [0, 0, 0.1], np.zeros((2, 1))], 1)
    for _ in range(3):
        state_e = se.step(state_e, up.astype(np.float32))
    assert np.all(state_e.data.site_xpos[:, ee.site, 2] > z0 + 0.02)


def test_target_repeats_record_each_scene_once_per_named_item():
    task = experiment_control.make_task("language_following", "ee", image_size=8, horizon=6)
    eps, initial = experiment_control.generate_demos(task, 3, seed=1, target_repeats=2)
    assert len(eps) == 6
    xy = initial.data.xpos[:, task.item_body, :2]
    for i in range(3):  # a pair shares the scene, names two different items and acts differently
        np.testing.assert_array_equal(xy[2 * i], xy[2 * i + 1])
        assert initial.target[2 * i] != initial.target[2 * i + 1]
        assert eps[2 * i]["prompt"] != eps[2 * i + 1]["prompt"]
        assert np.abs(eps[2 * i]["actions"] - eps[2 * i + 1]["actions"]).max() > 0.01
    assert not np.array_equal(xy[0], xy[2])  # while the pairs differ from each other
    with pytest.raises(ValueError, match="target_repeats"):
        experiment_control.generate_demos(task, 2, seed=1, target_repeats=6)
    dishes = experiment_control.make_task("dishes_in_sink", "ee", image_size=8, horizon=1)
    with pytest.raises(ValueError, match="target_repeats"):
        experiment_control.generate_demos(dishes, 2, seed=1, target_repeats=2)


def test_demos_name_random_items_in_training_and_random_policy_shapes():
    task = experiment_control.make_task("language_following", "ee", image_size=8, horizon=1)
    _, initial = experiment_control.generate_demos(task, 12, seed=0)
    farthest = np.argmax(np.linalg.norm(initial.data.xpos[:, task.item_body, :2], axis=-1), axis=-1)
    assert np.any(initial.target != farthest) and len(set(initial.target.tolist())) > 1
    pol = experiment_control.random_policy(task, horizon=3)
    a = np.asarray(pol({"state": np.zeros((2, 4))}, jax.random.key(0)))
    lo, hi = (np.asarray(w) for w in experiment_control.WORKSPACE)
    assert a.shape == (2, 3, 4) and np.all((a[..., :3] >= lo) & (a[..., :3] <= hi))


def test_hand_noise_moves_the_executed_hand_target_only_away_from_it():
    from types import SimpleNamespace

    task = experiment_control.make_task("language_following", "ee", image_size=8, horizon=1)
    perturb = experiment_control.hand_noise(task, 3, 0.05, seed=0)
    site = np.zeros((3, len(task.mj_model.site_bodyid), 3))
    actions = np.array([[0.3, 0.0, 0.2, 1.0], [0.0, 0.0, 0.01, 0.0], [0.0, 0.0, 0.2, 1.0]], np.float32)
    before = actions.copy()
    out = perturb(0, actions, SimpleNamespace(data=SimpleNamespace(site_xpos=site)))
    np.testing.assert_array_equal(out[:, 3], actions[:, 3])  # the gripper as the expert commands it
    np.testing.assert_array_equal(out[1], actions[1])  # its target 1 cm from the hand: no noise
    assert np.abs(out[[0, 2], :3] - actions[[0, 2], :3]).max() > 1e-4  # 20-30 cm away: the full noise
    np.testing.assert_array_equal(actions, before)  # the recorded actions untouched
    laundry = experiment_control.make_task("laundry_in_basket", "ee", image_size=8, horizon=1)
    with pytest.raises(ValueError, match="hand noise: expected an end-effector controlled static arm"):
        experiment_control.hand_noise(laundry, 2, 0.02, seed=0)
    with pytest.raises(ValueError, match="hand noise: expected a scale >= 0"):
        experiment_control.hand_noise(task, 2, -0.01, seed=0)


def test_noisy_demos_leave_the_experts_path_and_still_succeed():
    task = experiment_control.make_task("language_following", "ee", image_size=8, horizon=60)
    clean, _ = experiment_control.generate_demos(task, 4, seed=2)
    noisy, _ = experiment_control.generate_demos(task, 4, seed=2, noise=0.04)
    gap = max(np.abs(a["state"][:, :3] - b["state"][:, :3]).max() for a, b in zip(clean, noisy, strict=True))
    assert gap > 0.01  # the hand went elsewhere
    assert sum(e["success"] for e in noisy) >= 3, [e["success"] for e in noisy]
    zero, _ = experiment_control.generate_demos(task, 4, seed=2, noise=0.0)
    np.testing.assert_array_equal(zero[0]["actions"], clean[0]["actions"])


def test_preset_demo_noise_names_what_it_cannot_take():
    import dataclasses

    from recipes import experiment

    p = experiment.preset("tiny")
    assert dataclasses.replace(p, demo_noise={"dishes_in_sink": 0.04}).demo_noise == {"dishes_in_sink": 0.04}
    for bad, match in (
        ({"laundry_in_basket": 0.02}, r"demo_noise: expected end-effector controlled static-arm tasks"),
        ({"dishes_in_sink": 0.5}, r"demo_noise: expected scales in \[0, 0.2\] m"),
        ({"nope": 0.1}, r"demo_noise: \['nope'\] are not in Preset.tasks"),
    ):
        with pytest.raises(ValueError, match=match):
            dataclasses.replace(p, demo_noise=bad)
