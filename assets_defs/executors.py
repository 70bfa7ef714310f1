"""Executors sized to the machine: multiprocess for per-demo runs, in-process for training."""

from __future__ import annotations

import os

import dagster as dg

CPU_COUNT = max(1, os.cpu_count() or 1)

# Per-demo jobs accept either executor through run config; their default is multiprocess with
# one step process per core. The forkserver preloads the definitions (numpy, torch, pipeline),
# so a step process starts in well under a second instead of re-importing everything.
per_demo_executor = dg.multi_or_in_process_executor
MULTIPROCESS_EXECUTION = {"multiprocess": {
    "max_concurrent": CPU_COUNT,
    "start_method": {"forkserver": {"preload_modules": ["assets_defs.definitions"]}},
}}
IN_PROCESS_EXECUTION = {"in_process": {}}


def per_demo_execution(in_process: bool = False) -> dict:
    return {"execution": {"config": IN_PROCESS_EXECUTION if in_process else MULTIPROCESS_EXECUTION}}


# Training steps form a chain and already use every core through torch threads.
training_executor = dg.in_process_executor


# --- Dask distributed (dagster-dask): the per-demo jobs with one Dask task per step --------------------------
# The run config names the cluster: {"execution": {"config": {"cluster": {"existing": {"address": ...}}}}}
# for a running scheduler, or {"slurm": {...}} for dask-jobqueue on a SLURM cluster (docs/deploy.md).

_DASK_GROUPS = {"calibration_job": "calibration", "human_demo_job": "human", "robot_demo_job": "robot"}


def dask_execution(scheduler_address: str) -> dict:
    return {"execution": {"config": {"cluster": {"existing": {"address": scheduler_address}}}}}


def _dask_job(name: str) -> dg.JobDefinition:
    from dagster_dask import dask_executor

    from assets_defs.definitions import ASSETS
    from assets_defs.raw import raw_source_specs
    from assets_defs.resources import resources

    job = dg.define_asset_job(f"{name}_dask", selection=dg.AssetSelection.groups(_DASK_GROUPS[name]),
                              executor_def=dask_executor, tags={"xdiff/kind": "per_demo"})
    return dg.Definitions(assets=[*raw_source_specs, *ASSETS], jobs=[job],
                          resources=resources()).resolve_job_def(job.name)


# Module-level builders so dagster.reconstructable can rebuild each job inside the Dask workers.
def calibration_job_dask() -> dg.JobDefinition:
    return _dask_job("calibration_job")


def human_demo_job_dask() -> dg.JobDefinition:
    return _dask_job("human_demo_job")


def robot_demo_job_dask() -> dg.JobDefinition:
    return _dask_job("robot_demo_job")
