"""MuJoCo scene: table, Panda (from the example-robot-data URDF), cameras, lights, the simulated hand,
a calibration board, and one task's objects. `SimWorld` wraps model + data with the helpers the
expert, the human, the replay and the renderer need.

Collision groups (contype/conaffinity bits): 1 = world and objects, 2 = robot, 4 = hand.
The robot does not collide with itself or with the hand; everything collides with objects.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import warnings

import mujoco
import numpy as np


from pipeline.sim import hand as hand_model
from pipeline.sim.cameras import DEFAULT_CAMERAS, CameraSpec
from pipeline.sim.robot_model import ARM_JOINTS, HOME_Q, PandaKinematics, panda_urdf_for_mujoco

if TYPE_CHECKING:
    from pipeline.sim.tasks.base import Task


# MuJoCo prints "WARNING: Attaching a spec with an empty prefix may prevent the model from being saved correctly."
# from C on every world built (the Panda is attached with an empty prefix on purpose, so joint names stay the
# URDF's); warnings.catch_warnings does not reach a C-level print, MuJoCo's user warning callback does. Every
# other MuJoCo warning goes on to Python's `warnings`.
KNOWN_HARMLESS_MUJOCO_WARNINGS = ("Attaching a spec with an empty prefix",)


RENDER_SAMPLES = 0  # MSAA samples of the offscreen buffer (demo videos and rollouts alike)


def _mujoco_warning(message: str) -> None:
    if any(text in message for text in KNOWN_HARMLESS_MUJOCO_WARNINGS):
        return
    warnings.warn(f"MuJoCo: {message.strip()}", RuntimeWarning, stacklevel=2)


def silence_known_mujoco_warnings() -> None:
    """Install the filter as MuJoCo's warning callback in this process (idempotent; done at import)."""
    mujoco.set_mju_user_warning(_mujoco_warning)


silence_known_mujoco_warnings()

PHYSICS_DT = 0.002
CONTROL_DT = 0.02  # 50 Hz control
ARM_KP = np.array([4500, 4500, 3500, 3500, 2000, 2000, 2000], dtype=float)
ARM_DAMPING = np.array([40, 40, 30, 30, 8, 8, 8], dtype=float)
GRIPPER_KP = 1500.0
BOARD_PARK = np.array([0.0, 0.0, -5.0])
HAND_PARK = np.array([0.0, 2.5, -3.0])
# Robot pose during human demos: swung away from the workspace.
ROBOT_PARK_Q = np.array([-1.9, -0.6, 0.0, -2.7, 0.0, 2.2, 0.785])

GROUP_WORLD, GROUP_ROBOT, GROUP_HAND = 1, 2, 4
TABLE_COLOR = (0.55, 0.47, 0.38, 1.0)
SKIN_COLOR = (0.93, 0.78, 0.68, 1.0)


@dataclass
class BoardSpec:
    inner_corners: tuple[int, int] = (8, 5)  # 9x6 squares: not symmetric under a 180 deg turn
    square: float = 0.04
    border: float = 0.02


def _add_robot(spec: mujoco.MjSpec) -> None:
    robot = mujoco.MjSpec.from_string(panda_urdf_for_mujoco())
    for geom in robot.geoms:
        geom.contype = GROUP_ROBOT
        geom.conaffinity = GROUP_WORLD
        geom.rgba = [0.92, 0.92, 0.92, 1.0]
        geom.friction = [1.2, 0.02, 0.002]
    for body in robot.bodies:
        body.gravcomp = 1.0
    frame = spec.worldbody.add_frame()
    spec.attach(robot, frame=frame, prefix="")
    for name, damping in zip(ARM_JOINTS, ARM_DAMPING):
        joint = spec.joint(name)
        joint.damping = [damping, 0.0, 0.0]
        joint.armature = 0.1
    for name in ("panda_finger_joint1", "panda_finger_joint2"):
        spec.joint(name).damping = [10.0, 0.0, 0.0]
        spec.joint(name).armature = 0.01
    for name in ("panda_leftfinger", "panda_rightfinger"):
        for geom in spec.body(name).geoms:
            geom.rgba = [0.25, 0.25, 0.25, 1.0]
            geom.condim = 4
            geom.friction = [1.5, 0.05, 0.002]
    for name, kp in zip(ARM_JOINTS, ARM_KP):
        act = spec.add_actuator(name=f"act_{name}", target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=kp)
        act.forcerange = [-87.0, 87.0] if name in ARM_JOINTS[:4] else [-12.0, 12.0]
        act.forcelimited = True
    act = spec.add_actuator(name="act_gripper", target="panda_finger_joint1", trntype=mujoco.mjtTrn.mjTRN_JOINT)
    act.set_to_position(kp=GRIPPER_KP)
    act.forcerange = [-70.0, 70.0]
    act.forcelimited = True
    act.ctrlrange = [0.0, 0.04]
    act.ctrllimited = True
    spec.add_equality(type=mujoco.mjtEq.mjEQ_JOINT, name1="panda_finger_joint2", name2="panda_finger_joint1",
                      objtype=mujoco.mjtObj.mjOBJ_JOINT, data=[0, 1, 0, 0, 0] + [0] * 7)
    spec.body("panda_hand_tcp").add_site(name="tcp", size=[0.005, 0, 0], rgba=[1, 0, 0, 0], group=5)


