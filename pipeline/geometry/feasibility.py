"""Feasibility replay: can the Panda track a retargeted human trajectory? (the paper's "Filtered" set)

Wraps `pipeline.sim.replay.replay_ee_path`: Pinocchio IK with joint position and velocity limits
each control step, MuJoCo physics, then the task's success predicate. Frames in long gaps (NaN
poses) are left out; the replay interpolates between the remaining frames.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from pipeline.errors import DataError
from pipeline.schema import EE_POS, EE_QUAT, GRIPPER

FAILURE_REASONS = ("unreachable", "joint_limit", "velocity_limit", "collision", "task_failed", "tracking_lost")


@dataclass(frozen=True)
class FeasibilityConfig:
    max_missing_fraction: float = 0.25  # more frames in long gaps than this -> infeasible, "tracking_lost"
    unreachable_fraction: float = 0.05  # passed to the simulator's ReplayConfig
    tracking_error_limit_m: float = 0.03
    lag_fraction: float = 0.05


@dataclass(frozen=True)
class FeasibilityResult:
    demo: str
    feasible: bool
    failure_reason: str | None
    tracking_error_mean_m: float
    tracking_error_max_m: float
    missing_fraction: float
    details: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def trajectory_poses(trajectory: pd.DataFrame) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Unified trajectory -> (valid mask (T,), timestamps, 4x4 poses, closed) for the valid rows."""
    values = trajectory[[*EE_POS, *EE_QUAT]].to_numpy(float)
    valid = np.isfinite(values).all(axis=1)
    wxyz = values[valid, 3:]
    poses = np.repeat(np.eye(4)[None], int(valid.sum()), axis=0)
    if valid.any():
        poses[:, :3, :3] = Rotation.from_quat(wxyz[:, [1, 2, 3, 0]]).as_matrix()
        poses[:, :3, 3] = values[valid, :3]
    ts = trajectory["timestamp"].to_numpy(float)[valid]
    closed = trajectory[GRIPPER].to_numpy(float)[valid] > 0.5
    return valid, ts, poses, closed


def replay_trajectory(trajectory: pd.DataFrame, task: str, state: dict, config: FeasibilityConfig = FeasibilityConfig(),
                      world=None) -> FeasibilityResult:
    """Replay one retargeted human trajectory on the simulated Panda from the demo's initial `state`."""
    from pipeline.sim.replay import ReplayConfig, replay_ee_path
    from pipeline.sim.scene import SimWorld
    from pipeline.sim.tasks import get_task

    demo = str(trajectory["demo"].iloc[0]) if len(trajectory) else "?"
    valid, ts, poses, closed = trajectory_poses(trajectory)
    missing = 1.0 - float(valid.mean()) if len(valid) else 1.0
    if len(ts) < 2 or missing > config.max_missing_fraction:
        return FeasibilityResult(demo, False, "tracking_lost", float("nan"), float("nan"), missing, {})
    if world is None:
        try:
            world = SimWorld(get_task(task))
        except ValueError as exc:
            raise DataError(str(exc), demo=demo, field="task") from exc
    result = replay_ee_path(world, state, ts, poses, closed,
                            ReplayConfig(unreachable_fraction=config.unreachable_fraction,
                                         tracking_error_limit_m=config.tracking_error_limit_m,
                                         lag_fraction=config.lag_fraction))
    details = result.to_dict()
    return FeasibilityResult(demo, bool(result.success), result.failure_reason, float(result.tracking_error_mean_m),
                             float(result.tracking_error_max_m), missing, details)


def agreement(predicted: dict[str, bool], truth: dict[str, bool]) -> float:
    """Fraction of demos (present in both) whose feasibility label matches."""
    common = sorted(set(predicted) & set(truth))
    if not common:
        return float("nan")
    return float(np.mean([predicted[d] == truth[d] for d in common]))
