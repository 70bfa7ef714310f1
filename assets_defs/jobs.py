"""Jobs, each an AssetSelection: one partition of a per-demo chain per run, then the per-task fan-in."""

import dagster as dg

from assets_defs.executors import per_demo_execution, per_demo_executor, training_executor
from pipeline.sim.scene import silence_known_mujoco_warnings

# Every process that runs these jobs imports this module (the forkserver preloads the definitions).
silence_known_mujoco_warnings()

calibration_job = dg.define_asset_job("calibration_job", selection=dg.AssetSelection.groups("calibration"),
                                      executor_def=per_demo_executor, config=per_demo_execution(),
                                      tags={"xdiff/kind": "per_demo"})
human_demo_job = dg.define_asset_job("human_demo_job", selection=dg.AssetSelection.groups("human"),
                                     executor_def=per_demo_executor, config=per_demo_execution(),
                                     tags={"xdiff/kind": "per_demo"})
robot_demo_job = dg.define_asset_job("robot_demo_job", selection=dg.AssetSelection.groups("robot"),
                                     executor_def=per_demo_executor, config=per_demo_execution(),
                                     tags={"xdiff/kind": "per_demo"})
training_job = dg.define_asset_job("training_job", selection=dg.AssetSelection.groups("training"),
                                   executor_def=training_executor, tags={"xdiff/kind": "training"})
# Slow closed-loop rollouts; the main job runs it with the main_job preset's handful of rollouts.
evaluation_job = dg.define_asset_job("evaluation_job", selection=dg.AssetSelection.assets("evaluation"),
                                     executor_def=training_executor, tags={"xdiff/kind": "evaluation"})
report_job = dg.define_asset_job("report_job", selection=dg.AssetSelection.assets("report"),
                                 executor_def=training_executor, tags={"xdiff/kind": "report"})

# LeRobot v3.0 export of each task's trained-on demos (video encoding: minutes per task, not in the main job).
export_job = dg.define_asset_job("export_job", selection=dg.AssetSelection.groups("export"),
                                 executor_def=training_executor, tags={"xdiff/kind": "export"})

PER_DEMO_JOBS = (calibration_job, human_demo_job, robot_demo_job)
ALL_JOBS = (*PER_DEMO_JOBS, training_job, evaluation_job, report_job, export_job)
