"""Per-demo processing: raw files -> trajectory, object state and a verdict row, one stage at a time.

These are the functions the per-demo assets call (one stage per asset) and the bench calls (all stages in a
row, `process_human_demo` / `process_robot_demo`), so both apply the same geometry, the same perception and
the same quality rules. Reading top-down follows one demo:

    rig, check = calibrate(raw, "calib_000", cfg)                       # OpenCV + pycolmap, base frame
    meta = read_meta(raw, "human", demo)
    keypoints, coverage = ingest_keypoints(raw, meta, rig, cfg)          # 2D HaMeR-style keypoints, synced
    points = triangulate_keypoints(keypoints, meta, rig, cfg)            # 3D hand, base frame
    trajectory, jumps = retarget(points, meta, cfg)                      # Panda TCP pose + gripper
    feasibility = replay_feasibility(trajectory, meta, cfg)              # IK + MuJoCo replay: feasible?
    observations, visibility = perceive_objects(raw, meta, rig, trajectory, cfg)   # object points, images
    trainable = fan_in_check(raw, meta, trajectory, observations.object_state, cfg)   # what the fan-in needs
    verdict = demo_verdict(meta, raw_hash, [coverage, jumps, visibility, trainable], feasibility, observations)

Every reason the fan-in (pipeline.learning.dataset) keeps a demo out of training for is a failed error check of the
verdict, the demo without video in a task whose other registered demos have video included (`fan_in_check`,
pipeline.quality.object_state_problem); the fan-in only adds what changed in the raw tree since the verdict was
made (the folder refused by registration now, a demo with video registered since).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Optional

import pandas as pd

from pipeline.config import RunConfig
from pipeline.geometry.calibration import calibrate_session
from pipeline.geometry.feasibility import replay_trajectory
from pipeline.geometry.keypoints import ingest_demo
from pipeline.geometry.retarget import retarget_hand, robot_trajectory
from pipeline.geometry.rig import Rig
from pipeline.geometry.triangulation import triangulate_demo
from pipeline.io.layout import DemoMeta, demo_dir, read_meta, read_robot_episode
from pipeline.learning.dataset import VERDICT_ASSET, missing_video, task_video, trainable, with_video
from pipeline.perception.demo import build_demo_observations
from pipeline.quality import Check, keypoint_check, object_check, trajectory_check, verdict_row

MAX_CALIBRATION_RMS_PX = 1.0


# --- stages ---------------------------------------------------------------------------------------------------

def calibrate(raw: str | Path, session: str, cfg: RunConfig):
    """(CalibrationResult, calibration_error check): every camera of one session in the robot base frame."""
    result = calibrate_session(raw, session, cfg.calibration)
    rms = {c: float(m.camera.rms_px) for c, m in result.per_camera.items()}
    worst = max(rms.values())
    ok = worst <= MAX_CALIBRATION_RMS_PX
    refinement = "" if result.stereo_refined else f"; stereo refinement dropped: {result.stereo_reason}"
    check = Check("calibration_error", "camera_rig", ok,
                  f"board RMS {worst:.2f} px (limit {MAX_CALIBRATION_RMS_PX} px){refinement}",
                  figures={"rms_px": rms, "max_rms_px": worst, "threshold_px": MAX_CALIBRATION_RMS_PX,
                           "stereo_refined": result.stereo_refined, "stereo_reason": result.stereo_reason or ""})
    return result, check


def ingest_keypoints(raw: str | Path, meta: DemoMeta, rig: Rig, cfg: RunConfig) -> tuple[pd.DataFrame, Check]:
    """Validated, camera-synchronized 2D keypoints (long table) and the keypoint_coverage check."""
    sizes = {name: (cam.width, cam.height) for name, cam in rig.cameras.items()}
    table = ingest_demo(raw, meta.demo_id, sizes, cfg.ingest, meta=meta)
    return table, keypoint_check(table, meta.cameras, meta.num_frames, cfg.quality.min_keypoint_coverage)


def triangulate_keypoints(keypoints: pd.DataFrame, meta: DemoMeta, rig: Rig, cfg: RunConfig) -> pd.DataFrame:
    """Confidence-weighted multi-view triangulation in the robot base frame, gap-filled and smoothed."""
    return triangulate_demo(keypoints, rig, cfg.triangulation, num_frames=meta.num_frames)


def retarget(points: pd.DataFrame, meta: DemoMeta, cfg: RunConfig) -> tuple[pd.DataFrame, Check]:
    """Human hand -> Panda TCP pose + gripper (unified trajectory schema) and the trajectory_jumps check."""
    trajectory = retarget_hand(points, demo=meta.demo_id, task=meta.task, config=cfg.retarget)
    q = cfg.quality
    return trajectory, trajectory_check(trajectory, "human_trajectory", meta.fps, q.max_non_finite,
                                        q.max_ee_speed_m_s, what="hand pose")


def replay_feasibility(trajectory: pd.DataFrame, meta: DemoMeta, cfg: RunConfig) -> pd.DataFrame:
    """One row: can the Panda execute the retargeted path (IK with limits, then MuJoCo physics), and why not."""
    scene = meta.raw.get("scene")
    result = replay_trajectory(trajectory, meta.task, scene if isinstance(scene, dict) else None, cfg.feasibility)
    return pd.DataFrame([{"demo": result.demo, "feasible": None if result.feasible is None else bool(result.feasible),
                          "failure_reason": result.failure_reason or "",
                          "tracking_error_mean_m": result.tracking_error_mean_m,
                          "tracking_error_max_m": result.tracking_error_max_m,
                          "missing_fraction": result.missing_fraction}])


def unify_robot(raw: str | Path, meta: DemoMeta, cfg: RunConfig) -> tuple[pd.DataFrame, Check]:
    """Logged robot episode -> unified trajectory (logged TCP pose, or Pinocchio FK) and its trajectory check."""
    trajectory = robot_trajectory(read_robot_episode(raw, meta.demo_id), meta, cfg.robot)
    q = cfg.quality
    return trajectory, trajectory_check(trajectory, "robot_trajectory", meta.fps, q.max_non_finite,
                                        q.max_ee_speed_m_s, what="TCP pose")


def has_video(raw: str | Path, meta: DemoMeta) -> bool:
    return bool(meta.cameras) and not missing_video(raw, meta)


def perceive_objects(raw: str | Path, meta: DemoMeta, rig: Rig, trajectory: Optional[pd.DataFrame], cfg: RunConfig):
    """(DemoObservations or None without video, object_visibility check): every camera frame segmented, the task
    objects triangulated with the rig, masked images with the gripper drawn in."""
    stage = "object_state" if meta.embodiment == "human" else "robot_object_state"
    if not has_video(raw, meta):
        return None, object_check(None, stage, cfg.quality.min_object_visibility)
    result = build_demo_observations(raw, meta.embodiment, meta.demo_id, rig, trajectory=trajectory,
                                     size=cfg.perception.stored_image_size)
    return result, object_check(result.object_state, stage, cfg.quality.min_object_visibility)


def fan_in_check(raw: Optional[str | Path], meta: DemoMeta, trajectory: pd.DataFrame,
                 object_state: Optional[pd.DataFrame], cfg: RunConfig, *,
                 registered: Optional[Iterable[tuple[str, str]]] = None) -> Check:
    """The verdict's `trainable` check: enough gap-free frames for one chunk, every object seen (in a demo with
    video), and no demo without object state in a task whose other registered demos have video (`registered`:
    the (embodiment, id) pairs registration accepted, the asset graph's partitions; None: every demo folder of the
    raw tree), under the fan-in's own rule (pipeline.learning.dataset.trainable)."""
    meta_file, video_demos, missing = None, [], []
    if raw is not None:
        meta_file = str(demo_dir(raw, meta.embodiment, meta.demo_id) / "meta.json")
        if object_state is None or object_state.empty:  # the task's video decides only for a demo without state
            video_demos = with_video(task_video(raw, meta.task, registered))
            missing = missing_video(raw, meta)
    return trainable(VERDICT_ASSET[meta.embodiment], meta.demo_id, meta.task, trajectory, object_state, cfg.chunk,
                     num_frames=meta.num_frames, meta_file=meta_file, video_demos=video_demos,
                     missing_video=missing)


