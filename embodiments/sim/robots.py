"""Robots in MuJoCo, converted from the registry's URDFs with `mujoco.MjSpec`.

Notable features / deviations:
- Kinematics and inertias come from the example-robot-data URDF; the URDF's visual and collision
  meshes are dropped before loading (they are `.dae` under `package://` and meshes make MJX slow).
  Each link gets a capsule from its origin to each child origin, for images and video only.
- The robot collides with nothing (contype = conaffinity = 0): grasping is a kinematic attach (see
  tasks.py), and the scripted experts keep clear of fixtures. Arms can pass through the counter.
- Joints we do not actuate are frozen (URDF `fixed`); mimic tags are dropped.
- Every robot body has gravity compensation, and each actuated joint a position servo (kp) with
  joint damping, which MuJoCo's Euler integrator treats implicitly, so 10 ms steps stay stable.
- TIAGo's hand is replaced by a two-finger parallel gripper of boxes (the URDF hand has 36 joints),
  and its differential-drive base by planar x, y, yaw joints driven by velocity servos (holonomic).
- Each robot has a site `grasp` at the fingertip centre whose +z is the approach direction.

Agreement with the embodiment registry (`embodiments.get(name)`, tested in tests/sim/test_registry.py):
arm joints, torso joint, base presence, the control rate and the cameras' slots and mount frames
are read from the record; the base speed clip is the sim's own, at or above the record's limits.
The physics timestep is the largest one <= 10 ms that divides the control period (Panda 15 Hz:
7 substeps of 1/105 s; TIAGo 20 Hz: 5 of 10 ms).
The sim's vector order differs from the registry's robot vector: the sim (and the experts, demos
and recipes built on it) uses `[base vx, vy, yaw rate][torso][arm joints][gripper]`, the registry
`[arm joints][gripper][torso][base]`; `registry_order(robot)` is the permutation between them.
The sim's gripper dim is a command in [0, 1] (1 = closed), the registry's the finger joint position.
Known deviations (documented, asserted by the test): TIAGo's parallel gripper stands in for the
record's Hey5 hand (`hand_mrl_joint`), and TIAGo has a wrist camera (`left_wrist_0_rgb` on the
gripper) that its record does not declare.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import pathlib
import xml.etree.ElementTree as ET

import mujoco
import numpy as np

from embodiments.registry import get as record

MAX_TIMESTEP = 0.01  # physics step bound (s); the step actually used divides the control period


@dataclasses.dataclass(frozen=True, kw_only=True)
class SimRobot:
    """One robot's simulation constants (joint layout mirrors the embodiment record)."""

    name: str
    urdf: str  # path under example-robot-data/robots
    arm_joints: tuple[str, ...]
    gripper_joints: tuple[str, ...]
    gripper_open: float  # finger joint position when open (closed is 0)
    torso_joint: str | None = None
    fixed_joints: tuple[tuple[str, float], ...] = ()  # actuated, held at a constant target (head)
    holonomic_base: bool = False
    root_body: str
    home: tuple[float, ...]  # arm (+ torso first, if any) joint positions at reset
    capsule_radius: float
    kp: float = 400.0
    damping: float = 40.0
    armature: float = 0.1
    base_camera: str  # name (= model image slot) of the fixed / head camera
    wrist_camera: str
    base_camera_mount: str | None  # body the base camera is on; None: fixed in the world
    wrist_camera_mount: str
    control_hz: float
    # Base speed clip (m/s, rad/s) of a holonomic base. Kept above the record's limits (TIAGo
    # 0.5 / 1.0): every command the registry's safety clip lets through runs unchanged here, and
    # the laundry expert, tuned at these values, drops from 63/64 to 60/64 at the record's.
    max_linear: float = 0.0
    max_angular: float = 0.0
    prune_bodies: tuple[str, ...] = ()

    def __post_init__(self):
        n = len(self.arm_joints) + (self.torso_joint is not None)
        if len(self.home) != n:
            raise ValueError(f"SimRobot {self.name}: home has {len(self.home)} values, expected {n}")
        if not self.control_hz > 0:
            raise ValueError(f"SimRobot {self.name}: control_hz must be > 0, got {self.control_hz}")

    @property
    def substeps(self) -> int:
        """Physics steps per control step."""
        return math.ceil(1.0 / (self.control_hz * MAX_TIMESTEP) - 1e-9)

    @property
    def timestep(self) -> float:
        return 1.0 / (self.control_hz * self.substeps)

    @property
    def action_dim(self) -> int:
        """Base velocity (3) + torso (1) + arm joint targets + gripper (1, 0 open .. 1 closed)."""
        return 3 * self.holonomic_base + (self.torso_joint is not None) + len(self.arm_joints) + 1

    @property
    def state_dim(self) -> int:
        return self.action_dim


