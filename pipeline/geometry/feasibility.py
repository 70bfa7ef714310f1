"""Feasibility replay: can the Panda track a retargeted human trajectory? (the paper's "Filtered" set)

Wraps `pipeline.sim.replay.replay_ee_path`: Pinocchio IK with joint position and velocity limits
each control step, MuJoCo physics, then the task's success predicate. Frames in long gaps (NaN
poses) are left out; the replay interpolates between the remaining frames.

The replay starts from the demo's initial object layout: meta.json `scene` when given. `scene` is
optional (docs/data-format.md); without it the layout is recovered from the demo's own object state
(the perception stage's triangulated object keypoints in its first frames, `scene_from_object_state`)
when the task's layout is made of object positions only. When it cannot be recovered, the result is
marked skipped (`feasible=None`, `skipped=True`, `skip_reason`) instead of failing.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from pipeline.errors import DataError
from pipeline.schema import EE_POS, EE_QUAT, GRIPPER
from pipeline.sim.palette import task_palette
from pipeline.sim.replay import ReplayConfig, replay_ee_path
from pipeline.sim.scene import SimWorld
from pipeline.sim.tasks import get_task

FAILURE_REASONS = ("unreachable", "joint_limit", "velocity_limit", "collision", "task_failed", "tracking_lost")
SCENE_FRAMES = 10  # the scene is recovered from the object keypoints of the demo's first frames ...
MIN_SCENE_FRAMES = 3  # ... of which at least this many must see the object
MAX_REFERENCE_OFFSET_M = 0.002  # an object keypoint this close to the body origin gives its x, y without a yaw


@dataclass(frozen=True)
class FeasibilityConfig:
    max_missing_fraction: float = 0.25  # more frames in long gaps than this -> infeasible, "tracking_lost"
    unreachable_fraction: float = 0.05  # passed to the simulator's ReplayConfig
    tracking_error_limit_m: float = 0.03
    lag_fraction: float = 0.05


@dataclass(frozen=True)
class FeasibilityResult:
    demo: str
    feasible: bool | None  # None when skipped
    failure_reason: str | None
    tracking_error_mean_m: float
    tracking_error_max_m: float
    missing_fraction: float
    details: dict[str, Any]
    skipped: bool = False  # no initial scene (meta.json `scene`, nor recoverable from the demo's data)
    skip_reason: str | None = None
    scene_source: str | None = None  # "meta.json" | "object_state" | None (skipped)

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


def _get_task(task: str, demo: str | None):
    try:
        return get_task(task)
    except (ValueError, KeyError) as exc:
        raise DataError(str(exc), demo=demo, field="task") from exc


def scene_from_object_state(task: str, object_state: pd.DataFrame | None, *, demo: str | None = None
                            ) -> tuple[dict | None, str | None]:
    """The task's initial layout recovered from the demo's own object keypoints, or (None, why not).

    Works for layouts made only of `<object>_xy` positions of objects whose keypoint lies on the body's
    vertical axis (palette reference point within MAX_REFERENCE_OFFSET_M of it): the median keypoint x, y
    over the first SCENE_FRAMES frames that see the object. Layouts with a yaw or an opening (which one
    point per object cannot give) are not recovered.
    """
    if object_state is None or len(object_state) == 0:
        return None, "no object state for this demo (no video, or the perception stage did not run)"
    task_obj = _get_task(task, demo)
    keys = sorted(task_obj.sample_state(np.random.default_rng(0), "wide"))

    reference = {o.name: np.asarray(o.reference_point, dtype=float) for o in task_palette(task).objects}
    first = object_state.sort_values("frame").head(SCENE_FRAMES)
    objects = {key: key[:-3] for key in keys if key.endswith("_xy") and key[:-3] in task_obj.objects}
    other = [key for key in keys if key not in objects]
    if other:
        return None, (f"task {task}'s initial layout needs {', '.join(map(repr, other))}, which object positions "
                      f"alone cannot give; add meta.json 'scene'")
    state = {}
    for key, obj in objects.items():
        if np.linalg.norm(reference[obj][:2]) > MAX_REFERENCE_OFFSET_M:
            return None, (f"the {obj} keypoint is off the body's axis, so its position needs the {obj}'s yaw; "
                          f"add meta.json 'scene'")
        cols = [f"obj_{obj}_x", f"obj_{obj}_y", f"obj_{obj}_valid"]
        if not set(cols) <= set(first.columns):
            return None, f"object state has no {obj} columns ({', '.join(cols)})"
        seen = first[first[cols[2]].astype(bool)]
        xy = seen[cols[:2]].to_numpy(float)
        xy = xy[np.isfinite(xy).all(axis=1)]
        if len(xy) < MIN_SCENE_FRAMES:
            return None, (f"the {obj} is seen in {len(xy)} of the first {len(first)} frames (need {MIN_SCENE_FRAMES})")
        state[key] = [float(v) for v in np.median(xy, axis=0)]
    return state, None


def replay_trajectory(trajectory: pd.DataFrame, task: str, state: dict | None,
                      config: FeasibilityConfig = FeasibilityConfig(), world=None,
                      object_state: pd.DataFrame | None = None) -> FeasibilityResult:
    """Replay one retargeted human trajectory on the simulated Panda from the demo's initial `state`.

    `state` is meta.json's optional `scene`. When it is None, the layout comes from `object_state` (the
    demo's object keypoints, see scene_from_object_state); when that is not possible either, the result
    is skipped (`feasible=None`, `skipped=True`, `skip_reason` says why) rather than an error.
    """
    demo = str(trajectory["demo"].iloc[0]) if len(trajectory) else "?"
    valid, ts, poses, closed = trajectory_poses(trajectory)
    missing = 1.0 - float(valid.mean()) if len(valid) else 1.0
    source = "meta.json"
    if state is None:
        state, why = scene_from_object_state(task, object_state, demo=demo)
        source = "object_state"
        if state is None:
            return FeasibilityResult(demo, None, None, float("nan"), float("nan"), missing, {"scene": None},
                                     skipped=True, skip_reason=f"no initial scene: meta.json has no 'scene' and {why}")
    elif not isinstance(state, dict):
        raise DataError(f"scene must be an object, got {type(state).__name__}", demo=demo, field="scene")
    if len(ts) < 2 or missing > config.max_missing_fraction:
        return FeasibilityResult(demo, False, "tracking_lost", float("nan"), float("nan"), missing, {"scene": state},
                                 scene_source=source)
    if world is None:
        world = SimWorld(_get_task(task, demo))
    try:
        world.task.apply_state(world, state)
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise DataError(f"scene does not fit task {task}: {type(exc).__name__}: {exc}", demo=demo,
                        field="scene") from exc
    result = replay_ee_path(world, state, ts, poses, closed,
                            ReplayConfig(unreachable_fraction=config.unreachable_fraction,
                                         tracking_error_limit_m=config.tracking_error_limit_m,
                                         lag_fraction=config.lag_fraction))
    details = {**result.to_dict(), "scene": state}
    return FeasibilityResult(demo, bool(result.success), result.failure_reason, float(result.tracking_error_mean_m),
                             float(result.tracking_error_max_m), missing, details, scene_source=source)


def agreement(predicted: dict[str, bool | None], truth: dict[str, bool]) -> float:
    """Fraction of demos (present in both, skipped ones left out) whose feasibility label matches."""
    common = sorted(d for d in set(predicted) & set(truth) if predicted[d] is not None)
    if not common:
        return float("nan")
    return float(np.mean([predicted[d] == truth[d] for d in common]))
