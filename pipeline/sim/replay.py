"""Replay an end-effector path on the simulated Panda: the ground truth of human-demo feasibility,
and the engine of the pipeline's feasibility-replay stage.

The path is tracked in time (it is not slowed down): each control step, Pinocchio IK with joint
position and velocity limits turns the interpolated TCP target into joint targets, MuJoCo steps the
physics, and the task's success predicate decides at the end.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from pipeline.sim.control import ArmController
from pipeline.sim.motion import interpolate_poses, parametrize, Waypoint
from pipeline.sim.robot_model import HOME_Q
from pipeline.sim.scene import CONTROL_DT, SimWorld

FAILURE_REASONS = ("unreachable", "joint_limit", "velocity_limit", "collision", "task_failed")
LEAD_IN_SECONDS = 2.0  # the robot moves from home to the path's first pose before the clock starts


@dataclass
class ReplayResult:
    success: bool
    failure_reason: str | None
    tracking_error_mean_m: float
    tracking_error_max_m: float
    unreachable_fraction: float
    velocity_clipped_fraction: float
    collision: bool

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class ReplayConfig:
    unreachable_fraction: float = 0.05  # more than this many steps off the IK target -> unreachable
    tracking_error_limit_m: float = 0.03  # sustained lag beyond this -> velocity limit
    lag_fraction: float = 0.05


def replay_ee_path(world: SimWorld, state: dict, timestamps: np.ndarray, ee_poses: np.ndarray,
                   gripper_closed: np.ndarray, config: ReplayConfig = ReplayConfig()) -> ReplayResult:
    """Track (T,4,4) TCP poses sampled at `timestamps` with the Panda, starting from `state`."""
    task = world.task
    timestamps = np.asarray(timestamps, dtype=float)
    timestamps = timestamps - timestamps[0]
    world.reset(HOME_Q, 0.08)
    task.apply_state(world, state)
    controller = ArmController(world)
    # Lead-in: move above-and-onto the first pose, untimed, not scored.
    first = ee_poses[0].copy()
    above = first.copy()
    above[2, 3] = max(first[2, 3], 0.15)
    lead = parametrize(world.tcp_pose(), False, [Waypoint(above, LEAD_IN_SECONDS * 0.6, bool(gripper_closed[0])),
                                                 Waypoint(first, LEAD_IN_SECONDS * 0.4, bool(gripper_closed[0]))],
                       CONTROL_DT)
    for i in range(len(lead.times)):
        controller.step(lead.poses[i], bool(lead.gripper_closed[i]))
    controller.stats = type(controller.stats)()
    query = np.arange(0.0, timestamps[-1] + 1e-9, CONTROL_DT)
    targets = interpolate_poses(timestamps, ee_poses, query)
    closed = np.asarray(gripper_closed, dtype=float)[np.clip(np.searchsorted(timestamps, query, side="right") - 1, 0,
                                                             len(timestamps) - 1)] > 0.5
    collision = False
    for i in range(len(query)):
        controller.step(targets[i], bool(closed[i]))
        collision = collision or world.robot_table_contact(min_depth=0.002)
    for _ in range(int(task.settle_seconds / CONTROL_DT)):
        controller.step(targets[-1], bool(closed[-1]))
    task_ok = task.success(world, state)
    s = controller.stats
    n = max(s.steps, 1)
    errors = np.asarray(s.errors)
    unreachable = s.unreachable_steps / n
    lagging = float(np.mean(errors > config.tracking_error_limit_m)) if len(errors) else 0.0
    reason = None
    if unreachable > config.unreachable_fraction:
        reason = "joint_limit" if s.joint_limit_steps > 0.5 * s.unreachable_steps else "unreachable"
    elif collision:
        reason = "collision"
    elif lagging > config.lag_fraction and s.velocity_clipped_steps > 0:
        reason = "velocity_limit"
    elif not task_ok:
        reason = "task_failed"
    success = reason is None
    return ReplayResult(success=success, failure_reason=reason,
                        tracking_error_mean_m=float(errors.mean()) if len(errors) else 0.0,
                        tracking_error_max_m=float(errors.max()) if len(errors) else 0.0,
                        unreachable_fraction=float(unreachable),
                        velocity_clipped_fraction=float(s.velocity_clipped_steps / n), collision=bool(collision))