def urdf_path(relative: str) -> pathlib.Path:
    """Resolves a path under example-robot-data/robots with the registry's resolver (any venv)."""
    from embodiments.urdf import example_robot_data_dir

    p = example_robot_data_dir() / "robots" / relative
    if not p.exists():
        raise FileNotFoundError(f"URDF {relative!r} not found under {example_robot_data_dir() / 'robots'}")
    return p


def _from_record(name: str, *, gripper_joints: tuple[str, ...] | None = None, **sim) -> SimRobot:
    """A SimRobot whose joints, rate, base limits and cameras come from the registry record."""
    rec = record(name)
    if len(rec.arms) != 1:
        raise ValueError(f"SimRobot {name}: the sim builds single-arm robots, the record has {len(rec.arms)}")
    (arm,) = rec.arms
    base_cam, wrist_cam = rec.camera_for("base_0_rgb"), rec.camera_for("left_wrist_0_rgb")
    if base_cam is None:
        raise ValueError(f"SimRobot {name}: the record has no camera for slot base_0_rgb")
    if wrist_cam is not None:
        sim.setdefault("wrist_camera_mount", wrist_cam.frame)
    if gripper_joints is None:  # the record's gripper joint and its (URDF-mimic) partner
        gripper_joints = (arm.gripper, *sim.pop("partner_fingers"))
    return SimRobot(
        name=name,
        arm_joints=arm.joints,
        gripper_joints=gripper_joints,
        torso_joint=rec.torso[0] if rec.torso else None,
        holonomic_base=rec.base is not None,
        control_hz=rec.control_rate_hz,
        base_camera=base_cam.slot,
        base_camera_mount=base_cam.frame,
        wrist_camera="left_wrist_0_rgb",
        **sim,
    )


def vector_names(robot: SimRobot) -> tuple[str, ...]:
    """Labels of the sim's action / state dims in the registry's naming (`embodiments.Robot.names`);
    the gripper dim carries the record's gripper joint (TIAGo: the hand the sim gripper stands in for)."""
    arm = record(robot.name).arms[0]
    out = ["base/vx", "base/vy", "base/yaw_rate"] if robot.holonomic_base else []
    out += [f"torso/{robot.torso_joint}"] if robot.torso_joint else []
    out += [f"{arm.name}_arm/{j}" for j in robot.arm_joints]
    out.append(f"{arm.name}_gripper/{arm.gripper}")
    return tuple(out)


def registry_order(robot: SimRobot) -> np.ndarray:
    """Indices `p` with `registry_vector = sim_vector[..., p]` (and `sim = registry[..., argsort(p)]`)."""
    names = vector_names(robot)

    def rank(i: int) -> tuple[int, int]:
        group = names[i].split("/")[0]  # "base", "torso", "<arm>_arm", "<arm>_gripper"
        kind = group if group in ("base", "torso") else group.rsplit("_", 1)[1]
        return {"arm": 0, "gripper": 1, "torso": 2, "base": 3}[kind], i

    return np.array(sorted(range(len(names)), key=rank), np.int32)


PANDA = _from_record(
    "panda",
    urdf="panda_description/urdf/panda.urdf",
    partner_fingers=("panda_finger_joint2",),
    gripper_open=0.04,
    root_body="panda_link0",
    home=(0.0, -0.4, 0.0, -2.2, 0.0, 1.8, 0.785),
    capsule_radius=0.04,
)

TIAGO = _from_record(
    "tiago",
    # The record's tiago.urdf carries the 36-joint Hey5 hand; the sim uses the hand-less variant
    # with its own parallel gripper (same arm, torso and head chain).
    urdf="tiago_description/robots/tiago_no_hand.urdf",
    gripper_joints=("gripper_left_finger_joint", "gripper_right_finger_joint"),
    gripper_open=0.04,
    fixed_joints=(("head_1_joint", 0.0), ("head_2_joint", -0.75)),
    root_body="base_footprint",
    home=(0.15, 0.2, -1.34, -0.2, 1.94, -1.57, 1.37, 0.0),
    capsule_radius=0.045,
    wrist_camera_mount="gripper_link",  # not in the record (TIAGo has no wrist camera)
    max_linear=0.6,
    max_angular=1.2,
    prune_bodies=(
        "base_antenna_left_link",
        "base_antenna_right_link",
        "base_imu_link",
        "rgbd_laser_link",
        "caster_front_right_1_link",
        "caster_front_left_1_link",
        "caster_back_right_1_link",
        "caster_back_left_1_link",
        "wheel_right_link",
        "wheel_left_link",
    ),
)