def _add_hand(spec: mujoco.MjSpec) -> None:
    body = spec.worldbody.add_body(name="human_hand", mocap=True, pos=HAND_PARK)
    kp = hand_model.keypoints_local(0.05)
    for i, (a, b) in enumerate(hand_model.BONES):
        radius = 0.011 if b in (4, 8) or (a, b) in ((5, 9), (9, 13), (13, 17)) else 0.009
        body.add_geom(name=f"hand_bone_{i}", type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=[*kp[a], *kp[b]],
                      size=[radius, 0, 0], rgba=SKIN_COLOR, contype=GROUP_HAND, conaffinity=GROUP_WORLD,
                      friction=[1.0, 0.02, 0.002])
    palm_center = kp[[0, 5, 9, 13, 17]].mean(axis=0)
    body.add_geom(name="hand_palm", type=mujoco.mjtGeom.mjGEOM_BOX, pos=palm_center, size=[0.012, 0.035, 0.04],
                  rgba=SKIN_COLOR, contype=GROUP_HAND, conaffinity=GROUP_WORLD)
    body.add_site(name="hand_grasp", pos=hand_model.GRASP_POINT_LOCAL, size=[0.004, 0, 0], group=5)


def _add_board(spec: mujoco.MjSpec, board: BoardSpec) -> None:
    cols, rows = board.inner_corners
    s = board.square
    n_x, n_y = cols + 1, rows + 1
    body = spec.worldbody.add_body(name="calib_board", mocap=True, pos=BOARD_PARK)
    # Board frame: origin at inner corner (0,0), x along cols, y along rows, z into the board.
    x0, y0 = -s, -s  # outer corner of the squares
    width, height = n_x * s + 2 * board.border, n_y * s + 2 * board.border
    cx, cy = x0 - board.border + width / 2, y0 - board.border + height / 2
    body.add_geom(name="board_plate", type=mujoco.mjtGeom.mjGEOM_BOX, pos=[cx, cy, 0.003],
                  size=[width / 2, height / 2, 0.003], rgba=[0.97, 0.97, 0.97, 1], contype=0, conaffinity=0)
    for i in range(n_x):
        for j in range(n_y):
            if (i + j) % 2 == 0:  # origin square (-s/2, -s/2) is black
                body.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, pos=[x0 + (i + 0.5) * s, y0 + (j + 0.5) * s, -0.0001],
                              size=[s / 2, s / 2, 0.0001], rgba=[0.03, 0.03, 0.03, 1], contype=0, conaffinity=0)


