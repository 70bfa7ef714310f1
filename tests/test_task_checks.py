"""task_demos:every_demo_passes: a non-partitioned check that fails while any demo of a task fails a per-demo check,
naming the demos and reasons, and passes once they all pass (pipeline.task_checks + assets_defs.stages.task_checks)."""

from __future__ import annotations

import dagster as dg
import pytest

from assets_defs.resources import resources
from assets_defs.stages.task_checks import every_demo_passes
from assets_defs.stages.training import task_demos
from pipeline.errors import DataError
from pipeline.io.store import OutputStore
from pipeline.quality import ERROR, WARN, Check, verdict_row
from pipeline.task_checks import task_checks

COVERAGE = "camera cam1 sees the hand in 33% of frames (limit 50%)"


def _verdict(store, demo, embodiment, task, *failed: tuple[str, str, str]):
    """A verdict row whose checks are the failed (severity, check name, reason) given, or one passing check."""
    stages = {"keypoint_coverage": "keypoints_2d", "trajectory_jumps": "human_trajectory"}
    checks = [Check(name, stages[name], False, reason, severity=severity) for severity, name, reason in failed] or \
        [Check("trajectory_jumps", "human_trajectory", True, "no jumps")]
    store.write_table(f"{embodiment}_verdict", demo, verdict_row(demo, embodiment, task, "h", checks))


def _world(tmp_path):
    store = OutputStore(tmp_path)
    _verdict(store, "pp-h-0", "human", "push_plate", (ERROR, "keypoint_coverage", COVERAGE))
    _verdict(store, "pp-h-1", "human", "push_plate")
    _verdict(store, "pp-r-0", "robot", "push_plate")
    _verdict(store, "po-h-0", "human", "pan_on_plate")
    return store


def test_task_checks_name_each_failing_demo_and_reason_per_task(tmp_path):
    store = _world(tmp_path)
    result = task_checks(store, {"human": ["pp-h-0", "pp-h-1", "po-h-0"], "robot": ["pp-r-0"]})
    assert not result.passed and result.blocking
    assert result.demos == {"push_plate": 3, "pan_on_plate": 1}
    text = result.description()
    assert text.startswith(f"push_plate: 1 of 3 demo(s) fail a per-demo check; kept out of training: pp-h-0 "
                           f"(keypoints_2d:keypoint_coverage: {COVERAGE})")
    assert "every demo passes its checks in pan_on_plate (1)" in text
    # Only a warning: still a failure, not a blocking one.
    _verdict(store, "pp-h-0", "human", "push_plate", (WARN, "trajectory_jumps", "12% of frames jump"))
    _verdict(store, "pp-h-1", "human", "push_plate", (WARN, "trajectory_jumps", "12% of frames jump"))
    warned = task_checks(store, {"human": ["pp-h-0", "pp-h-1"]})
    assert not warned.passed and not warned.blocking
    assert warned.description() == ("push_plate: 2 of 2 demo(s) fail a per-demo check; warnings: human_trajectory:"
                                    "trajectory_jumps: 12% of frames jump (pp-h-0, pp-h-1).")
    _verdict(store, "pp-h-1", "human", "push_plate")
    _verdict(store, "pp-h-0", "human", "push_plate")
    assert task_checks(store, {"human": ["pp-h-0", "pp-h-1", "po-h-0"], "robot": ["pp-r-0"]}).passed


def test_a_verdict_row_with_bad_checks_json_is_a_data_error_naming_the_demo(tmp_path):
    store = OutputStore(tmp_path)
    row = verdict_row("x-0", "human", "push_plate", "h", [])
    row["checks"] = "{not json"
    store.write_table("human_verdict", "x-0", row)
    with pytest.raises(DataError) as err:
        task_checks(store, {"human": ["x-0"]})
    assert err.value.demo == "x-0" and err.value.field == "checks" and "human_verdict" in err.value.path


def test_the_check_runs_with_a_task_demos_partition_and_fails_then_passes(tmp_path):
    store = _world(tmp_path)
    with dg.instance_for_test() as instance:
        instance.add_dynamic_partitions("human_demos", ["pp-h-0", "pp-h-1", "po-h-0"])
        instance.add_dynamic_partitions("robot_demos", ["pp-r-0"])
        instance.add_dynamic_partitions("tasks", ["push_plate", "pan_on_plate"])

        def run(task):
            result = dg.materialize([task_demos, every_demo_passes], instance=instance, partition_key=task,
                                    resources=resources(str(tmp_path / "raw"), str(tmp_path)))
            assert result.success
            (evaluation,) = result.get_asset_check_evaluations()
            return evaluation

        first = run("pan_on_plate")  # any task's run judges every task
        assert not first.passed and first.severity == dg.AssetCheckSeverity.ERROR
        assert "pp-h-0 (keypoints_2d:keypoint_coverage" in first.description
        assert first.metadata["failing_demos"].value == {"push_plate": ["pp-h-0"]}
        _verdict(store, "pp-h-0", "human", "push_plate")
        assert run("push_plate").passed
        record = instance.event_log_storage.get_latest_asset_check_execution_by_key(
            [dg.AssetCheckKey(dg.AssetKey("task_demos"), "every_demo_passes")])
        assert record  # the latest result is stored for the (non-partitioned) check


def test_the_same_check_sits_on_report_whose_catalog_row_shows_a_failed_check():
    from assets_defs.definitions import defs

    keys = {k for job in ("training_job", "report_job")
            for k in defs.resolve_job_def(job).asset_layer.asset_graph.asset_check_keys if k.name == "every_demo_passes"}
    assert keys == {dg.AssetCheckKey(dg.AssetKey("task_demos"), "every_demo_passes"),
                    dg.AssetCheckKey(dg.AssetKey("report"), "every_demo_passes")}
