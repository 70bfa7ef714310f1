"""Materialize the whole graph into a persistent instance: the main job's entry point.

    from assets_defs.run import materialize_all
    summary = materialize_all("data/raw", "data/outputs", "data/dagster_home")

Like "Materialize unsynced" in the UI, only partitions that are missing or stale (changed raw
content hash, new code version, or an updated input) are run, plus everything downstream of
them; so a second call with unchanged inputs runs nothing.
"""

from __future__ import annotations

import time
from collections import defaultdict
import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable

import dagster as dg
from dagster._core.asset_graph_view.asset_graph_view import AssetGraphView, TemporalContext
from dagster._core.definitions.data_version import CachingStaleStatusResolver, StaleStatus
from dagster._core.events import DagsterEventType
from dagster._time import get_current_datetime

from assets_defs.executors import CPU_COUNT, per_demo_execution
from assets_defs.resources import run_config_for
from assets_defs.raw import register_raw, scan_raw


def _job(name: str) -> dg.JobDefinition:
    from assets_defs.definitions import defs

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
_JOB_KIND = {"calibration_job": "calibration", "human_demo_job": "human", "robot_demo_job": "robot"}
_JOB_PARTITIONS = {"calibration_job": "calibration_sessions", "human_demo_job": "human_demos",
                   "robot_demo_job": "robot_demos", "training_job": "tasks"}
# Calibration first (human demos need the rig), then every demo, then the fan-in training chain.
PHASES = (("calibration", ("calibration_job",)), ("demos", ("robot_demo_job", "human_demo_job")),
          ("training", ("training_job",)))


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
        return "\n".join(lines)


def stale_resolver(instance: dg.DagsterInstance, asset_graph) -> CachingStaleStatusResolver:
    view = AssetGraphView(temporal_context=TemporalContext(effective_dt=get_current_datetime(), last_event_id=None),
                          instance=instance, asset_graph=asset_graph)
    return CachingStaleStatusResolver(instance=instance, asset_graph=asset_graph, loading_context=view)


def unsynced_plan(instance: dg.DagsterInstance, asset_graph, job_keys: Iterable[dg.AssetKey],
                  partitions: Iterable[str | None]) -> dict[str | None, list[dg.AssetKey]]:
    """Partition -> assets of the job to run there: missing or stale ones and their downstream in the job."""
    resolver = stale_resolver(instance, asset_graph)
    job_keys = set(job_keys)
    plan = {}
    for partition in partitions:
        todo = [k for k in job_keys if resolver.get_status(k, partition) != StaleStatus.FRESH]
        selected = set()
        while todo:
            key = todo.pop()
            if key in selected:
                continue
            selected.add(key)
            todo.extend(c for c in asset_graph.get(key).child_keys if c in job_keys)
        if selected:
            plan[partition] = sorted(selected, key=lambda k: k.to_user_string())
    return plan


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


def _execute(instance: dg.DagsterInstance, job: str, partition: str | None, assets: list[dg.AssetKey],
             run_config: dict) -> RunOutcome:
    tags = {"xdiff/entry": "materialize_all"}
    if partition is not None:
        tags["dagster/partition"] = partition
    with dg.execute_job(dg.reconstructable(_BUILDERS[job]), instance=instance, run_config=run_config,
                        tags=tags, asset_selection=assets, raise_on_error=False) as result:
        return _outcome(instance, job, partition, assets, result)


def _execute_in_worker(instance_ref, job: str, partition: str | None, assets: list[str],
                       run_config: dict) -> RunOutcome:
    """One run in a pool process. Runs are never started from several threads of one process:
    Dagster reconfigures `logging` per run, which deadlocks against another run's log calls."""
    with dg.DagsterInstance.from_ref(instance_ref) as instance:
        return _execute(instance, job, partition, [dg.AssetKey.from_user_string(a) for a in assets], run_config)