def build_spec(task: "Task | None", cameras: tuple[CameraSpec, ...] = DEFAULT_CAMERAS,
               board: BoardSpec | None = None) -> mujoco.MjSpec:
    spec = mujoco.MjSpec()
    spec.modelname = f"xdiff_{task.name if task else 'empty'}"
    spec.option.timestep = PHYSICS_DT
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 5.0
    # The mocap hand is welded to the world, so the parent filter would hide its contacts with objects.
    spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_FILTERPARENT
    spec.visual.global_.offwidth = 640
    spec.visual.global_.offheight = 480
    # No MSAA: with llvmpipe 4x MSAA was most of a frame's cost (generation 1.56x faster without it) and the
    # segmentation is no worse without it (pan_on_plate IoU 0.967/0.959 -> 0.979/0.975, docs/perception.md).
    spec.visual.quality.offsamples = RENDER_SAMPLES
    spec.visual.headlight.ambient = [0.4, 0.4, 0.4]
    spec.visual.headlight.diffuse = [0.35, 0.35, 0.35]
    spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, pos=[0, 0, -0.75], size=[3, 3, 0.1],
                            rgba=[0.3, 0.3, 0.32, 1], contype=0, conaffinity=0)
    spec.worldbody.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_BOX, pos=[0.45, 0.0, -0.02],
                            size=[0.7, 0.8, 0.02], rgba=TABLE_COLOR, contype=GROUP_WORLD,
                            conaffinity=GROUP_WORLD | GROUP_ROBOT | GROUP_HAND, friction=[0.5, 0.01, 0.001])
    spec.worldbody.add_light(name="key", pos=[0.6, -0.4, 1.8], dir=[0, 0.2, -1], diffuse=[0.6, 0.6, 0.6],
                             castshadow=False)  # shadow maps cost ~20x the render time on a CPU
    spec.worldbody.add_light(name="fill", pos=[0.9, 0.8, 1.5], dir=[-0.3, -0.5, -1], diffuse=[0.25, 0.25, 0.25],
                             castshadow=False)
    for cam in cameras:
        spec.worldbody.add_camera(name=cam.name, pos=list(cam.position), quat=list(cam.mujoco_quat()),
                                  fovy=cam.fovy_deg)
    _add_robot(spec)
    _add_hand(spec)
    _add_board(spec, board or BoardSpec())
    if task is not None:
        task.build(spec)
        for obj in task.graspable_objects:
            spec.add_equality(type=mujoco.mjtEq.mjEQ_WELD, name=f"hand_grip_{obj}", name1="human_hand", name2=obj,
                              objtype=mujoco.mjtObj.mjOBJ_BODY, active=False)
    return spec


