"""`task_demos:every_demo_passes`: one non-partitioned check over every task that fails while any demo of a task fails
a per-demo check, naming the demos and reasons (pipeline.task_checks). The per-demo checks are partitioned, and the
catalog's row of a partitioned asset does not show a failure inside one partition; this check's row does. It runs
with every `task_demos` run (the main job's manifests phase, `training_job`, the retrain schedule)."""

import dagster as dg

from assets_defs.partitions import human_demos, robot_demos
from assets_defs.resources import Store
from assets_defs.stages.common import data_errors_as_failures
from pipeline.task_checks import task_checks


@dg.asset_check(asset="task_demos", name="every_demo_passes", blocking=False,
                description="Fails while any demo of any task fails a per-demo check (keypoint_coverage, "
                            "trajectory_jumps, object_visibility), naming each task's failing demos and the reasons.")
def every_demo_passes(context: dg.AssetCheckExecutionContext, store: Store) -> dg.AssetCheckResult:
    with data_errors_as_failures():
        result = task_checks(store.get(), {"human": context.instance.get_dynamic_partitions(human_demos.name),
                                           "robot": context.instance.get_dynamic_partitions(robot_demos.name)})
    failing = {task: sorted({f.demo for f in fs}) for task, fs in result.failures.items() if fs}
    return dg.AssetCheckResult(
        passed=result.passed, description=result.description(),
        severity=dg.AssetCheckSeverity.ERROR if result.blocking else dg.AssetCheckSeverity.WARN,
        metadata={"failing_demos": dg.MetadataValue.json(failing),
                  "failures": dg.MetadataValue.json(result.as_json()),
                  "demos_checked": sum(result.demos.values())})
