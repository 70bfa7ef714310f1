"""Per human demo: keypoints_2d -> keypoints_3d -> human_trajectory -> feasibility_replay, and human_verdict
(after object_state, in perception.py). Each asset is one pipeline.process stage."""

import dataclasses

import dagster as dg
import numpy as np
import pandas as pd

from assets_defs.partitions import human_demos, robot_demos
from assets_defs.resources import RawData, Settings, Store
from assets_defs.stages.common import (check_result, check_spec, data_errors_as_failures, figure_metadata,
                                       raw_data_version, session_rig, stage_asset)
from pipeline import figures, process
from pipeline.quality import TRAINABLE, Check
from pipeline.io.folder_hash import content_hash
from pipeline.io.layout import demo_dir, read_meta


def verdict_check_result(checks: list[Check], demo: str) -> dg.AssetCheckResult:
    """The verdict's `trainable` check as an asset check, its description naming demo, file and field."""
    check = next(c for c in checks if c.name == TRAINABLE)
    return check_result(dataclasses.replace(check, reason=check.message), demo)


def registered_demos(context) -> list[tuple[str, str]]:
    """(embodiment, id) of every demo registration accepted (both partition sets): the demos whose video the
    object-state rule of the verdict reads (pipeline.quality.object_state_problem)."""
    return [(kind, d) for kind, partitions in (("robot", robot_demos), ("human", human_demos))
            for d in context.instance.get_dynamic_partitions(partitions.name)]


def _meta(raw: RawData, demo: str):
    with data_errors_as_failures():
        return read_meta(raw.path(), "human", demo)


@stage_asset("keypoints_2d", kinds={"pandas", "parquet"},
             check_specs=[check_spec("keypoints_2d", "keypoint_coverage", "every camera detects the hand often enough")])
def keypoints_2d(context: dg.AssetExecutionContext, raw: RawData, store: Store, settings: Settings):
    """Ingested, validated and camera-synchronized HaMeR-style 2D keypoints (long table)."""
    meta = _meta(raw, context.partition_key)
    rig, rig_hash = session_rig(store.get(), meta.calibration, meta.demo_id)
    with data_errors_as_failures():
        table, check = process.ingest_keypoints(raw.path(), meta, rig, settings.config())
    version = raw_data_version(context, demo_dir(raw.path(), "human", meta.demo_id), rig_hash)
    yield dg.Output(table, data_version=version, metadata={"mean_confidence": float(table["confidence"].mean()),
                                                           "coverage": dg.MetadataValue.json(check.figures["coverage"])})
    yield check_result(check, meta.demo_id)


@stage_asset("keypoints_3d", kinds={"numpy", "parquet"})
def keypoints_3d(context: dg.AssetExecutionContext, keypoints_2d: pd.DataFrame, raw: RawData, store: Store,
                 settings: Settings) -> dg.Output:
    """Confidence-weighted multi-view triangulation in the robot base frame, gap-filled and smoothed."""
    meta = _meta(raw, context.partition_key)
    rig, _ = session_rig(store.get(), meta.calibration, meta.demo_id)
    with data_errors_as_failures():
        points = process.triangulate_keypoints(keypoints_2d, meta, rig, settings.config())
    status = points["status"].value_counts(normalize=True).round(4).to_dict()
    return dg.Output(points, metadata={"status_fraction": dg.MetadataValue.json(status),
                                       "median_reproj_err_px": float(np.nanmedian(points["reproj_err_px"]))
                                       if points["reproj_err_px"].notna().any() else float("nan"),
                                       **figure_metadata(figures.reprojection_over_time(points),
                                                         f"keypoints_3d/{meta.demo_id}", store.get())})


@stage_asset("human_trajectory", kinds={"pandas", "parquet"},
             check_specs=[check_spec("human_trajectory", "trajectory_jumps", "few frames without a hand pose, "
                                     "TCP speed within a Panda's")])
def human_trajectory(context: dg.AssetExecutionContext, keypoints_3d: pd.DataFrame, raw: RawData, store: Store,
                     settings: Settings):
    """Human hand -> Panda TCP pose + gripper, in the unified trajectory schema."""
    meta = _meta(raw, context.partition_key)
    with data_errors_as_failures():
        trajectory, check = process.retarget(keypoints_3d, meta, settings.config())
    yield dg.Output(trajectory, metadata={"gripper_closed_fraction": float(trajectory["gripper"].mean()),
                                          "non_finite_fraction": check.figures["non_finite_fraction"],
                                          **figure_metadata(figures.trajectory_3d(trajectory),
                                                            f"human_trajectory/{meta.demo_id}", store.get())})
    yield check_result(check, meta.demo_id)


@stage_asset("feasibility_replay", kinds={"mujoco", "parquet"})
def feasibility_replay(context: dg.AssetExecutionContext, human_trajectory: pd.DataFrame, raw: RawData,
                       settings: Settings) -> dg.Output:
    """Replay of the retargeted trajectory on the simulated Panda: feasible or not, and why."""
    meta = _meta(raw, context.partition_key)
    with data_errors_as_failures():
        row = process.replay_feasibility(human_trajectory, meta, settings.config())
    return dg.Output(row, metadata={"feasible": str(row["feasible"].iloc[0]),
                                    "failure_reason": str(row["failure_reason"].iloc[0])})


@stage_asset("human_verdict", kinds={"pandas", "parquet"},
             check_specs=[check_spec("human_verdict", TRAINABLE, "enough gap-free frames for one chunk, every object "
                                     "seen, object state where the task's other demos have video: what the fan-in "
                                     "needs")])
def human_verdict(context: dg.AssetExecutionContext, keypoints_2d: pd.DataFrame, human_trajectory: pd.DataFrame,
                  feasibility_replay: pd.DataFrame, object_state: pd.DataFrame, raw: RawData, settings: Settings):
    """The demo's verdict row: usable for training or not, why, and the raw content it was made from."""
    meta = _meta(raw, context.partition_key)
    state = object_state if not object_state.empty else None
    with data_errors_as_failures():
        checks = process.human_checks(raw.path(), meta, keypoints_2d, human_trajectory, state, settings.config(),
                                      registered=registered_demos(context))
    row = process.demo_verdict(meta, content_hash(demo_dir(raw.path(), "human", meta.demo_id)), checks,
                               feasibility_replay, state)
    yield dg.Output(row, metadata={"usable": bool(row["usable"].iloc[0]), "reason": str(row["reason"].iloc[0])})
    yield verdict_check_result(checks, meta.demo_id)
