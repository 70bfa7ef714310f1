"""Materialize the whole graph into a persistent instance: the main job's entry point.

    from assets_defs.run import materialize_all
    summary = materialize_all("data/raw", "data/outputs", "data/dagster_home")

Like "Materialize unsynced" in the UI, only partitions that are missing or stale (changed raw
content hash, new code version, or an updated input) are run, plus everything downstream of
them; so a second call with unchanged inputs runs nothing.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import logging
import os
import re
import threading
import time
from collections import defaultdict
import multiprocessing
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Iterator, Mapping

import dagster as dg
import psutil
import yaml
from dagster._core.asset_graph_view.asset_graph_view import AssetGraphView, TemporalContext
from dagster._core.definitions.data_version import (CachingStaleStatusResolver, StaleStatus,
                                                    extract_data_provenance_from_entry,
                                                    extract_data_version_from_entry)
from dagster._core.definitions.repository_definition.valid_definitions import SINGLETON_REPOSITORY_NAME
from dagster._core.events import DagsterEventType
from dagster._core.execution.api import execute_run
from dagster._core.remote_origin import (CodeLocationOrigin, ManagedGrpcPythonEnvCodeLocationOrigin, RemoteJobOrigin,
                                         RemoteRepositoryOrigin)
from dagster._core.storage.defs_state.base import set_defs_state_storage
from dagster._core.types.loadable_target_origin import LoadableTargetOrigin
from dagster._core.utils import make_new_run_id
from dagster._core.workspace.load import location_origins_from_yaml_paths
from dagster._time import get_current_datetime

from assets_defs.automation import (DOES_TAG, MANIFEST_KEY, RAW_HASH_TAG, RETRAIN_LEAVES, RUN_KEY_TAG, _folder_noun,
                                    per_demo_updates_since)
from assets_defs import jobs, progress as run_progress
from assets_defs.definitions import defs
from assets_defs.executors import CPU_COUNT, per_demo_execution
from assets_defs.resources import OVERRIDES, PRESET, run_config_for
from assets_defs.raw import KIND_BY_JOB, RawFolder, refused_demo_tasks, register_raw, scan_raw
from assets_defs.stages.common import PARTITIONS
from pipeline.config import RunConfig, as_dict, asset_version, load_config
from pipeline.learning.methods import METHOD_TABLE
from pipeline.io.store import OutputStore
from pipeline.stages import STAGES

# The code location `make ui` loads (workspace.yaml: python_module assets_defs.definitions) and its repository.
# Every run the main job starts carries that location's origin (remote_job_origin, as the runs the UI, the sensor
# and the schedule launch do), so it shows on the Overview timeline and can be re-executed from the UI; the label
# tag files it under its job.
CODE_LOCATION = "assets_defs.definitions"
REPOSITORY_LABEL = f"{SINGLETON_REPOSITORY_NAME}@{CODE_LOCATION}"
WORKSPACE_FILE = Path(__file__).resolve().parent.parent / "workspace.yaml"
ENTRY_TAG, PID_TAG = "xdiff/entry", "xdiff/pid"
TEMP_FILE = re.compile(r"^\..+\.tmp$")  # pipeline.io.atomic's temp names: .<name>.<random>.tmp
POLICY_METHOD = {spec.asset: method for method, spec in METHOD_TABLE.items()}  # policy asset -> its method
PROGRESS_INTERVAL_S = 1.0  # how often PhaseWatch reads the event logs of a phase's runs in flight


def _job(name: str) -> dg.JobDefinition:
    return defs.resolve_job_def(name)


# Module-level builders so dagster.reconstructable can rebuild each job in step processes.
def calibration_job() -> dg.JobDefinition:
    return _job("calibration_job")


def human_demo_job() -> dg.JobDefinition:
    return _job("human_demo_job")


def robot_demo_job() -> dg.JobDefinition:
    return _job("robot_demo_job")


def training_job() -> dg.JobDefinition:
    return _job("training_job")


def evaluation_job() -> dg.JobDefinition:
    return _job("evaluation_job")


def report_job() -> dg.JobDefinition:
    return _job("report_job")


_BUILDERS = {f.__name__: f for f in (calibration_job, human_demo_job, robot_demo_job, training_job, evaluation_job,
                                     report_job)}


def _job_partitions() -> dict[str, str | None]:
    """Job -> the dynamic partition set its runs go over (None: one unpartitioned run): the partitions its stages
    are declared with (pipeline.stages), one partition kind per job."""
    graph = defs.resolve_asset_graph()
    out = {}
    for job in jobs.ALL_JOBS:
        kinds = {STAGES[k.to_user_string()].partition for k in job.selection.resolve(graph)}
        if len(kinds) != 1:
            raise ValueError(f"{job.name} selects stages of partition kinds {sorted(kinds)}; a job runs over one")
        partitions_def = PARTITIONS[kinds.pop()]
        out[job.name] = partitions_def.name if partitions_def is not None else None
    return out


_JOB_PARTITIONS = _job_partitions()

# Calibration first (human demos need the rig), then every demo, then each task's demo manifest (task_demos,
# a training_job run of that one asset), then the rest of the fan-in where the manifest changed.
PHASES = (("calibration", ("calibration_job",)), ("demos", ("robot_demo_job", "human_demo_job")),
          ("manifests", ("training_job",)), ("training", ("training_job",)))
# With evaluate=True (the main job): a handful of simulated rollouts per task (the preset's evaluation.*), then
# the report over every task.
EVALUATION_PHASES = (("evaluation", ("evaluation_job",)), ("report", ("report_job",)))


@dataclass
class RunOutcome:
    job: str
    partition: str | None
    assets: list[str]
    run_id: str
    success: bool
    step_seconds: dict[str, float] = field(default_factory=dict)
    errors: list[str] = field(default_factory=list)


@dataclass
class Summary:
    runs: list[RunOutcome] = field(default_factory=list)
    phase_seconds: dict[str, float] = field(default_factory=dict)
    total_seconds: float = 0.0
    problems: list[str] = field(default_factory=list)  # raw folders refused by registration, with the reason
    swept_runs: list[str] = field(default_factory=list)  # run ids of killed runs marked failed at the start
    swept_temp_files: list[str] = field(default_factory=list)
    config_stale: list[str] = field(default_factory=list)  # what this run's config staled, before it ran (lines)

    def stage_seconds(self) -> dict[str, tuple[int, float]]:
        """asset -> (partitions materialized, summed step wall time)."""
        out: dict[str, list] = defaultdict(lambda: [0, 0.0])
        for run in self.runs:
            for step, seconds in run.step_seconds.items():
                out[step][0] += 1
                out[step][1] += seconds
        return {k: (v[0], v[1]) for k, v in out.items()}

    @property
    def failures(self) -> list[RunOutcome]:
        return [r for r in self.runs if not r.success]

    def table(self) -> str:
        lines = [f"{'stage':<28}{'partitions':>11}{'step time (s)':>15}"]
        for name, (count, seconds) in sorted(self.stage_seconds().items()):
            lines.append(f"{name:<28}{count:>11}{seconds:>15.1f}")
        lines.append("phases (wall s): " + ", ".join(f"{k}={v:.1f}" for k, v in self.phase_seconds.items()))
        lines.append(f"total wall time: {self.total_seconds:.1f} s, runs: {len(self.runs)}, "
                     f"failed: {len(self.failures)}")
        for run in self.failures:
            lines.append(f"  FAILED {run.job}[{run.partition}]: " + " | ".join(run.errors)[:500])
        lines.extend(f"  REFUSED {line}" for line in self.problems)
        if self.swept_runs or self.swept_temp_files:
            lines.append(f"cleaned up after an earlier kill: {len(self.swept_runs)} run(s) marked failed, "
                         f"{len(self.swept_temp_files)} temp file(s) removed")
        return "\n".join(lines)


def stale_resolver(instance: dg.DagsterInstance, asset_graph) -> CachingStaleStatusResolver:
    view = AssetGraphView(temporal_context=TemporalContext(effective_dt=get_current_datetime(), last_event_id=None),
                          instance=instance, asset_graph=asset_graph)
    return CachingStaleStatusResolver(instance=instance, asset_graph=asset_graph, loading_context=view)


def with_downstream(asset_graph, job_keys: set, keys: Iterable[dg.AssetKey]) -> list[dg.AssetKey]:
    """`keys` and everything downstream of them inside the job, sorted by name."""
    todo, selected = list(keys), set()
    while todo:
        key = todo.pop()
        if key in selected:
            continue
        selected.add(key)
        todo.extend(c for c in asset_graph.get(key).child_keys if c in job_keys)
    return sorted(selected, key=lambda k: k.to_user_string())


NEW_INPUT_REASONS = ("has a new dependency materialization", "has a new dependency data version")


def inputs_unchanged(instance: dg.DagsterInstance, resolver: CachingStaleStatusResolver, key: dg.AssetKey,
                     partition: str | None) -> bool:
    """Whether a partition Dagster calls stale only has "new dependency materialization" causes on same-partition
    inputs whose data version is still the one it recorded as its input.

    Dagster decides a partitioned input's news by a storage-id cursor that is the input asset's latest record over
    all partitions at read time; with per-demo runs landing at once (the Postgres deployment's daemon) it has
    flagged a verdict whose inputs had not changed (CI, session 7), though the latest-record race itself is fixed
    (assets_defs/postgres_storage.py). The data versions decide here: a rerun would reproduce the same output."""
    causes = resolver.get_stale_causes(key, partition)
    if not causes or resolver.get_status(key, partition) != StaleStatus.STALE:
        return False
    record = instance.get_latest_data_version_record(key, False, partition)
    provenance = extract_data_provenance_from_entry(record.event_log_entry) if record else None
    if provenance is None:
        return False
    for cause in causes:
        dep = cause.dependency
        if cause.reason not in NEW_INPUT_REASONS or dep is None or dep.partition_key != partition:
            return False
        recorded = provenance.input_data_versions.get(dep.asset_key)
        current = instance.get_latest_data_version_record(dep.asset_key, False, partition)
        current_version = extract_data_version_from_entry(current.event_log_entry) if current else None
        # An input's recorded version is the sha256 of its partitions' versions joined (one partition here); a
        # `deps=` dependency records the version itself.
        if recorded is None or current_version is None or recorded.value not in \
                (current_version.value, hashlib.sha256(current_version.value.encode()).hexdigest()):
            return False
    return True


def unsynced_plan(instance: dg.DagsterInstance, asset_graph, job_keys: Iterable[dg.AssetKey],
                  partitions: Iterable[str | None],
                  config_stale: Mapping[dg.AssetKey, Mapping[str | None, str]] | None = None,
                  ) -> dict[str | None, list[dg.AssetKey]]:
    """Partition -> assets of the job to run there: missing or stale ones and their downstream in the job.
    A partition whose same-partition inputs kept their recorded data versions is in sync (`inputs_unchanged`).
    `config_stale` (from `config_staleness`) adds what the run's config stales."""
    resolver = stale_resolver(instance, asset_graph)
    job_keys = set(job_keys)
    config_stale = config_stale or {}
    plan = {}
    for partition in partitions:
        selected = with_downstream(asset_graph, job_keys,
                                   [k for k in job_keys if partition in config_stale.get(k, {}) or
                                    (resolver.get_status(k, partition) != StaleStatus.FRESH
                                     and not inputs_unchanged(instance, resolver, k, partition))])
        if selected:
            plan[partition] = selected
    return plan


# --- Config staleness ------------------------------------------------------------------------------------

def recorded_config(run: dg.DagsterRun | None) -> tuple[str, dict]:
    """(preset, overrides) a run used: its `settings` resource config, the definitions' defaults where unset."""
    settings = ((run.run_config or {}).get("resources", {}).get("settings", {}).get("config", {})
                if run is not None else {})
    return settings.get("preset", PRESET), dict(settings.get("overrides", OVERRIDES))


def _flat(value, prefix: str = "") -> dict[str, object]:
    if isinstance(value, dict):
        out = {}
        for key, item in value.items():
            out.update(_flat(item, f"{prefix}{key}."))
        return out
    return {prefix[:-1]: value}


def config_difference(before: RunConfig, after: RunConfig, reads: Iterable[str]) -> str:
    """The changed config keys under the paths a stage reads, in words ("policy.num_steps 150 -> 20")."""
    old, new = _flat(as_dict(before)), _flat(as_dict(after))
    prefixes = tuple(f"{path}." for path in reads)
    changed = [key for key in sorted(set(old) | set(new))
               if old.get(key) != new.get(key) and (not prefixes or key.startswith(prefixes))]
    return ", ".join(f"{key} {old.get(key)!r} -> {new.get(key)!r}" for key in changed[:4]) + \
        (f" (+{len(changed) - 4} more)" if len(changed) > 4 else "") or "the stage's config"


def config_staleness(instance: dg.DagsterInstance, asset_graph, requested: RunConfig,
                     ) -> dict[dg.AssetKey, dict[str | None, str]]:
    """asset -> {partition: why} for every materialized partition whose stage version under the config of the run
    that made it (read from that run's own run config) differs from its version under `requested`, plus their
    downstream over the graph where the partition carries over (same partition set, or the unpartitioned report).
    Per-demo -> per-task edges are left to the task manifest, whose data version is the demos' stored content.

    Dagster's code versions are those of the definitions' config (assets_defs.resources.DEFINITIONS_CONFIG); this
    is what makes a `--set`, a preset or a launchpad config stale exactly the stages that read the changed keys."""
    runs: dict[str, dg.DagsterRun | None] = {}
    configs: dict[str, RunConfig | None] = {}
    stale: dict[dg.AssetKey, dict[str | None, str]] = {}
    for key in asset_graph.materializable_asset_keys:
        name = key.to_user_string()
        if name not in STAGES:
            continue
        node = asset_graph.get(key)
        wanted = asset_version(name, requested)
        partitions = (instance.get_dynamic_partitions(node.partitions_def.name) if node.partitions_def else [None])
        for partition in partitions:
            records = instance.fetch_materializations(
                dg.AssetRecordsFilter(asset_key=key, asset_partitions=None if partition is None else [partition]),
                limit=1).records
            if not records:
                continue
            run_id = records[0].run_id
            if run_id not in runs:
                runs[run_id] = instance.get_run_by_id(run_id)
                preset, overrides = recorded_config(runs[run_id])
                try:
                    configs[run_id] = load_config(preset, overrides)
                except ValueError:  # a preset or key this code no longer has
                    configs[run_id] = None
            before = configs[run_id]
            if before is None:
                stale.setdefault(key, {})[partition] = "made under a config this code cannot read"
            elif asset_version(name, before) != wanted:
                stale.setdefault(key, {})[partition] = config_difference(before, requested,
                                                                         STAGES[name].reads + (
                                                                             ("policy", "chunk") if STAGES[name].method
                                                                             else ()))
    todo = [(key, partition, why) for key, parts in stale.items() for partition, why in parts.items()]
    while todo:
        key, partition, why = todo.pop()
        node = asset_graph.get(key)
        for child in node.child_keys:
            child_def = asset_graph.get(child).partitions_def
            if child_def is None:
                target = None
            elif node.partitions_def is not None and child_def.name == node.partitions_def.name:
                target = partition
            else:
                continue
            if target not in stale.setdefault(child, {}):
                stale[child][target] = f"downstream of {key.to_user_string()}"
                todo.append((child, target, why))
    return {key: parts for key, parts in stale.items() if parts}


def config_staleness_lines(stale: Mapping[dg.AssetKey, Mapping[str | None, str]]) -> list[str]:
    """One line per stale asset: how many partitions, and why."""
    lines = []
    for key in sorted(stale, key=lambda k: k.to_user_string()):
        reasons = sorted(set(stale[key].values()))
        count = len(stale[key])
        where = "" if list(stale[key]) == [None] else f" ({count} partition{'s' if count != 1 else ''})"
        lines.append(f"{key.to_user_string()}{where}: {'; '.join(reasons)[:300]}")
    return lines


def _error_text(error) -> str:
    """The user-facing message: the innermost cause of Dagster's wrapper errors."""
    if error is None:
        return "failed"
    while error.cause is not None and "Error occurred while executing" in error.message:
        error = error.cause
    return error.message.strip()


def _outcome(instance: dg.DagsterInstance, job: str, partition: str | None, assets: list[dg.AssetKey],
             result) -> RunOutcome:
    starts: dict[str, float] = {}
    outcome = RunOutcome(job, partition, [a.to_user_string() for a in assets], result.run_id, result.success)
    for record in instance.all_logs(result.run_id):
        event = record.dagster_event
        if event is None or event.step_key is None:
            continue
        if event.event_type == DagsterEventType.STEP_START:
            starts[event.step_key] = record.timestamp
        elif event.event_type == DagsterEventType.STEP_SUCCESS and event.step_key in starts:
            outcome.step_seconds[event.step_key] = record.timestamp - starts[event.step_key]
        elif event.event_type == DagsterEventType.STEP_FAILURE:
            outcome.errors.append(f"{event.step_key}: {_error_text(event.step_failure_data.error)}")
    if not result.success and not outcome.errors:  # failed outside any step (e.g. executor start-up)
        for record in instance.all_logs(result.run_id, of_type={DagsterEventType.RUN_FAILURE,
                                                                  DagsterEventType.ENGINE_EVENT}):
            error = getattr(record.dagster_event.event_specific_data, "error", None)
            if error is not None:
                outcome.errors.append(_error_text(error))
        outcome.errors = outcome.errors or ["run failed"]
    return outcome



def manifest_plan(instance: dg.DagsterInstance, asset_graph, task_partitions: Iterable[str]) -> dict[str, list[dg.AssetKey]]:
    """Task -> [task_demos] where the task's manifest is missing or unsynced, or any demo got a new verdict since
    it was made (Dagster stops tracking AllPartitionMapping dependencies above 100 upstream partitions, so the
    verdicts are counted too). Refreshing a manifest is cheap; its data version changes only with the task's own
    demos, so Dagster's staleness of everything below it is then exact per task."""
    resolver = stale_resolver(instance, asset_graph)
    plan = {}
    for task in task_partitions:
        if resolver.get_status(MANIFEST_KEY, task) != StaleStatus.FRESH or \
                per_demo_updates_since(instance, RETRAIN_LEAVES, MANIFEST_KEY, task)[0]:
            plan[task] = [MANIFEST_KEY]
    return plan


def manifest_lists_usable(store: OutputStore, task: str, demos: Iterable[str]) -> bool:
    """Whether the task's stored manifest still lists one of `demos` as usable (so it must be refreshed)."""
    if not store.exists("task_demos", task, ".parquet"):
        return False
    manifest = store.read_frame("task_demos", task)
    return bool(manifest[manifest["demo"].isin(list(demos))]["usable"].any())


def does_text(job: str, partition: str | None, assets: Iterable[dg.AssetKey]) -> str:
    """What a main-job run does, in words (its `xdiff/does` tag, as on the sensor's and the schedule's runs):
    "process human demo push_plate-human-0003", "refresh manifest push_plate", "retrain push_plate:
    keypoint_chunks, ... and 8 policies", "evaluate push_plate", "write the report"."""
    names = sorted(a.to_user_string() for a in assets)
    kind = KIND_BY_JOB.get(job)
    if kind is not None:
        return f"process {_folder_noun(kind.name)} {partition}"
    if job == "training_job":
        if names == [MANIFEST_KEY.to_user_string()]:
            return f"refresh manifest {partition}"
        policies = [n for n in names if n in POLICY_METHOD]
        others = [n for n in names if n not in POLICY_METHOD]
        words = others + (policies if len(policies) <= 2 else [f"{len(policies)} policies"])
        return f"retrain {partition}: " + (", ".join(words[:-1]) + " and " if len(words) > 1 else "") + words[-1]
    if job == "evaluation_job":
        return f"evaluate {partition} (simulated rollouts)"
    if job == "report_job":
        return "write the report"
    return f"{job} {partition or ''}".strip()


def _run_tags(job: str, partition: str | None, folder: RawFolder | None,
              assets: Iterable[dg.AssetKey] = ()) -> dict[str, str]:
    """Tags that file the run under its job in the UI, say what it does (`xdiff/does`) and give a per-folder run
    the sensor's run key."""
    tags = {ENTRY_TAG: "materialize_all", PID_TAG: str(os.getpid()), ".dagster/repository": REPOSITORY_LABEL,
            DOES_TAG: does_text(job, partition, assets)}
    if partition is not None:
        tags["dagster/partition"] = partition
    if folder is not None:
        tags[RUN_KEY_TAG] = folder.run_key
        tags[RAW_HASH_TAG] = folder.content_hash
    return tags


@contextlib.contextmanager
def live_state_storage(instance: dg.DagsterInstance) -> Iterator[None]:
    """Point Dagster's definitions-state storage (a context variable) at `instance`'s for the block.

    Dagster 1.13 sets that variable when an instance is entered and never resets it (DagsterInstance.__exit__ only
    disposes), so after a run that entered an instance of its own it can hold the storage of an instance that has
    since been garbage-collected. Loading definitions then fails with "Attempted to resolve undefined
    DagsterInstance weakref", depending on when the collector ran: a flaky failure (tests/test_unsynced_plan.py
    under load). Every run this module starts is wrapped in it."""
    with set_defs_state_storage(instance.defs_state_storage):
        yield


@functools.lru_cache(maxsize=1)
def code_location_origin() -> CodeLocationOrigin:
    """The origin of the code location `make ui` loads, read from the project's workspace.yaml as `dagster dev
    -w workspace.yaml` reads it (the same origin the UI, the sensor and the schedule record on their runs); the
    same module-based origin when the file is not there (an installed package)."""
    if WORKSPACE_FILE.exists():
        for origin in location_origins_from_yaml_paths([str(WORKSPACE_FILE)]):
            if origin.location_name == CODE_LOCATION:
                return origin
    return ManagedGrpcPythonEnvCodeLocationOrigin(
        LoadableTargetOrigin(module_name=CODE_LOCATION, working_directory=str(WORKSPACE_FILE.parent)),
        location_name=CODE_LOCATION)


def remote_job_origin(job: str) -> RemoteJobOrigin:
    """Job `job` of the definitions' repository in the code location (what a run launched from the UI records)."""
    return RemoteJobOrigin(RemoteRepositoryOrigin(code_location_origin(), SINGLETON_REPOSITORY_NAME), job)


def _execute(instance: dg.DagsterInstance, job: str, partition: str | None, assets: list[dg.AssetKey],
             run_config: dict, tags: dict[str, str], run_id: str | None = None) -> RunOutcome:
    """One run, in this process: what `dg.execute_job` does (the reconstructable job with its repository load
    data, a run created for the asset subset, executed synchronously), except that the run is created with the
    code location's origin (`remote_job_origin`), which `execute_job` cannot pass."""
    tags = {**tags, PID_TAG: str(os.getpid())}
    with live_state_storage(instance):
        recon = dg.reconstructable(_BUILDERS[job])
        load_data = recon.repository.get_definition().repository_load_data
        recon = recon.with_repository_load_data(load_data)
        job_def = recon.get_definition()
        run = instance.create_run_for_job(job_def=job_def, run_id=run_id, run_config=run_config,
                                          tags={**job_def.run_tags, **tags}, asset_selection=frozenset(assets),
                                          job_code_origin=recon.get_python_origin(),
                                          remote_job_origin=remote_job_origin(job), repository_load_data=load_data)
        with execute_run(recon, run, instance, raise_on_error=False) as result:
            return _outcome(instance, job, partition, assets, result)


def _execute_in_worker(instance_ref, job: str, partition: str | None, assets: list[str],
                       run_config: dict, tags: dict[str, str], run_id: str | None = None) -> RunOutcome:
    """One run in a pool process. Runs are never started from several threads of one process:
    Dagster reconfigures `logging` per run, which deadlocks against another run's log calls."""
    with dg.DagsterInstance.from_ref(instance_ref) as instance:
        return _execute(instance, job, partition, [dg.AssetKey.from_user_string(a) for a in assets], run_config,
                        tags, run_id)


# --- Clean-up after a killed main job -------------------------------------------------------------

def _process_alive_since(pid: int, since: float) -> bool:
    """Whether process `pid` exists and started no later than `since` (else the id was reused)."""
    try:
        return psutil.Process(pid).create_time() <= since + 1.0
    except (psutil.NoSuchProcess, psutil.AccessDenied, ValueError):
        return False


def fail_dead_runs(instance: dg.DagsterInstance, started_at: float) -> list[str]:
    """Mark this entry point's runs that can no longer finish as failed; returns their run ids.

    A run of `materialize_all` that is still queued/started but whose orchestrating process is gone (killed, e.g.
    `kill -9` of the main job), or that has no process id and began before `started_at`, stays STARTED for good
    otherwise. Runs launched by the UI or the daemon are left to Dagster's own run monitoring.
    """
    active = [dg.DagsterRunStatus.NOT_STARTED, dg.DagsterRunStatus.STARTING, dg.DagsterRunStatus.STARTED,
              dg.DagsterRunStatus.CANCELING]
    swept = []
    for record in instance.get_run_records(dg.RunsFilter(statuses=active, tags={ENTRY_TAG: "materialize_all"})):
        run = record.dagster_run
        begun = record.start_time or record.create_timestamp.timestamp()
        pid = run.tags.get(PID_TAG)
        alive = _process_alive_since(int(pid), begun) if pid and pid.isdigit() else begun >= started_at
        if alive:
            continue
        instance.report_run_failed(run, message=f"The process running this run (pid {pid}) is gone (killed); "
                                                "marked failed by the next main job.")
        swept.append(run.run_id)
    return swept


def sweep_temp_files(outputs_root: Path, started_at: float) -> list[str]:
    """Remove atomic-write temp files (`.<name>.<random>.tmp`) last written before `started_at`: what a killed
    writer left behind. A live writer's temp file is younger and is renamed over its target within seconds."""
    removed = []
    if not outputs_root.is_dir():
        return removed
    for path in outputs_root.rglob(".*.tmp"):
        try:
            if TEMP_FILE.match(path.name) and path.is_file() and not path.is_symlink() and \
                    path.stat().st_mtime < started_at:
                path.unlink()
                removed.append(str(path))
        except FileNotFoundError:
            continue  # renamed or removed meanwhile
    return removed


# --- The entry point --------------------------------------------------------------------------------

# Instance settings of the project's dagster.yaml: no telemetry, and no "Join the Dagster community" dialog over the
# first page of `make ui` (Dagster's `nux` setting; the dialog asks for an e-mail address and is otherwise harmless).
INSTANCE_SETTINGS = {"telemetry": "telemetry:\n  enabled: false\n", "nux": "nux:\n  enabled: false\n"}


def write_instance_settings(config_file: Path) -> None:
    """Create the instance's dagster.yaml (embedded SQLite storage in its folder) with INSTANCE_SETTINGS, or add
    those of them an existing file does not set (what it sets is left as it is)."""
    if not config_file.exists():  # the embedded SQLite instance `make ui` shows; deploy.md for more
        config_file.write_text("# Embedded SQLite storage in this folder (see docs/deploy.md to scale out).\n"
                               + "".join(INSTANCE_SETTINGS.values()))
        return
    text = config_file.read_text()
    present = yaml.safe_load(text) or {}
    missing = [block for key, block in INSTANCE_SETTINGS.items() if key not in present]
    if missing:
        config_file.write_text(text + ("" if text.endswith("\n") or not text else "\n") + "".join(missing))


# --- Progress inside a phase ----------------------------------------------------------------------------

@dataclass
class PhaseStatus:
    """What `progress` receives: a phase's runs done, what each run in flight is doing, and the time left."""
    phase: str
    done: int  # runs finished
    total: int  # runs in the phase
    elapsed: float  # seconds since the phase began
    running: list[str] = field(default_factory=list)  # per run in flight: "push_plate policy_naive step 40/150"
    steps_done: int = 0  # policy training steps done, over every run of the phase
    steps_total: int = 0  # policy training steps the phase's runs will take (0: a phase without training)
    seconds_left: float | None = None  # estimate; None until there is something to estimate from


Progress = Callable[[PhaseStatus], None]


def planned_steps(cfg: RunConfig, assets: Iterable[dg.AssetKey]) -> int:
    """Training steps of the policy assets among `assets` under `cfg`."""
    return sum(cfg.train_config(POLICY_METHOD[a.to_user_string()]).num_steps for a in assets
               if a.to_user_string() in POLICY_METHOD)


def policy_cost(cfg: RunConfig, asset: dg.AssetKey) -> float:
    """A policy asset's training cost in denoiser steps (DemoDiffusion trains two denoisers); 0 for the rest."""
    method = POLICY_METHOD.get(asset.to_user_string())
    return 0.0 if method is None else float(cfg.train_config(method).num_steps * len(METHOD_TABLE[method].stages))


def training_waves(plan: Mapping[str, list[dg.AssetKey]], slots: int, cost: Callable[[dg.AssetKey], float]
                   ) -> list[list[tuple[str, list[dg.AssetKey]]]]:
    """The training phase's runs, in waves that keep `slots` parallel runs busy.

    One slot: one run per task, fan-in and policies together. More: first each task's fan-in (every asset that
    is not a policy), then each task's policies in `slots` groups of about equal cost (costliest first, each to
    the cheapest group so far), every task's groups ordered costliest first. Without the split, three tasks on
    two cores train the third task alone on one core while the other idles."""
    if slots <= 1:
        return [[(task, list(assets)) for task, assets in plan.items()]]
    fan_in, groups = [], []
    for task, assets in plan.items():
        policies = sorted((a for a in assets if a.to_user_string() in POLICY_METHOD),
                          key=lambda a: (-cost(a), a.to_user_string()))
        rest = [a for a in assets if a.to_user_string() not in POLICY_METHOD]
        if rest:
            fan_in.append((task, rest))
        buckets: list[list[dg.AssetKey]] = [[] for _ in range(min(slots, len(policies)))]
        for asset in policies:
            min(buckets, key=lambda b: sum(map(cost, b))).append(asset)
        groups += [(task, bucket) for bucket in buckets]
    groups.sort(key=lambda g: -sum(map(cost, g[1])))
    return [wave for wave in (fan_in, groups) if wave]


@dataclass
class _RunState:
    label: str  # the run's partition (or job)
    planned: int  # its policy steps
    started: float | None = None  # the run's start time (its run record)
    finished: bool = False
    cursor: str | None = None  # event-log cursor: records already read
    step: str = ""  # the step (asset) it is in
    policies: dict[str, list] = field(default_factory=dict)  # asset -> [first step, its time, step, time, total]

    def steps_done(self) -> int:
        return self.planned if self.finished else min(self.planned, sum(p[2] for p in self.policies.values()))


class PhaseWatch:
    """Progress inside a phase, read from the event logs of its runs while they run.

    Every `interval` seconds a thread lists which of the phase's runs have started (the run records), reads the
    events each logged since the last look (`get_records_for_run` with its cursor: the step it is in, and the
    policies' step lines, assets_defs.progress), and calls `progress` with a PhaseStatus. The runs may execute in
    this process or in pool processes; only the instance's storage is shared. The time left: per-run speed in
    policy steps per second and the mean time a run spends before its first policy step, measured so far,
    list-scheduled over `slots` parallel runs (progress.seconds_left); in a phase without training, the mean
    wall time per finished run. A failed read of the event log never stops the phase (the next look retries)."""

    def __init__(self, instance: dg.DagsterInstance, phase: str, runs: Mapping[str, tuple[str, int]], slots: int,
                 progress: Progress, interval: float = 1.0):
        self.phase, self.slots, self.progress, self.interval = phase, max(1, slots), progress, interval
        self.runs = {run_id: _RunState(label, planned) for run_id, (label, planned) in runs.items()}
        self.order = list(runs)
        self.begun = time.time()
        self.lock = threading.RLock()
        self.stop = threading.Event()
        self._instance = instance
        self._reader: dg.DagsterInstance | None = None
        self._thread = threading.Thread(target=self._loop, name=f"xdiff-progress-{phase}", daemon=True)

    def __enter__(self) -> "PhaseWatch":
        # The thread reads through an instance of its own (the caller's may be running a run in this process).
        self._reader = dg.DagsterInstance.from_ref(self._instance.get_ref()) if self._instance.is_persistent \
            else self._instance
        self.report()
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self._thread.join()
        if self._reader is not None and self._reader is not self._instance:
            self._reader.dispose()

    def run_finished(self, run_id: str) -> None:
        with self.lock:
            self.runs[run_id].finished = True
        self.report()

    def report(self, from_thread: bool = False) -> None:
        with self.lock:  # one report at a time, in order (the thread and the caller's thread both report)
            if from_thread and all(r.finished for r in self.runs.values()):
                return  # the caller reported the phase's end
            self.progress(self.status())

    def _loop(self) -> None:
        while not self.stop.wait(self.interval):
            try:
                self.poll()
                self.report(from_thread=True)
            except Exception:  # noqa: BLE001 - progress is best effort; a locked or busy storage is read next time
                continue

    def poll(self) -> None:
        pending = [run_id for run_id in self.order if not self.runs[run_id].finished]
        if not pending:
            return
        for record in self._reader.get_run_records(dg.RunsFilter(run_ids=pending)):
            run_id = record.dagster_run.run_id
            if record.start_time is None:
                continue
            connection = self._reader.get_records_for_run(run_id, cursor=self.runs[run_id].cursor)
            with self.lock:
                state = self.runs[run_id]
                state.started = state.started or record.start_time
                state.cursor = connection.cursor
                for event_record in connection.records:
                    self._read(state, event_record.event_log_entry)

    @staticmethod
    def _read(state: _RunState, entry) -> None:
        event = entry.dagster_event
        if event is not None:
            if event.event_type == DagsterEventType.STEP_START and event.step_key:
                state.step = event.step_key
            return
        parsed = run_progress.parse_step_line(entry.user_message)
        if parsed is None:
            return
        asset, _, step, total = parsed
        state.step = asset
        seen = state.policies.setdefault(asset, [step, entry.timestamp, step, entry.timestamp, total])
        seen[2:] = [step, entry.timestamp, total]

    def status(self) -> PhaseStatus:
        now = time.time()
        with self.lock:
            runs = [self.runs[run_id] for run_id in self.order]
            done = sum(r.finished for r in runs)
            running = [r for r in runs if r.started is not None and not r.finished]
            words = []
            for r in running:
                p = r.policies.get(r.step)
                words.append(f"{r.label} {r.step} step {p[2]}/{p[4]}" if p else f"{r.label} {r.step or 'starting'}")
            status = PhaseStatus(self.phase, done, len(runs), now - self.begun, words,
                                 sum(r.steps_done() for r in runs), sum(r.planned for r in runs))
            status.seconds_left = self._seconds_left(runs, running, now, done)
        return status

    def _seconds_left(self, runs: list[_RunState], running: list[_RunState], now: float, done: int) -> float | None:
        if done == len(runs):
            return 0.0
        if not any(r.planned for r in runs):  # no training: wall time per finished run so far
            return (now - self.begun) * (len(runs) - done) / done if done else None
        policies = [p for r in runs for p in r.policies.values() if p[2] > p[0]]
        seconds = sum(p[3] - p[1] for p in policies)
        if not policies or seconds <= 0:
            return None
        per_step = seconds / sum(p[2] - p[0] for p in policies)  # one run's seconds per policy step
        leads = [min(p[1] for p in r.policies.values()) - r.started for r in runs if r.policies and r.started]
        lead = sum(leads) / len(leads) if leads else 0.0  # a run's time before its first policy step
        in_flight = [(r.planned - r.steps_done()) * per_step +
                     (0.0 if r.policies else max(0.0, lead - (now - r.started))) for r in running]
        queued = [r.planned * per_step + lead for r in runs if r.started is None and not r.finished]
        return run_progress.seconds_left(in_flight, queued, self.slots)


def materialize_all(raw_root: str | Path, outputs_root: str | Path, dagster_home: str | Path | None = None, *,
                    instance: dg.DagsterInstance | None = None, mode: str = "multiprocess",
                    parallel_runs: int | None = None, preset: str | None = None, overrides: dict | None = None,
                    log: Callable[[str], None] = print, progress: Progress | None = None,
                    console_log_level: str | None = None, log_file: str | Path | None = None,
                    evaluate: bool = False) -> Summary:
    """Register raw folders, then run every unsynced partition and the fan-in chain.

    `dagster_home` is the persistent instance (the one `make ui` shows); or pass `instance`.
    `mode`:
      "multiprocess" (default) up to `parallel_runs` (default: CPU count) per-demo runs at once,
                     each in a pool process, each step in its own process (multiprocess executor);
      "pool"         the same pool of runs, steps in-process (less start-up cost per step);
      "in_process"   everything in this process, one run after another (tests).
    Callers of the first two need an `if __name__ == "__main__":` guard (forked workers).
    `preset` / `overrides` pick the run's pipeline.config.RunConfig (default: the definitions' preset).
    `progress(status)` gets a PhaseStatus at each phase's start, about once a second while its runs run (what
    each run in flight is doing, a policy's training step, the time left: PhaseWatch) and as runs finish. `console_log_level` sets Dagster's console logger of
    every run (None: Dagster's default, DEBUG; "CRITICAL" keeps the console quiet); the events always go to the
    instance, and to `log_file` (appended, one line per event) when given.
    Raw folders refused by registration are listed in the Summary's `problems` and never stop the others.
    Runs of an earlier, killed call are marked failed and its temp files are removed first.
    `evaluate` also runs `evaluation` (per task) and `report` after training.
    Returns a Summary with per-run outcomes and per-stage wall times; failures do not raise.
    """
    if mode not in ("multiprocess", "pool", "in_process"):
        raise ValueError(f"unknown mode {mode!r}")
    options = dict(mode=mode, parallel_runs=parallel_runs, preset=preset, overrides=overrides, log=log,
                   progress=progress, console_log_level=console_log_level, log_file=log_file, evaluate=evaluate)
    if instance is not None:
        return _materialize(instance, raw_root, outputs_root, **options)
    if dagster_home is None:
        raise ValueError("pass dagster_home or instance")
    Path(dagster_home).mkdir(parents=True, exist_ok=True)
    write_instance_settings(Path(dagster_home) / "dagster.yaml")
    with dg.DagsterInstance.from_config(str(Path(dagster_home).resolve())) as owned:
        return _materialize(owned, raw_root, outputs_root, **options)


def _materialize(instance, raw_root, outputs_root, *, mode, parallel_runs, preset, overrides, log, progress,
                 console_log_level, log_file, evaluate) -> Summary:
    started, started_at = time.perf_counter(), time.time()
    raw_root, outputs_root = Path(raw_root).resolve(), Path(outputs_root).resolve()
    summary = Summary()
    summary.swept_runs = fail_dead_runs(instance, started_at)
    summary.swept_temp_files = sweep_temp_files(outputs_root, started_at)
    if summary.swept_runs or summary.swept_temp_files:
        log(f"after an earlier kill: marked {len(summary.swept_runs)} run(s) failed, removed "
            f"{len(summary.swept_temp_files)} temp file(s)")
    tree = scan_raw(raw_root)
    summary.problems = tree.problem_lines(include_pending=True)
    for line in summary.problems:
        log(f"raw folder refused: {line}")
    changed = register_raw(instance, tree.folders)
    log(f"raw folders new or changed since last registration: {len(changed)}")
    asset_graph = defs.resolve_asset_graph()
    base_config = run_config_for(raw_root, outputs_root, preset, overrides)
    settings = base_config["resources"]["settings"]["config"]
    config_stale = config_staleness(instance, asset_graph, load_config(settings["preset"], settings["overrides"]))
    summary.config_stale = config_staleness_lines(config_stale)
    for line in summary.config_stale:
        log(f"config change stales {line}")
    if console_log_level:
        base_config["loggers"] = {"console": {"config": {"log_level": console_log_level.upper()}}}
    workers = max(1, parallel_runs or CPU_COUNT)
    pool = None
    if mode != "in_process":  # pool workers fork from a server that has imported the definitions once
        context = multiprocessing.get_context("forkserver")
        context.set_forkserver_preload(["assets_defs.definitions"])
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=context)
    log_fh = open(log_file, "a", encoding="utf-8") if log_file else None
    try:
        _run_phases(instance, defs, asset_graph, base_config, mode != "multiprocess", pool, summary, log, tree,
                    progress, log_fh, PHASES + (EVALUATION_PHASES if evaluate else ()), config_stale, workers)
    finally:
        if pool is not None:
            pool.shutdown()
        if log_fh is not None:
            log_fh.close()
    summary.total_seconds = time.perf_counter() - started
    return summary