@dataclass
class SimWorld:
    """Compiled model + data for one task, with robot/hand/board helpers."""

    task: "Task | None"
    cameras: tuple[CameraSpec, ...] = DEFAULT_CAMERAS
    board: BoardSpec = field(default_factory=BoardSpec)

    def __post_init__(self) -> None:
        self.spec = build_spec(self.task, self.cameras, self.board)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.model = self.spec.compile()
        self.data = mujoco.MjData(self.model)
        self.kin = PandaKinematics()
        m = self.model
        self.arm_qpos_adr = np.array([m.jnt_qposadr[m.joint(n).id] for n in ARM_JOINTS])
        self.arm_dof_adr = np.array([m.jnt_dofadr[m.joint(n).id] for n in ARM_JOINTS])
        self.finger_qpos_adr = np.array([m.jnt_qposadr[m.joint(n).id] for n in ("panda_finger_joint1",
                                                                                   "panda_finger_joint2")])
        self.arm_act = np.array([m.actuator(f"act_{n}").id for n in ARM_JOINTS])
        self.gripper_act = m.actuator("act_gripper").id
        self.tcp_site = m.site("tcp").id
        self.hand_mocap = m.body_mocapid[m.body("human_hand").id]
        self.board_mocap = m.body_mocapid[m.body("calib_board").id]
        robot_bodies = {m.body(n).id for n in range(m.nbody) if m.body(n).name.startswith("panda_")}
        self.robot_geoms = np.array([g for g in range(m.ngeom) if m.geom_bodyid[g] in robot_bodies])
        self.table_geom = m.geom("table").id
        self.hand_geoms = np.array([g for g in range(m.ngeom) if m.geom_bodyid[g] == m.body("human_hand").id])
        self.grip_eq = {}
        if self.task is not None:
            for obj in self.task.graspable_objects:
                self.grip_eq[obj] = m.equality(f"hand_grip_{obj}").id
        self.reset()

    # --- state -------------------------------------------------------------------------------
    def reset(self, robot_q: np.ndarray = HOME_Q, gripper_width: float = 0.08) -> None:
        mujoco.mj_resetData(self.model, self.data)
        self.set_robot(robot_q, gripper_width)
        self.data.mocap_pos[self.hand_mocap] = HAND_PARK
        self.data.mocap_pos[self.board_mocap] = BOARD_PARK
        self.data.eq_active[:] = [self.model.eq_active0[i] for i in range(self.model.neq)]
        for eq in self.grip_eq.values():
            self.data.eq_active[eq] = 0
        mujoco.mj_forward(self.model, self.data)

    def set_robot(self, q: np.ndarray, gripper_width: float) -> None:
        self.data.qpos[self.arm_qpos_adr] = q
        self.data.qvel[self.arm_dof_adr] = 0.0
        self.data.qpos[self.finger_qpos_adr] = gripper_width / 2
        self.data.ctrl[self.arm_act] = q
        self.data.ctrl[self.gripper_act] = gripper_width / 2

    def robot_q(self) -> np.ndarray:
        return self.data.qpos[self.arm_qpos_adr].copy()

    def gripper_width(self) -> float:
        return float(np.clip(self.data.qpos[self.finger_qpos_adr].sum(), 0.0, 0.08))

    def tcp_pose(self) -> np.ndarray:
        out = np.eye(4)
        out[:3, :3] = self.data.site_xmat[self.tcp_site].reshape(3, 3)
        out[:3, 3] = self.data.site_xpos[self.tcp_site]
        return out

    def body_pose(self, name: str) -> np.ndarray:
        bid = self.model.body(name).id
        out = np.eye(4)
        out[:3, :3] = self.data.xmat[bid].reshape(3, 3)
        out[:3, 3] = self.data.xpos[bid]
        return out

    def _set_mocap(self, mocap_id: int, pose: np.ndarray) -> None:
        self.data.mocap_pos[mocap_id] = pose[:3, 3]
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, pose[:3, :3].reshape(-1))
        self.data.mocap_quat[mocap_id] = quat

    def set_hand(self, pose: np.ndarray) -> None:
        self._set_mocap(self.hand_mocap, pose)

    def hand_pose(self) -> np.ndarray:
        return self.body_pose("human_hand")

    def set_board(self, pose: np.ndarray) -> None:
        self._set_mocap(self.board_mocap, pose)
        mujoco.mj_forward(self.model, self.data)

    def set_hand_contacts(self, enabled: bool) -> None:
        self.model.geom_contype[self.hand_geoms] = GROUP_HAND if enabled else 0
        self.model.geom_conaffinity[self.hand_geoms] = GROUP_WORLD if enabled else 0

    def hand_grip(self, obj: str, active: bool) -> None:
        """Attach (weld at the current relative pose) or release an object held by the human hand."""
        eq = self.grip_eq[obj]
        if active and not self.data.eq_active[eq]:
            hand_p = self.hand_pose()
            obj_p = self.body_pose(obj)
            rel = np.linalg.inv(hand_p) @ obj_p
            quat = np.zeros(4)
            mujoco.mju_mat2Quat(quat, rel[:3, :3].reshape(-1))
            # eq_data for weld: anchor(3), relpose pos(3), relpose quat(4), torquescale(1)
            self.model.eq_data[eq, :3] = 0.0
            self.model.eq_data[eq, 3:6] = rel[:3, 3]
            self.model.eq_data[eq, 6:10] = quat
            self.model.eq_data[eq, 10] = 1.0
        self.data.eq_active[eq] = int(active)

    def step_control(self, arm_q_target: np.ndarray | None, gripper_closed: bool | None) -> None:
        """Hold the control targets for one control period."""
        if arm_q_target is not None:
            self.data.ctrl[self.arm_act] = arm_q_target
        if gripper_closed is not None:
            self.data.ctrl[self.gripper_act] = 0.0 if gripper_closed else 0.04
        for _ in range(int(round(CONTROL_DT / PHYSICS_DT))):
            mujoco.mj_step(self.model, self.data)

    def robot_table_contact(self, min_depth: float = 0.001) -> bool:
        """True if any robot link (fingers included) penetrates the table."""
        d = self.data
        robot = set(self.robot_geoms.tolist())
        for i in range(d.ncon):
            c = d.contact[i]
            pair = (c.geom1, c.geom2)
            if self.table_geom in pair and (pair[0] in robot or pair[1] in robot) and -c.dist > min_depth:
                return True
        return False
