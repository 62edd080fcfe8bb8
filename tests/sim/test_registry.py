"""The simulated robots agree with their embodiment registry records: control rate, joints and their
order in the robot vector, joint limits, base speed limits, cameras and their mounts, dims.

Known, documented deviations are listed here (and in embodiments/sim/robots.py) so that any new
drift fails: TIAGo's sim gripper is a parallel gripper standing in for the record's Hey5 hand
(`hand_mrl_joint`), and it has a wrist camera the record does not declare.
"""

import mujoco
import numpy as np
import pytest

import embodiments
from embodiments.sim import robots, scene

NAMES = tuple(robots.ROBOTS)
SIM_ONLY_CAMERAS = {"panda": (), "tiago": ("left_wrist_0_rgb",)}
GRIPPER_STAND_IN = {"tiago": ("hand_mrl_joint", "gripper_left_finger_joint")}


@pytest.mark.parametrize("name", NAMES)
def test_control_rate_is_the_records(name):
    r, rec = robots.ROBOTS[name], embodiments.get(name)
    assert r.control_hz == rec.control_rate_hz
    m = robots.robot_model(name)
    # The physics timestep divides the control period exactly.
    assert 1.0 / (r.substeps * m.opt.timestep) == pytest.approx(rec.control_rate_hz, rel=1e-9)
    assert m.opt.timestep <= 0.01
    assert scene.build(scene.SceneConfig(robot=name)).opt.timestep == m.opt.timestep


@pytest.mark.parametrize("name", NAMES)
def test_joints_and_vector_layout(name):
    r, rec = robots.ROBOTS[name], embodiments.get(name)
    (arm,) = rec.arms
    assert r.arm_joints == arm.joints
    assert (r.torso_joint,) == (rec.torso or (None,))
    assert r.holonomic_base == (rec.base is not None)
    if rec.base is not None:  # a command within the record's limits is never clipped by the sim
        assert r.max_linear >= rec.base.max_linear and r.max_angular >= rec.base.max_angular
    if name in GRIPPER_STAND_IN:
        assert (arm.gripper, r.gripper_joints[0]) == GRIPPER_STAND_IN[name]
    else:
        assert r.gripper_joints[0] == arm.gripper
    # The sim vector holds the record's dims in the sim's order; `registry_order` maps between them.
    labels = robots.vector_names(r)
    assert len(labels) == r.action_dim == r.state_dim
    order = robots.registry_order(r)
    assert sorted(order.tolist()) == list(range(r.action_dim))
    pytest.importorskip("pinocchio")
    built = embodiments.build(name)
    assert built.dim == r.action_dim
    assert tuple(labels[i] for i in order) == built.names


@pytest.mark.parametrize("name", NAMES)
def test_joint_limits_match_the_urdf_record(name):
    pytest.importorskip("pinocchio")
    r, built = robots.ROBOTS[name], embodiments.build(name)
    m = robots.robot_model(name)
    for j in r.arm_joints + ((r.torso_joint,) if r.torso_joint else ()):
        i = built.names.index(next(n for n in built.names if n.endswith("/" + j)))
        lo, hi = m.jnt_range[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j)]
        np.testing.assert_allclose([lo, hi], [built.lower[i], built.upper[i]], atol=1e-6, err_msg=j)


@pytest.mark.parametrize("name", NAMES)
def test_cameras_and_mounts(name):
    r, rec = robots.ROBOTS[name], embodiments.get(name)
    m = scene.build(scene.SceneConfig(robot=name))
    sim_slots = (r.base_camera, r.wrist_camera)
    assert set(sim_slots) == {c.slot for c in rec.cameras} | set(SIM_ONLY_CAMERAS[name])
    for cam in rec.cameras:
        cid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, cam.slot)
        assert cid >= 0, cam.slot
        body = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, int(m.cam_bodyid[cid]))
        assert body == (cam.frame or "world"), (cam.slot, body)