def write_run_log(instance: dg.DagsterInstance, run_id: str, fh) -> None:
    """Append a run's event stream (what Dagster's console logger would print) to an open text file."""
    for record in instance.all_logs(run_id):
        stamp = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(record.timestamp))
        event = record.dagster_event
        kind = event.event_type_value if event is not None else "LOG"
        step = f" {record.step_key}" if record.step_key else ""
        message = (record.user_message or "").replace("\n", "\n    ")
        fh.write(f"{stamp} {record.job_name} {run_id[:8]}{step} {logging_level_name(record.level)} {kind}: "
                 f"{message}\n")
    fh.flush()


def logging_level_name(level: int) -> str:
    return logging.getLevelName(level)


def _run_phases(instance, defs, asset_graph, base_config, steps_in_process, pool, summary, log, tree, progress,
                log_fh, phases=PHASES, config_stale=None, slots_in_pool: int = CPU_COUNT) -> None:
    folders = {(f.kind.name, f.key): f for f in tree.folders}
    settings = base_config["resources"]["settings"]["config"]
    cfg = load_config(settings["preset"], settings["overrides"])  # the policies' step counts, for progress
    for phase, job_names in phases:
        phase_start = time.perf_counter()
        work = []
        for job_name in job_names:
            job_keys = defs.resolve_job_def(job_name).asset_layer.selected_asset_keys
            kind = KIND_BY_JOB.get(job_name)
            partitions = (instance.get_dynamic_partitions(_JOB_PARTITIONS[job_name]) if _JOB_PARTITIONS.get(job_name)
                          else [None])
            config = {**base_config, **(per_demo_execution(steps_in_process) if kind else {})}
            if partitions == [None]:  # the unpartitioned report
                plan = unsynced_plan(instance, asset_graph, job_keys, partitions, config_stale)
            elif phase == "manifests":
                plan = manifest_plan(instance, asset_graph, partitions)
                store = OutputStore(base_config["resources"]["store"]["config"]["base_path"])
                for task, demos in refused_demo_tasks(instance, tree).items():
                    if task not in plan and manifest_lists_usable(store, task, demos):
                        plan[task] = [MANIFEST_KEY]  # a demo refused since: its task's fan-in drops it
            elif kind is None:  # the rest of the fan-in (and evaluation), per task: Dagster's own staleness
                plan = unsynced_plan(instance, asset_graph, job_keys, partitions, config_stale)
            else:  # only folders that passed registration this time
                plan = unsynced_plan(instance, asset_graph, job_keys,
                                     [p for p in partitions if (kind.name, p) in folders], config_stale)
            # The training phase on a pool: each task's fan-in, then its policies split across the pool's slots.
            parallel = pool is not None and slots_in_pool > 1
            waves = (training_waves(plan, slots_in_pool if parallel else 1, functools.partial(policy_cost, cfg))
                     if phase == "training" else [list(plan.items())])
            for wave_index, wave in enumerate(waves):
                for partition, assets in wave:
                    folder = folders.get((kind.name, partition)) if kind else None
                    work.append((job_name, partition, assets, config, _run_tags(job_name, partition, folder, assets),
                                 make_new_run_id(), wave_index))
        if not work:
            summary.phase_seconds[phase] = 0.0
            continue
        log(f"phase {phase}: {len(work)} run(s)")
        outcomes = []
        here = pool is None or len(work) == 1
        slots = 1 if here else slots_in_pool
        watch = PhaseWatch(instance, phase, {w[5]: (w[1] or w[0], planned_steps(cfg, w[2])) for w in work}, slots,
                           progress, PROGRESS_INTERVAL_S) if progress is not None else contextlib.nullcontext()

        def finished(outcome: RunOutcome) -> None:
            outcomes.append(outcome)
            if log_fh is not None:
                write_run_log(instance, outcome.run_id, log_fh)
            if progress is not None:
                watch.run_finished(outcome.run_id)

        # Single runs go here; several (per-demo runs, or one training / evaluation run per task) share the pool.
        with watch:
            failed: set[tuple[str, str | None]] = set()  # (job, partition) of a failed run: its later waves skip
            for wave_index in sorted({w[6] for w in work}):
                wave = [w[:6] for w in work if w[6] == wave_index]
                for job, partition, _, _, _, run_id in [w for w in wave if (w[0], w[1]) in failed]:
                    log(f"  skipped: {job}[{partition}] (an earlier run of this task failed)")
                    if progress is not None:
                        watch.run_finished(run_id)
                wave = [w for w in wave if (w[0], w[1]) not in failed]
                done = []
                if here:
                    for w in wave:
                        done.append(_execute(instance, *w))
                        finished(done[-1])
                else:
                    ref = instance.get_ref()
                    futures = [pool.submit(_execute_in_worker, ref, job, partition,
                                           [a.to_user_string() for a in assets], config, tags, run_id)
                               for job, partition, assets, config, tags, run_id in wave]
                    for future in as_completed(futures):
                        done.append(future.result())
                        finished(done[-1])
                failed |= {(o.job, o.partition) for o in done if not o.success}
        summary.runs.extend(outcomes)
        summary.phase_seconds[phase] = time.perf_counter() - phase_start
        for o in outcomes:
            if not o.success:
                log(f"  failed: {o.job}[{o.partition}]: {' | '.join(o.errors)[:300]}")
