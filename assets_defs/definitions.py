"""The Definitions that workspace.yaml loads (`dagster dev -w workspace.yaml`): every asset, check, job, sensor,
schedule and resource, listed statically. A broken stage module fails this import loudly."""

import dagster as dg

from assets_defs import jobs
from assets_defs.executors import dask_asset_job
from assets_defs.automation import raw_data_sensor, retrain_schedule
from assets_defs.raw import raw_source_specs
from assets_defs.resources import resources
from assets_defs.stages.calibration import camera_rig
from assets_defs.stages.evaluation import evaluation, report
from assets_defs.stages.export import lerobot_dataset
from assets_defs.stages.human import feasibility_replay, human_trajectory, human_verdict, keypoints_2d, keypoints_3d
from assets_defs.stages.perception import object_state, robot_object_state
from assets_defs.stages.robot import robot_trajectory, robot_verdict
from assets_defs.stages.task_checks import TASK_CHECKS
from assets_defs.stages.training import (POLICY_ASSETS, keypoint_chunks, kstar_annotations, kstar_classifier,
                                         task_demos, training_chunks)

ASSETS = [camera_rig, keypoints_2d, keypoints_3d, human_trajectory, feasibility_replay, object_state,
          human_verdict, robot_trajectory, robot_object_state, robot_verdict, task_demos,
          training_chunks, keypoint_chunks, kstar_classifier, kstar_annotations, *POLICY_ASSETS, evaluation, report, lerobot_dataset]

defs = dg.Definitions(assets=[*raw_source_specs, *ASSETS], asset_checks=TASK_CHECKS, jobs=list(jobs.ALL_JOBS), sensors=[raw_data_sensor],
                      schedules=[retrain_schedule], resources=resources())


def dask_job(name: str) -> dg.JobDefinition:
    job = dask_asset_job(name)
    return dg.Definitions(assets=[*raw_source_specs, *ASSETS], jobs=[job],
                          resources=resources()).resolve_job_def(job.name)


# A module-level builder so dagster.reconstructable can rebuild the job inside the Dask workers (the one per-demo
# job deployed on Dask and tested; `dask_job(name)` builds the others the same way;
# here, not in executors.py, because they need the assets).
def human_demo_job_dask() -> dg.JobDefinition:
    return dask_job("human_demo_job")