def demo_verdict(meta: DemoMeta, raw_hash: str, checks: list[Check], feasibility: Optional[pd.DataFrame],
                 object_state: Optional[pd.DataFrame]) -> pd.DataFrame:
    """The demo's one-row verdict (pipeline.quality.verdict_row) from its checks and outputs."""
    feasible = None
    if feasibility is not None and len(feasibility):
        value = feasibility["feasible"].iloc[0]
        feasible = None if pd.isna(value) else bool(value)
    return verdict_row(meta.demo_id, meta.embodiment, meta.task, raw_hash, checks, feasible=feasible,
                       has_object_state=object_state is not None and not object_state.empty)


def human_checks(raw: Optional[str | Path], meta: DemoMeta, keypoints: pd.DataFrame, trajectory: pd.DataFrame,
                 object_state: Optional[pd.DataFrame], cfg: RunConfig, *,
                 registered: Optional[Iterable[tuple[str, str]]] = None) -> list[Check]:
    """Every check of a human demo, from its stored stage outputs (what the verdict asset recomputes); `registered`
    as for `fan_in_check`."""
    q = cfg.quality
    return [keypoint_check(keypoints, meta.cameras, meta.num_frames, q.min_keypoint_coverage),
            trajectory_check(trajectory, "human_trajectory", meta.fps, q.max_non_finite, q.max_ee_speed_m_s,
                             what="hand pose"),
            object_check(object_state, "object_state", q.min_object_visibility),
            fan_in_check(raw, meta, trajectory, object_state, cfg, registered=registered)]


