"""The chunk executor: a plan's actions -> a TCP target and a gripper command per 10 Hz frame, each target
interpolated over the frame's 50 Hz control steps and reached through `ArmController` (Pinocchio IK with joint
position and velocity limits) and MuJoCo physics.

Each action is a q_t target at the frame rate. Pose actions (rotvec or 6D rotation) are used directly; Point Policy's
gripper keypoints are Kabsch-fit and Motion Tracks' pixel tracks triangulated with the calibrated rig first
(`action_to_pose`, `plan_targets`). Between two targets the position is linear and the rotation slerped
(`interpolate_poses`).

Gripper command: an action's gripper value becomes the binary command by `gripper_commands`, with hysteresis
when RolloutConfig.gripper_close_above > gripper_open_below (v5: 0.6 / 0.4, `config.V5_GRIPPER_HYSTERESIS`); the
default 0.5 / 0.5 is v4's stateless `value > 0.5`.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from pipeline.geometry.retarget import matrix_from_rot6d
from pipeline.learning.points import (action_kind, pose_from_keypoint_action, pose_from_track_action,
                                     poses_from_track_plan)
from pipeline.runtime.config import RolloutConfig
from pipeline.runtime.observer import q_to_pose
from pipeline.schema import EE_POS, EE_ROT6D, EE_ROTVEC, GRIPPER
from pipeline.sim.control import ArmController
from pipeline.sim.episodes import FRAME_RATE, STEPS_PER_FRAME
from pipeline.sim.scene import SimWorld


def gripper_commands(values: Sequence[float], was_closed: bool, close_above: float = 0.5,
                     open_below: float = 0.5) -> list[bool]:
    """The binary gripper command per action from its gripper values, starting from the command `was_closed`:
    open -> closed when a value is > close_above, closed -> open when a value is <= open_below, else unchanged.
    With close_above == open_below == t this is `value > t` for every action, whatever the state."""
    if not open_below <= close_above:
        raise ValueError(f"open_below {open_below} must be <= close_above {close_above}")
    out, closed = [], bool(was_closed)
    for v in np.asarray(values, dtype=float).reshape(-1):
        closed = bool(v > open_below) if closed else bool(v > close_above)
        out.append(closed)
    return out


def gripper_values(actions: np.ndarray, columns: Sequence[str]) -> np.ndarray:
    """The gripper value of every action of a plan (the GRIPPER column; q_t's 7th entry for column-less actions)."""
    actions = np.asarray(actions, dtype=float)
    return actions[:, list(columns).index(GRIPPER) if columns else 6]


def action_to_pose(action: np.ndarray, columns: list[str], rig=None) -> tuple[np.ndarray, bool]:
    """A policy action (named by the policy's action columns) -> (TCP target, closed).

    Pose actions (rotvec or 6D rotation) directly; Point Policy's gripper keypoints (kp_*) by the Kabsch fit;
    Motion Tracks' pixel tracks (trk_*) triangulated with `rig` (the calibrated rig, native resolution), then
    the Kabsch fit (pipeline.learning.points)."""
    if not columns:
        return q_to_pose(action)
    kind = action_kind(columns)
    if kind == "keypoints":
        return pose_from_keypoint_action(action, columns)
    if kind == "tracks":
        return pose_from_track_action(action, columns, rig)
    idx = {c: i for i, c in enumerate(columns)}
    T = np.eye(4)
    T[:3, 3] = action[[idx[c] for c in EE_POS]]
    if all(c in idx for c in EE_ROT6D):
        T[:3, :3] = matrix_from_rot6d(action[[idx[c] for c in EE_ROT6D]])
    else:
        T[:3, :3] = Rotation.from_rotvec(action[[idx[c] for c in EE_ROTVEC]]).as_matrix()
    return T, bool(action[idx[GRIPPER]] > 0.5)


def plan_targets(actions: np.ndarray, columns: list[str], rig=None, track_smooth_window: int = 1
                 ) -> list[tuple[np.ndarray, bool]]:
    """A plan's actions -> (TCP target, closed) per action, as `action_to_pose` gives them one at a time, except
    that Motion Tracks' track actions are lifted together (points.poses_from_track_plan with the window)."""
    actions = np.asarray(actions, dtype=float)
    if action_kind(columns) == "tracks":
        return poses_from_track_plan(actions, columns, rig, track_smooth_window)
    return [action_to_pose(a, columns, rig) for a in actions]


def interpolate_poses(T0: np.ndarray, T1: np.ndarray, n: int) -> list[np.ndarray]:
    """n poses from T0 (exclusive) to T1 (inclusive): linear position, slerped rotation.

    One Slerp evaluation for all n fractions; equal bit for bit to evaluating them one at a time.
    """
    slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([T0[:3, :3], T1[:3, :3]])))
    fractions = [i / n for i in range(1, n + 1)]
    rotations = slerp(fractions).as_matrix()
    out = []
    for s, R in zip(fractions, rotations):
        T = np.eye(4)
        T[:3, 3] = (1 - s) * T0[:3, 3] + s * T1[:3, 3]
        T[:3, :3] = R
        out.append(T)
    return out


class ChunkExecutor:
    """Executes one episode's actions on `world`: the TCP target and gripper command held now (`target`,
    `gripper_closed`), the ArmController that reaches them, and whether a robot link has gone into the table by more
    than cfg.collision_depth_m on any control step (`collision`). Made after the world is at its start."""

    def __init__(self, world: SimWorld, cfg: RolloutConfig, columns: Sequence[str], rig=None) -> None:
        self.world, self.cfg, self.columns, self.rig = world, cfg, list(columns), rig
        self.controller = ArmController(world)
        self.target = world.tcp_pose()
        self.gripper_closed = False
        self.collision = False

    @property
    def stats(self):
        """The controller's step counts (steps, joint_limit_steps)."""
        return self.controller.stats

    def targets(self, actions: np.ndarray) -> list[tuple[np.ndarray, bool]]:
        """A plan's actions -> (TCP target, gripper command) per action: `plan_targets`, and the command by
        `gripper_commands` from the command held now with the config's thresholds."""
        cfg = self.cfg
        targets = plan_targets(actions, self.columns, self.rig, cfg.track_smooth_window)
        closed = gripper_commands(gripper_values(actions, self.columns), self.gripper_closed, cfg.gripper_close_above,
                                  cfg.gripper_open_below)
        return [(T, c) for (T, _), c in zip(targets, closed)]

    def execute(self, target: np.ndarray, closed: bool) -> None:
        """One frame: from the held target to `target` over STEPS_PER_FRAME control steps, gripper `closed`."""
        world, cfg = self.world, self.cfg
        for T in interpolate_poses(self.target, target, STEPS_PER_FRAME):
            self.controller.step(T, closed)
            self.collision = self.collision or world.robot_table_contact(min_depth=cfg.collision_depth_m)
        self.target, self.gripper_closed = target, closed

    def hold(self, seconds: float) -> None:
        """Keep the held target and gripper command for `seconds` of control steps (the settle before a success
        is confirmed)."""
        for _ in range(int(seconds * FRAME_RATE) * STEPS_PER_FRAME):
            self.controller.step(self.target, self.gripper_closed)
