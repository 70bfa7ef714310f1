"""Executors sized to the machine: multiprocess for per-demo runs, in-process for training."""

from __future__ import annotations

import contextlib
import functools
import importlib
import os

import dagster as dg
from dagster._core.errors import raise_execution_interrupts
from dagster._core.execution.retries import RetryMode
from dagster._utils import iterate_with_context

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


# --- Dask distributed: the per-demo jobs with one Dask task per step -----------------------------------------
# The run config names the cluster: {"execution": {"config": {"cluster": {"existing": {"address": ...}}}}}
# for a running scheduler, {"local": {...}} for a LocalCluster, or {"slurm": {...}} (dask-jobqueue) for a SLURM
# cluster (deploy/dask-slurm.yaml, docs/deploy.md).
#
# Why not dagster_dask.dask_executor itself: it passes the DagsterRun (a NamedTuple) to client.submit, and
# dask >= 2025's `dask._task_spec.parse_input` walks every tuple argument looking for futures; the run's
# `partitions_subset` (a KeyRangesPartitionsSubset) is a dagster @record, which raises on iteration
# ("Iteration is not allowed on `@record` KeyRangesPartitionsSubset"). This executor keeps dagster-dask's
# config and worker function (`query_on_dask_worker`), hands Dask the step's arguments inside one opaque
# object, and submits a step only when its upstream steps are done (see StepDaskExecutor._execute_on).

_CLUSTER_CLASSES = {  # cluster type -> (module, class); each takes the section's keys as keyword arguments
    "local": ("distributed", "LocalCluster"), "ssh": ("distributed", "SSHCluster"),
    "slurm": ("dask_jobqueue", "SLURMCluster"), "pbs": ("dask_jobqueue", "PBSCluster"),
    "sge": ("dask_jobqueue", "SGECluster"), "lsf": ("dask_jobqueue", "LSFCluster"),
    "moab": ("dask_jobqueue", "MoabCluster"), "oar": ("dask_jobqueue", "OARCluster"),
    "yarn": ("dask_yarn", "YarnCluster"), "kube": ("dask_kubernetes", "KubeCluster"),
}
_JOB_NAMED_CLUSTERS = {"slurm", "pbs", "sge", "lsf", "moab", "oar", "yarn", "kube"}


class _Opaque:
    """Carries Python objects through client.submit without Dask looking inside (not a tuple/list/dict)."""

    def __init__(self, value) -> None:
        self.value = value

    def __sizeof__(self) -> int:  # dask.sizeof would otherwise iterate the events and warn
        return 1024


def _step_on_worker(step: _Opaque) -> _Opaque:
    """Runs in a Dask worker: one step of the run, its events returned to the run's process."""
    from dagster_dask.executor import query_on_dask_worker  # dagster_dask: the optional `dask` extra

    return _Opaque(list(query_on_dask_worker(None, *step.value)))


def _dask_cluster(cluster_type: str, config: dict, job_name: str):
    """A Client target: the scheduler address for "existing", else a cluster object built from the config."""
    if cluster_type == "existing":
        return config["address"]
    module, cls = _CLUSTER_CLASSES[cluster_type]
    kwargs = {"name": job_name, **config} if cluster_type in _JOB_NAMED_CLUSTERS else dict(config)
    return getattr(importlib.import_module(module), cls)(**kwargs)


class StepDaskExecutor(dg.Executor):
    def __init__(self, cluster_type: str, cluster_config: dict) -> None:
        self.cluster_type, self.cluster_config = cluster_type, dict(cluster_config or {})

    @property
    def retries(self):
        return RetryMode.DISABLED  # Dask itself reruns a step whose worker died (scheduler allowed-failures)

    def execute(self, plan_context, execution_plan):
        import distributed  # distributed: the optional `dask` extra (slow to import)

        if not plan_context.instance.is_persistent:
            raise dg.DagsterInvariantViolationError("Dask steps need a persistent Dagster instance")
        job_name = plan_context.job_name
        target = _dask_cluster(self.cluster_type, self.cluster_config, job_name)
        with contextlib.ExitStack() as owned:
            if not isinstance(target, str):
                owned.enter_context(target)  # a cluster this run started (local, SLURM jobs...) ends with it
            yield from self._execute_on(distributed.Client(target), plan_context, execution_plan)

    def _execute_on(self, client, plan_context, execution_plan):
        """Submit each step once its upstream steps have succeeded, and release every finished task at once.

        Dask task dependencies are not used: a dependency's result stays in its worker's memory, and when that
        worker dies Dask recomputes it, i.e. reruns finished Dagster steps. Here a dead worker costs only the
        step it was running (Dask resubmits it; scheduler `allowed-failures`)."""
        import distributed  # distributed and dagster_dask: the optional `dask` extra
        from dagster_dask.executor import get_dask_resource_requirements

        job_name, instance_ref = plan_context.job_name, plan_context.instance.get_ref()
        steps = {step.key: step for level in execution_plan.get_steps_to_execute_by_level() for step in level}
        upstream = {key: {dep for step_input in step.step_inputs for dep in step_input.dependency_keys} & set(steps)
                    for key, step in steps.items()}
        succeeded: set[str] = set()
        submitted: dict[distributed.Future, str] = {}
        with client:
            running = distributed.as_completed(with_results=True)

            def submit_ready() -> None:
                for key, step in steps.items():
                    if key not in submitted.values() and key not in succeeded and upstream[key] <= succeeded:
                        payload = _Opaque((plan_context.reconstructable_job, plan_context.dagster_run,
                                           plan_context.run_config, [key], instance_ref,
                                           execution_plan.known_state))
                        future = client.submit(_step_on_worker, payload, key=f"{job_name}.{key}.{plan_context.run_id}",
                                               resources=get_dask_resource_requirements(step.tags))
                        submitted[future] = key
                        running.add(future)

            submit_ready()
            for future, events in iterate_with_context(raise_execution_interrupts, running):
                key = submitted[future]
                future.release()
                yield from events.value
                if any(e.step_key == key and e.is_step_success for e in events.value):
                    succeeded.add(key)
                    submit_ready()  # a failed step's downstream steps are never submitted


@functools.cache
def step_dask_executor() -> dg.ExecutorDefinition:
    """The executor definition, built on first use (dagster_dask imports distributed, which is slow to import)."""
    from dagster_dask import dask_executor  # dagster_dask: the optional `dask` extra

    @dg.executor(name="dask", config_schema=dask_executor.config_schema,
                 requirements=dg.multiple_process_executor_requirements())
    def dask_steps(init_context) -> StepDaskExecutor:
        ((cluster_type, cluster_config),) = init_context.executor_config["cluster"].items()
        return StepDaskExecutor(cluster_type, cluster_config)

    return dask_steps


_DASK_GROUPS = {"calibration_job": "calibration", "human_demo_job": "human", "robot_demo_job": "robot"}


def dask_execution(scheduler_address: str) -> dict:
    return {"execution": {"config": {"cluster": {"existing": {"address": scheduler_address}}}}}


def dask_asset_job(name: str) -> dg.UnresolvedAssetJobDefinition:
    """`<name>_dask`: the per-demo job `name` with one Dask task per step. To offer these jobs in the UI and to
    the daemon, add `[dask_asset_job(n) for n in DASK_JOBS]` to the Definitions' jobs."""
    return dg.define_asset_job(f"{name}_dask", selection=dg.AssetSelection.groups(_DASK_GROUPS[name]),
                               executor_def=step_dask_executor(), tags={"xdiff/kind": "per_demo"})


DASK_JOBS = tuple(_DASK_GROUPS)
