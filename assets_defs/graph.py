"""Assemble the Definitions from whichever stage modules can be imported."""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field

import dagster as dg

from assets_defs.automation import build_raw_sensor, build_retrain_schedule
from assets_defs.checkpoints import CheckpointIOManager
from assets_defs.executors import per_demo_execution, per_demo_executor, training_executor
from assets_defs.raw import raw_source_specs
from assets_defs.settings import EvaluationSettings, TrainingSettings
from assets_defs.storage import OutputStore, ParquetJsonIOManager, RawData

STAGE_MODULES = (
    "assets_defs.stages.calibration",
    "assets_defs.stages.human",
    "assets_defs.stages.robot",
    "assets_defs.stages.perception",
    "assets_defs.stages.training",
    "assets_defs.stages.evaluation",
)
# Per-demo leaf assets: their new materializations are what the retraining schedule waits for.
PER_DEMO_LEAVES = ("feasibility_replay", "retargeted_trajectory", "robot_trajectory", "object_state",
                   "robot_object_state")
FAN_IN_ROOT = "training_chunks"
JOB_GROUPS = {"calibration_job": "calibration", "human_demo_job": "human", "robot_demo_job": "robot"}
TRAINING_JOB = "training_job"
EVALUATION_JOB = "evaluation_job"  # slow closed-loop rollouts: not one of materialize_all's phases


@dataclass
class Graph:
    assets: list = field(default_factory=list)
    missing: dict[str, str] = field(default_factory=dict)  # stage module -> why it is left out
    jobs: dict[str, dg.UnresolvedAssetJobDefinition] = field(default_factory=dict)

    @property
    def keys(self) -> set[dg.AssetKey]:
        return {k for a in self.assets for k in a.keys}


def collect_stage_assets() -> Graph:
    graph = Graph()
    for name in STAGE_MODULES:
        try:
            module = importlib.import_module(name)
        except ImportError as exc:  # the pipeline/ stage it wraps has not landed
            if not (getattr(exc, "name", "") or "").startswith("pipeline") and "pipeline" not in str(exc):
                raise
            graph.missing[name] = str(exc)
            continue
        graph.assets.extend(module.ASSETS)
        graph.missing.update(getattr(module, "MISSING", {}))
    return graph


def build_definitions() -> tuple[dg.Definitions, Graph]:
    graph = collect_stage_assets()
    keys = graph.keys
    for job_name, group in JOB_GROUPS.items():
        group_keys = [k for a in graph.assets if a.group_names_by_key and
                      all(g == group for g in a.group_names_by_key.values()) for k in a.keys]
        if group_keys:
            graph.jobs[job_name] = dg.define_asset_job(
                job_name, selection=dg.AssetSelection.assets(*group_keys), executor_def=per_demo_executor,
                tags={"xdiff/kind": "per_demo"},
                config=per_demo_execution())
    training_keys = [k for a in graph.assets if set(a.group_names_by_key.values()) == {"training"}
                     for k in a.keys]
    sensors, schedules = [], []
    per_demo_jobs = list(graph.jobs.values())
    if per_demo_jobs:
        sensors.append(build_raw_sensor(per_demo_jobs))
    if training_keys:
        graph.jobs[TRAINING_JOB] = dg.define_asset_job(
            TRAINING_JOB, selection=dg.AssetSelection.assets(*training_keys), executor_def=training_executor,
            tags={"xdiff/kind": "training"})
        leaves = [dg.AssetKey(k) for k in PER_DEMO_LEAVES if dg.AssetKey(k) in keys]
        if dg.AssetKey(FAN_IN_ROOT) in keys and leaves:
            schedules.append(build_retrain_schedule(graph.jobs[TRAINING_JOB], leaves, dg.AssetKey(FAN_IN_ROOT)))
    evaluation_keys = [k for a in graph.assets if set(a.group_names_by_key.values()) == {"evaluation"}
                       for k in a.keys]
    if evaluation_keys:
        graph.jobs[EVALUATION_JOB] = dg.define_asset_job(
            EVALUATION_JOB, selection=dg.AssetSelection.assets(*evaluation_keys), executor_def=training_executor,
            tags={"xdiff/kind": "evaluation"})
    defs = dg.Definitions(
        assets=[*raw_source_specs, *graph.assets],
        jobs=list(graph.jobs.values()),
        sensors=sensors,
        schedules=schedules,
        resources={
            "raw": RawData(),
            "store": OutputStore(),
            "io_manager": ParquetJsonIOManager(),
            "checkpoint_io_manager": CheckpointIOManager(),
            "training": TrainingSettings(),
            "eval_settings": EvaluationSettings(),
        },
    )
    return defs, graph
