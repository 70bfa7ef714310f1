"""Per human demo: keypoints_2d -> keypoints_3d -> retargeted_trajectory -> feasibility_replay."""

import hashlib
import importlib

import dagster as dg
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from assets_defs.plots import plot_metadata
from assets_defs.raw import human_demos
from assets_defs.stages.common import ALL_SESSIONS, check_result, data_errors_as_failures, raw_data_version
from assets_defs.stages.quality import (MAX_EE_SPEED_M_S, MAX_NON_FINITE, MIN_KEYPOINT_COVERAGE, keypoint_coverage,
                                        trajectory_ok, trajectory_problems)
from assets_defs.storage import OutputStore, RawData
from pipeline.geometry.keypoints import IngestConfig, ingest_demo
from pipeline.geometry.rig import rig_from_json
from pipeline.io.layout import demo_dir, read_meta

MISSING: dict[str, str] = {}
ASSETS: list = []

RIG_DEP = dg.AssetDep("camera_rig", partition_mapping=ALL_SESSIONS)


def _stage_import(asset: str, module: str, *names: str, needs: str | None = None) -> tuple | None:
    """`names` from the pipeline module behind `asset`, or None with the reason in MISSING (the module has not
    landed, or the asset it reads from, `needs`, is itself missing)."""
    try:
        if needs is not None and needs in MISSING:
            raise ImportError(f"needs {needs}")
        mod = importlib.import_module(module)
        return tuple(getattr(mod, name) for name in names)
    except (ImportError, AttributeError) as exc:
        MISSING[asset] = str(exc)
        return None


def _meta(raw: RawData, demo: str):
    with data_errors_as_failures():
        return read_meta(raw.path(), "human", demo)


def _rig(store: OutputStore, session: str):
    try:
        obj = store.read_json("camera_rig", session)
    except FileNotFoundError as exc:
        raise dg.Failure(description=f"camera_rig for calibration session {session!r} is not materialized "
                                     f"[field=calibration]") from exc
    with data_errors_as_failures():
        return rig_from_json(obj, store.asset_path("camera_rig", session, ".json"))


@dg.asset(
    partitions_def=human_demos, deps=[dg.AssetKey("raw_human_demo"), RIG_DEP], group_name="human",
    code_version="keypoints2d-v1", kinds={"pandas", "parquet"},
    check_specs=[dg.AssetCheckSpec("keypoint_coverage", asset="keypoints_2d", blocking=True,
                                   description=f"every camera detects the hand in >= {MIN_KEYPOINT_COVERAGE:.0%} "
                                               "of frames")],
)
def keypoints_2d(context: dg.AssetExecutionContext, raw: RawData, store: OutputStore):
    """Ingested, validated and camera-synchronized HaMeR-style 2D keypoints (long table)."""
    demo = context.partition_key
    meta = _meta(raw, demo)
    rig = _rig(store, meta.calibration)
    sizes = {name: (cam.width, cam.height) for name, cam in rig.cameras.items()}
    with data_errors_as_failures():
        table = ingest_demo(raw.path(), demo, sizes, IngestConfig(), meta=meta)
    coverage = keypoint_coverage(table, meta.cameras, meta.num_frames)
    rig_bytes = store.asset_path("camera_rig", meta.calibration, ".json").read_bytes()
    version = raw_data_version(context, demo_dir(raw.path(), "human", demo), hashlib.sha256(rig_bytes).hexdigest())
    yield dg.Output(table, data_version=version,
                    metadata={"coverage": dg.MetadataValue.json(coverage),
                              "mean_confidence": float(table["confidence"].mean())})
    worst = min(coverage.values())
    yield check_result("keypoint_coverage", worst >= MIN_KEYPOINT_COVERAGE, worst_camera_coverage=worst,
                       threshold=MIN_KEYPOINT_COVERAGE)


ASSETS.append(keypoints_2d)

_imported = _stage_import("keypoints_3d", "pipeline.geometry.triangulation", "TriangulationConfig", "triangulate_demo")
if _imported:
    TriangulationConfig, triangulate_demo = _imported

    def _reprojection_figure(points: pd.DataFrame):
        fig, ax = plt.subplots(figsize=(4, 2.5))
        per_frame = points.groupby("frame")["reproj_err_px"].median()
        ax.plot(per_frame.index, per_frame.to_numpy(), lw=1)
        ax.set_xlabel("frame")
        ax.set_ylabel("median reprojection error (px)")
        return fig

    @dg.asset(
        partitions_def=human_demos, deps=[RIG_DEP], group_name="human", code_version="triangulation-v1",
        kinds={"numpy", "parquet"},
    )
    def keypoints_3d(context: dg.AssetExecutionContext, keypoints_2d: pd.DataFrame, raw: RawData,
                     store: OutputStore) -> dg.Output:
        """Confidence-weighted multi-view triangulation in the robot base frame, gap-filled and smoothed."""
        meta = _meta(raw, context.partition_key)
        rig = _rig(store, meta.calibration)
        with data_errors_as_failures():
            points = triangulate_demo(keypoints_2d, rig, TriangulationConfig(), num_frames=meta.num_frames)
        status = points["status"].value_counts(normalize=True).to_dict()
        return dg.Output(points, metadata={
            "status_fraction": dg.MetadataValue.json({k: round(float(v), 4) for k, v in status.items()}),
            "median_reproj_err_px": float(np.nanmedian(points["reproj_err_px"])) if points["reproj_err_px"].notna().any()
            else float("nan"),
            **plot_metadata(_reprojection_figure(points), f"keypoints_3d/{context.partition_key}", store),
        })

    ASSETS.append(keypoints_3d)