def robot_checks(raw: Optional[str | Path], meta: DemoMeta, trajectory: pd.DataFrame,
                 object_state: Optional[pd.DataFrame], cfg: RunConfig, *,
                 registered: Optional[Iterable[tuple[str, str]]] = None) -> list[Check]:
    q = cfg.quality
    return [trajectory_check(trajectory, "robot_trajectory", meta.fps, q.max_non_finite, q.max_ee_speed_m_s,
                             what="TCP pose"),
            object_check(object_state, "robot_object_state", q.min_object_visibility),
            fan_in_check(raw, meta, trajectory, object_state, cfg, registered=registered)]


# --- whole demos (the bench; the asset graph runs the same stages one asset at a time) ------------------------

@dataclass
class DemoResult:
    meta: DemoMeta
    trajectory: pd.DataFrame
    verdict: pd.DataFrame  # one row (pipeline.quality.VERDICT_COLUMNS)
    object_state: Optional[pd.DataFrame] = None  # demo, frame, obj_<name>_{x,y,z,valid}; None without video
    observations: Optional[pd.DataFrame] = None  # masked images (demo, camera, frame, png, ...)
    feasibility: Optional[pd.DataFrame] = None  # human demos: one row
    checks: list[Check] = field(default_factory=list)


def process_human_demo(raw: str | Path, demo: str, rig: Rig, cfg: RunConfig, *, raw_hash: str = "",
                       perceive: bool = True) -> DemoResult:
    meta = read_meta(raw, "human", demo)
    keypoints, coverage = ingest_keypoints(raw, meta, rig, cfg)
    points = triangulate_keypoints(keypoints, meta, rig, cfg)
    trajectory, jumps = retarget(points, meta, cfg)
    feasibility = replay_feasibility(trajectory, meta, cfg)
    observations, visibility = perceive_objects(raw, meta, rig, trajectory, cfg) if perceive else (None, None)
    state = observations.object_state if observations is not None else None
    checks = [c for c in (coverage, jumps, visibility, fan_in_check(raw, meta, trajectory, state, cfg))
              if c is not None]
    return DemoResult(meta, trajectory, demo_verdict(meta, raw_hash, checks, feasibility, state), state,
                      observations.observations if observations is not None else None, feasibility, checks)


def process_robot_demo(raw: str | Path, demo: str, rig: Optional[Rig], cfg: RunConfig, *, raw_hash: str = "",
                       perceive: bool = True) -> DemoResult:
    meta = read_meta(raw, "robot", demo)
    trajectory, jumps = unify_robot(raw, meta, cfg)
    observations, visibility = (perceive_objects(raw, meta, rig, trajectory, cfg)
                                if perceive and rig is not None else (None, None))
    state = observations.object_state if observations is not None else None
    checks = [c for c in (jumps, visibility, fan_in_check(raw, meta, trajectory, state, cfg)) if c is not None]
    return DemoResult(meta, trajectory, demo_verdict(meta, raw_hash, checks, None, state), state,
                      observations.observations if observations is not None else None, None, checks)
