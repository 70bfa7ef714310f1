"""`every_demo_passes`: one non-partitioned check that fails while any demo of any task fails a per-demo check,
naming each task's failing demos and the reasons (pipeline.task_checks).

The per-demo checks are partitioned, and the catalog's row of a partitioned asset shows only partition counts
("All ✓" beside a red keypoint_coverage of one demo). The catalog shows a failed ERROR check on the row of a
non-partitioned asset, so the same check sits on `report` (the main job's last step, the asset a newcomer opens
first: its catalog row turns red) and on `task_demos` (rerun with every manifest run: the main job's manifests
phase, `training_job`, the retrain schedule; its lineage node and page turn red)."""

import dagster as dg

from assets_defs.partitions import human_demos, robot_demos
from assets_defs.resources import Store
from assets_defs.stages.common import data_errors_as_failures
from pipeline.task_checks import task_checks

CHECK_NAME = "every_demo_passes"
DESCRIPTION = ("Fails while any demo of any task fails a per-demo check (keypoint_coverage, trajectory_jumps, "
               "object_visibility, trainable), naming each task's failing demos and the reasons; an error when some "
               "failure keeps a demo out of training, else a warning.")


def _evaluate(context, store: Store) -> dg.AssetCheckResult:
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


@dg.asset_check(asset="task_demos", name=CHECK_NAME, blocking=False, description=DESCRIPTION)
def every_demo_passes(context: dg.AssetCheckExecutionContext, store: Store) -> dg.AssetCheckResult:
    return _evaluate(context, store)


@dg.asset_check(asset="report", name=CHECK_NAME, blocking=False, description=DESCRIPTION)
def report_every_demo_passes(context: dg.AssetCheckExecutionContext, store: Store) -> dg.AssetCheckResult:
    return _evaluate(context, store)


TASK_CHECKS = [every_demo_passes, report_every_demo_passes]
