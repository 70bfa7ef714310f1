"""Per robot demo: robot_trajectory (the unified trajectory of the logged episode) and robot_verdict (after
robot_object_state, in perception.py)."""

import dagster as dg
import pandas as pd

from assets_defs.resources import RawData, Settings, Store
from assets_defs.stages.common import (check_result, check_spec, data_errors_as_failures, figure_metadata,
                                       raw_data_version, stage_asset)
from assets_defs.stages.human import registered_demos, verdict_check_result
from pipeline import figures, process
from pipeline.quality import TRAINABLE
from pipeline.io.folder_hash import content_hash
from pipeline.io.layout import demo_dir, read_meta


@stage_asset("robot_trajectory", kinds={"pinocchio", "parquet"},
             check_specs=[check_spec("robot_trajectory", "trajectory_jumps", "finite poses, TCP speed within a Panda's")])
def robot_trajectory(context: dg.AssetExecutionContext, raw: RawData, store: Store, settings: Settings):
    """Logged robot episode -> unified trajectory (logged TCP pose, or Pinocchio FK)."""
    demo = context.partition_key
    with data_errors_as_failures():
        meta = read_meta(raw.path(), "robot", demo)
        trajectory, check = process.unify_robot(raw.path(), meta, settings.config())
    yield dg.Output(trajectory, data_version=raw_data_version(context, demo_dir(raw.path(), "robot", demo)),
                    metadata={"non_finite_fraction": check.figures["non_finite_fraction"],
                              **figure_metadata(figures.trajectory_3d(trajectory), f"robot_trajectory/{demo}",
                                                store.get())})
    yield check_result(check, demo)


@stage_asset("robot_verdict", kinds={"pandas", "parquet"},
             check_specs=[check_spec("robot_verdict", TRAINABLE, "enough gap-free frames for one chunk, every object "
                                     "seen, object state where the task's other demos have video: what the fan-in "
                                     "needs")])
def robot_verdict(context: dg.AssetExecutionContext, robot_trajectory: pd.DataFrame,
                  robot_object_state: pd.DataFrame, raw: RawData, settings: Settings):
    """The demo's verdict row: usable for training or not, why, and the raw content it was made from."""
    with data_errors_as_failures():
        meta = read_meta(raw.path(), "robot", context.partition_key)
        state = robot_object_state if not robot_object_state.empty else None
        checks = process.robot_checks(raw.path(), meta, robot_trajectory, state, settings.config(),
                                      registered=registered_demos(context))
    row = process.demo_verdict(meta, content_hash(demo_dir(raw.path(), "robot", meta.demo_id)), checks, None, state)
    yield dg.Output(row, metadata={"usable": bool(row["usable"].iloc[0]), "reason": str(row["reason"].iloc[0])})
    yield verdict_check_result(checks, meta.demo_id)