ROBOTS = {r.name: r for r in (PANDA, TIAGO)}


def _fix_inertia(it: ET.Element) -> None:
    # Some TIAGo links carry inertias that are not positive definite; MuJoCo refuses them.
    names = (("ixx", "ixy", "ixz"), ("ixy", "iyy", "iyz"), ("ixz", "iyz", "izz"))
    inertia = np.array([[float(it.get(a, 0.0)) for a in row] for row in names])
    if np.linalg.eigvalsh(inertia).min() <= 1e-9:
        diag = max(float(np.trace(inertia)) / 3.0, 1e-5)
        for a in ("ixx", "iyy", "izz"):
            it.set(a, repr(diag))
        for a in ("ixy", "ixz", "iyz"):
            it.set(a, "0")


def _urdf_without_meshes(robot: SimRobot) -> str:
    root = ET.parse(urdf_path(robot.urdf)).getroot()
    keep = set(robot.arm_joints) | {j for j, _ in robot.fixed_joints}
    keep |= {robot.torso_joint} if robot.torso_joint else set()
    keep |= set(robot.gripper_joints)
    for link in root.findall("link"):
        for tag in ("visual", "collision"):
            for e in link.findall(tag):
                link.remove(e)
        for it in link.findall("inertial/inertia"):
            _fix_inertia(it)
    for joint in root.findall("joint"):
        if joint.get("name") not in keep:
            joint.set("type", "fixed")
        for e in joint.findall("mimic"):
            joint.remove(e)
    for tag in ("transmission", "gazebo"):
        for e in root.findall(tag):
            root.remove(e)
    mj = ET.SubElement(root, "mujoco")
    ET.SubElement(mj, "compiler", balanceinertia="true", discardvisual="false", fusestatic="false")
    return ET.tostring(root, encoding="unicode")


def _add_tiago_gripper(spec: mujoco.MjSpec, robot: SimRobot) -> None:
    tool = spec.body("arm_tool_link")
    # The tool link's +x is the approach direction; fingers open along its y.
    palm = tool.add_body(name="gripper_link", pos=[0.02, 0, 0], mass=0.3, inertia=[5e-4] * 3)
    palm.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.02, 0.05, 0.02], rgba=[0.2, 0.2, 0.2, 1])
    for side, sign in (("left", 1.0), ("right", -1.0)):
        f = palm.add_body(name=f"gripper_{side}_finger_link", pos=[0.07, 0, 0], mass=0.05, inertia=[1e-5] * 3)
        f.add_joint(
            name=f"gripper_{side}_finger_joint",
            type=mujoco.mjtJoint.mjJNT_SLIDE,
            axis=[0, sign, 0],
            range=[0, robot.gripper_open],
        )
        f.add_geom(
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[0.05, 0.006, 0.015],
            pos=[0, 0.006 * sign, 0],
            rgba=[0.3] * 3 + [1],
        )
    s = np.sqrt(0.5)
    palm.add_site(name="grasp", pos=[0.11, 0, 0], quat=[s, 0, s, 0])  # site z = tool x
    mount = spec.body(robot.wrist_camera_mount)
    mount.add_camera(name=robot.wrist_camera, pos=[-0.02, 0, 0.08], quat=[0.5, -0.5, 0.5, -0.5], fovy=70)


def _segment_distance(a: np.ndarray, b: np.ndarray, p: np.ndarray) -> float:
    """Distance from point `p` to the segment a-b."""
    ab = b - a
    t = np.clip(np.dot(p - a, ab) / max(float(np.dot(ab, ab)), 1e-12), 0.0, 1.0)
    return float(np.linalg.norm(a + t * ab - p))