def materialize_all(raw_root: str | Path, outputs_root: str | Path, dagster_home: str | Path | None = None, *,
                    instance: dg.DagsterInstance | None = None, mode: str = "multiprocess",
                    parallel_runs: int | None = None, preset: str | None = None, overrides: dict | None = None,
                    log: Callable[[str], None] = print) -> Summary:
    """Register raw folders, then run every unsynced partition and the fan-in chain.

    `dagster_home` is the persistent instance (the one `make ui` shows); or pass `instance`.
    `mode`:
      "multiprocess" (default) up to `parallel_runs` (default: CPU count) per-demo runs at once,
                     each in a pool process, each step in its own process (multiprocess executor);
      "pool"         the same pool of runs, steps in-process (less start-up cost per step);
      "in_process"   everything in this process, one run after another (tests).
    Callers of the first two need an `if __name__ == "__main__":` guard (forked workers).
    `preset` / `overrides` pick the run's pipeline.config.RunConfig (default: the definitions' preset).
    Returns a Summary with per-run outcomes and per-stage wall times; failures do not raise.
    """
    if mode not in ("multiprocess", "pool", "in_process"):
        raise ValueError(f"unknown mode {mode!r}")
    if instance is not None:
        return _materialize(instance, raw_root, outputs_root, mode, parallel_runs, preset, overrides, log)
    if dagster_home is None:
        raise ValueError("pass dagster_home or instance")
    Path(dagster_home).mkdir(parents=True, exist_ok=True)
    config_file = Path(dagster_home) / "dagster.yaml"
    if not config_file.exists():  # the embedded SQLite instance `make ui` shows; deploy.md for more
        config_file.write_text("# Embedded SQLite storage in this folder (see docs/deploy.md to scale out).\n"
                               "telemetry:\n  enabled: false\n")
    with dg.DagsterInstance.from_config(str(Path(dagster_home).resolve())) as owned:
        return _materialize(owned, raw_root, outputs_root, mode, parallel_runs, preset, overrides, log)


def _materialize(instance, raw_root, outputs_root, mode, parallel_runs, preset, overrides, log) -> Summary:
    from assets_defs.definitions import defs

    started = time.perf_counter()
    raw_root, outputs_root = Path(raw_root).resolve(), Path(outputs_root).resolve()
    summary = Summary()
    changed = register_raw(instance, scan_raw(raw_root), raw_root)
    log(f"raw folders new or changed since last registration: {len(changed)}")
    asset_graph = defs.resolve_asset_graph()
    base_config = run_config_for(raw_root, outputs_root, preset, overrides)
    workers = max(1, parallel_runs or CPU_COUNT)
    pool = None
    if mode != "in_process":  # pool workers fork from a server that has imported the definitions once
        context = multiprocessing.get_context("forkserver")
        context.set_forkserver_preload(["assets_defs.definitions"])
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=context)
    try:
        _run_phases(instance, defs, asset_graph, base_config, mode != "multiprocess", pool, summary, log)
    finally:
        if pool is not None:
            pool.shutdown()
    summary.total_seconds = time.perf_counter() - started
    return summary


def _run_phases(instance, defs, asset_graph, base_config, steps_in_process, pool, summary, log) -> None:
    for phase, job_names in PHASES:
        phase_start = time.perf_counter()
        work = []
        for job_name in job_names:
            job_keys = defs.resolve_job_def(job_name).asset_layer.selected_asset_keys
            kind = _JOB_KIND.get(job_name)
            partitions = (instance.get_dynamic_partitions(_JOB_PARTITIONS[job_name]) if _JOB_PARTITIONS[job_name]
                          else [None])
            config = {**base_config, **(per_demo_execution(steps_in_process) if kind else {})}
            for partition, assets in unsynced_plan(instance, asset_graph, job_keys, partitions).items():
                work.append((job_name, partition, assets, config))
        if not work:
            summary.phase_seconds[phase] = 0.0
            continue
        log(f"phase {phase}: {len(work)} run(s)")
        # Training (in-process executor) and single runs go here; a pool only pays off for several.
        if pool is None or not _JOB_KIND.get(work[0][0]) or len(work) == 1:
            outcomes = [_execute(instance, *w) for w in work]
        else:
            ref = instance.get_ref()
            futures = [pool.submit(_execute_in_worker, ref, job, partition, [a.to_user_string() for a in assets],
                                   config) for job, partition, assets, config in work]
            outcomes = [f.result() for f in futures]
        summary.runs.extend(outcomes)
        summary.phase_seconds[phase] = time.perf_counter() - phase_start
        for o in outcomes:
            if not o.success:
                log(f"  failed: {o.job}[{o.partition}]: {' | '.join(o.errors)[:300]}")
