"""Joint-space tracking of end-effector targets: Pinocchio IK, then joint position and velocity limits.

Used by the robot expert, the feasibility replay and the evaluation rollouts alike.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.sim.scene import CONTROL_DT, SimWorld

VELOCITY_MARGIN = 0.95  # command at most 95% of the URDF velocity limits


@dataclass
class TrackingStats:
    max_position_error: float = 0.0
    max_rotation_error: float = 0.0
    velocity_clipped_steps: int = 0
    joint_limit_steps: int = 0
    unreachable_steps: int = 0
    steps: int = 0
    errors: list = field(default_factory=list)


class ArmController:
    """Turns a TCP target into a joint target each control step, respecting the Panda's limits."""

    def __init__(self, world: SimWorld, *, unreachable_tol: float = 0.01) -> None:
        self.world = world
        self.kin = world.kin
        self.q_cmd = world.robot_q()
        self.unreachable_tol = unreachable_tol
        self.stats = TrackingStats()
        lim = self.kin.limits
        self.max_step = lim.velocity * VELOCITY_MARGIN * CONTROL_DT
        self.limit_margin = 1e-3

    def step(self, target: np.ndarray, gripper_closed: bool) -> None:
        q_ik, pos_err, rot_err = self.kin.ik(target, self.q_cmd, iterations=30)
        lim = self.kin.limits
        at_limit = np.any((q_ik <= lim.lower + self.limit_margin) | (q_ik >= lim.upper - self.limit_margin))
        delta = q_ik - self.q_cmd
        clipped = np.abs(delta) > self.max_step
        q_next = self.q_cmd + np.clip(delta, -self.max_step, self.max_step)
        self.q_cmd = np.clip(q_next, lim.lower, lim.upper)
        s = self.stats
        s.steps += 1
        s.velocity_clipped_steps += int(clipped.any())
        if pos_err > self.unreachable_tol or rot_err > 0.1:
            s.unreachable_steps += 1
            s.joint_limit_steps += int(at_limit)
        self.world.step_control(self.q_cmd, gripper_closed)
        actual = self.world.tcp_pose()
        err = float(np.linalg.norm(actual[:3, 3] - target[:3, 3]))
        s.errors.append(err)
        s.max_position_error = max(s.max_position_error, err)