def _add_capsules(spec: mujoco.MjSpec, robot: SimRobot) -> None:
    """One capsule per link segment (parent origin to child origin), except segments whose capsule
    would hold the robot-mounted base camera: the TIAGo's head camera sat inside its head links'
    capsules, and ray casting from there saw only the inside of the head (every `base_0_rgb` frame of
    the laundry task). The wrist cameras keep their view of the hand, as before."""
    colours = ([0.9, 0.9, 0.92, 1.0], [0.25, 0.25, 0.28, 1.0])
    m = spec.compile()  # the segments' and the camera's positions at qpos0 (before any capsule)
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    mujoco.mj_camlight(m, d)  # camera poses (mj_kinematics leaves them at zero)
    cams = []
    if robot.base_camera_mount is not None:
        cams.append(d.cam_xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, robot.base_camera)].copy())
    xpos = lambda b: d.xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, b.name)]
    clearance = robot.capsule_radius  # inside the capsule
    for i, body in enumerate(spec.bodies[1:]):
        children = [c for c in spec.bodies if c.parent is body]
        for c in children:
            p = np.asarray(c.pos, float)
            if any(_segment_distance(xpos(body), xpos(c), q) < clearance for q in cams):
                continue
            if np.linalg.norm(p) > 0.02:
                body.add_geom(
                    type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                    fromto=[0, 0, 0, *p],
                    size=[robot.capsule_radius, 0, 0],
                    rgba=colours[i % 2],
                    group=1,
                )


def build_robot(robot: SimRobot) -> mujoco.MjSpec:
    """Robot-only spec: URDF kinematics, capsule geometry, actuators, cameras, `grasp` site."""
    spec = mujoco.MjSpec.from_string(_urdf_without_meshes(robot))
    spec.option.timestep = robot.timestep
    for name in robot.prune_bodies:
        spec.delete(spec.body(name))
    if robot.name == "tiago":
        _add_tiago_gripper(spec, robot)
        base = spec.body("base_footprint")
        base.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.25, 0.25, 0.14], pos=[0, 0, 0.15], group=1)
        base.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.1, 0.1, 0.3], pos=[-0.06, 0, 0.55], group=1)
        head = spec.body(robot.base_camera_mount)
        # Optical frames look along +z with y down; MuJoCo cameras look along -z with y up.
        head.add_camera(name=robot.base_camera, quat=[0, 1, 0, 0], fovy=60)
        for axis, jname in (([1, 0, 0], "base_x"), ([0, 1, 0], "base_y")):
            base.add_joint(name=jname, type=mujoco.mjtJoint.mjJNT_SLIDE, axis=axis)
        base.add_joint(name="base_yaw", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, 1])
        base.mass, base.fullinertia, base.inertia = 40.0, [np.nan] * 6, [2.0, 2.0, 2.0]
    else:
        tcp = spec.body("panda_hand_tcp")
        tcp.add_site(name="grasp", pos=[0, 0, -0.01])
        hand = spec.body("panda_hand")
        hand.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.02, 0.09, 0.03], pos=[0, 0, 0.03], group=1)
        for f in ("panda_leftfinger", "panda_rightfinger"):
            spec.body(f).add_geom(
                type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.01, 0.008, 0.025], pos=[0, 0.01, 0.03], group=1
            )
        spec.body(robot.wrist_camera_mount).add_camera(
            name=robot.wrist_camera, pos=[0.06, 0, 0.0], quat=[0, 0, 1, 0], fovy=70
        )
    _add_capsules(spec, robot)
    for g in spec.geoms:
        g.contype, g.conaffinity = 0, 0
    for b in spec.bodies[1:]:
        b.gravcomp = 1.0
    joints = list(robot.arm_joints) + list(robot.gripper_joints) + [j for j, _ in robot.fixed_joints]
    joints += [robot.torso_joint] if robot.torso_joint else []
    for name in joints:
        j = spec.joint(name)
        j.damping, j.armature = [robot.damping, 0, 0], robot.armature
        # The URDF effort limit (12 Nm on the Panda wrist) with this damping caps speed at 0.3 rad/s.
        j.actfrclimited = mujoco.mjtLimited.mjLIMITED_FALSE
        kp = 2 * robot.kp if name in robot.gripper_joints or name == robot.torso_joint else robot.kp
        a = spec.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        a.set_to_position(kp=kp)
        a.ctrllimited, a.ctrlrange = mujoco.mjtLimited.mjLIMITED_FALSE, [0, 0]
        a.forcelimited = mujoco.mjtLimited.mjLIMITED_FALSE
    if robot.holonomic_base:
        for name in ("base_x", "base_y", "base_yaw"):
            j = spec.joint(name)
            j.damping, j.armature = [0.0, 0, 0], 1.0
            a = spec.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
            a.set_to_velocity(kv=400.0)
    return spec


@functools.cache
def robot_model(name: str) -> mujoco.MjModel:
    """The robot alone, compiled (for tests and inspection)."""
    return build_robot(ROBOTS[name]).compile()