_imported = _stage_import("retargeted_trajectory", "pipeline.geometry.retarget", "RetargetConfig", "retarget_hand",
                          needs="keypoints_3d")
if _imported:
    RetargetConfig, retarget_hand = _imported

    def _trajectory_figure(traj: pd.DataFrame):
        fig = plt.figure(figsize=(3.2, 3.2))
        ax = fig.add_subplot(projection="3d")
        ax.plot(traj["ee_pos_x"], traj["ee_pos_y"], traj["ee_pos_z"], lw=1)
        closed = traj["gripper"] > 0.5
        ax.scatter(traj.loc[closed, "ee_pos_x"], traj.loc[closed, "ee_pos_y"], traj.loc[closed, "ee_pos_z"],
                   s=3, c="r")
        ax.set_xlabel("x")
        ax.set_ylabel("y")
        ax.set_zlabel("z")
        return fig

    @dg.asset(
        partitions_def=human_demos, group_name="human", code_version="retarget-v2", kinds={"pandas", "parquet"},
        check_specs=[dg.AssetCheckSpec("trajectory_jumps", asset="retargeted_trajectory", blocking=True,
                                       description=f"<= {MAX_NON_FINITE:.0%} frames without a pose, "
                                                   f"TCP speed <= {MAX_EE_SPEED_M_S} m/s")],
    )
    def retargeted_trajectory(context: dg.AssetExecutionContext, keypoints_3d: pd.DataFrame, raw: RawData,
                              store: OutputStore):
        """Human hand -> Panda TCP pose + gripper, in the unified trajectory schema."""
        meta = _meta(raw, context.partition_key)
        with data_errors_as_failures():
            traj = retarget_hand(keypoints_3d, demo=context.partition_key, task=meta.task, config=RetargetConfig())
        problems = trajectory_problems(traj, meta.fps)
        yield dg.Output(traj, metadata={
            **problems, "gripper_closed_fraction": float(traj["gripper"].mean()),
            **plot_metadata(_trajectory_figure(traj), f"retargeted_trajectory/{context.partition_key}", store)})
        yield check_result("trajectory_jumps", trajectory_ok(problems), **problems,
                           max_allowed_speed_m_s=MAX_EE_SPEED_M_S)

    ASSETS.append(retargeted_trajectory)

_imported = _stage_import("feasibility_replay", "pipeline.geometry.feasibility", "FeasibilityConfig",
                          "replay_trajectory", needs="retargeted_trajectory")
if _imported:
    FeasibilityConfig, replay_trajectory = _imported

    @dg.asset(
        partitions_def=human_demos, group_name="human", code_version="feasibility-v1", kinds={"mujoco", "parquet"},
    )
    def feasibility_replay(context: dg.AssetExecutionContext, retargeted_trajectory: pd.DataFrame,
                           raw: RawData) -> dg.Output:
        """Replay of the retargeted trajectory on the simulated Panda: feasible or not, and why."""
        meta = _meta(raw, context.partition_key)
        scene = meta.raw.get("scene")
        if not isinstance(scene, dict):
            raise dg.Failure(description=f"the scene layout the replay starts from is missing "
                                         f"[demo={meta.demo_id}, file={raw.path() / 'human' / meta.demo_id / 'meta.json'}, "
                                         f"field=scene]")
        with data_errors_as_failures():
            result = replay_trajectory(retargeted_trajectory, meta.task, scene, FeasibilityConfig())
        row = pd.DataFrame([{"demo": result.demo, "feasible": bool(result.feasible),
                             "failure_reason": result.failure_reason or "",
                             "tracking_error_mean_m": result.tracking_error_mean_m,
                             "tracking_error_max_m": result.tracking_error_max_m,
                             "missing_fraction": result.missing_fraction}])
        return dg.Output(row, metadata={"feasible": bool(result.feasible),
                                        "failure_reason": result.failure_reason or "",
                                        "tracking_error_max_m": float(result.tracking_error_max_m)})

    ASSETS.append(feasibility_replay)
