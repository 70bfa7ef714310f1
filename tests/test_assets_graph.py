"""The Definitions, the raw-data sensor and the retraining schedule."""

import json
import os
import time

import dagster as dg
import pytest

from assets_defs import automation
from assets_defs.definitions import ASSETS, defs
from assets_defs.raw import DATA_VERSION_TAG
from assets_defs.resources import RawData
from pipeline.learning.methods import METHOD_TABLE

PER_DEMO = {"camera_rig": "calibration_sessions", "keypoints_2d": "human_demos", "keypoints_3d": "human_demos",
            "human_trajectory": "human_demos", "feasibility_replay": "human_demos",
            "human_verdict": "human_demos", "robot_trajectory": "robot_demos", "object_state": "human_demos",
            "robot_object_state": "robot_demos", "robot_verdict": "robot_demos"}
# Every asset the method table implies, with no filtering.
FAN_IN = ["task_demos", "training_chunks", "kstar_classifier", "kstar_annotations", "keypoint_chunks",
          *(spec.asset for spec in METHOD_TABLE.values()), "evaluation"]


def test_definitions_load_with_partitions_code_versions_and_checks():
    asset_graph = defs.resolve_asset_graph()
    keys = {k.to_user_string() for k in asset_graph.get_all_asset_keys()}
    assert set(PER_DEMO) | set(FAN_IN) | {"raw_calibration", "raw_human_demo", "raw_robot_demo", "report"} <= keys
    for name in [*PER_DEMO, *FAN_IN]:
        node = asset_graph.get(dg.AssetKey(name))
        assert node.code_version, name
        partitions = node.partitions_def
        assert isinstance(partitions, dg.DynamicPartitionsDefinition), name
        assert partitions.name == PER_DEMO.get(name, "tasks"), name  # fan-in: one partition per task
    checks = {(c.asset_key.to_user_string(), c.name): c for a in ASSETS for c in a.check_specs}
    # A bad rig or classifier stops its task; a per-demo check is data (the demo's verdict row), never a red run.
    for asset, check in [("camera_rig", "calibration_error"), ("kstar_classifier", "classifier_heldout_accuracy"),
                         ("kstar_annotations", "kstar_distribution")]:
        assert checks[(asset, check)].blocking, (asset, check)
    for asset, check in [("keypoints_2d", "keypoint_coverage"), ("human_trajectory", "trajectory_jumps"),
                         ("robot_trajectory", "trajectory_jumps"), ("training_chunks", "feasibility_rate"),
                         ("object_state", "object_visibility"), ("robot_object_state", "object_visibility")]:
        assert not checks[(asset, check)].blocking, (asset, check)
    # The lineage graph's zoomed-out nodes cut names over 18 characters in the middle ("retarg…_trajectory").
    assert max(keys, key=len) and all(len(k) <= 18 for k in keys), sorted(k for k in keys if len(k) > 18)
    for job in ("calibration_job", "human_demo_job", "robot_demo_job", "training_job", "evaluation_job", "report_job"):
        defs.resolve_job_def(job)
    assert defs.resolve_sensor_def("raw_data_sensor")
    assert defs.resolve_schedule_def("retrain_schedule").cron_schedule == automation.RETRAIN_CRON


def test_code_versions_follow_the_config_hash():
    from pipeline.config import load_config, stage_version

    main, paper = load_config("main_job"), load_config("paper")
    # Per-demo stages read the same sub-configs in both presets; the policies' budgets differ.
    assert stage_version("human_trajectory", main) == stage_version("human_trajectory", paper)
    assert stage_version("policy", main, "naive") != stage_version("policy", paper, "naive")
    # The image budget is the image-state method's alone: the other policies' versions do not move with it.
    longer = load_config("paper", {"image_policy.num_steps": 24000})
    assert stage_version("policy", longer, "naive") == stage_version("policy", paper, "naive")
    assert stage_version("policy", longer, "motiontracks") != stage_version("policy", paper, "motiontracks")
    changed = load_config("main_job", {"retarget.close_below_m": 0.06})
    assert stage_version("human_trajectory", changed) != stage_version("human_trajectory", main)
    assert stage_version("keypoints_3d", changed) == stage_version("keypoints_3d", main)
    node = defs.resolve_asset_graph().get(dg.AssetKey("human_trajectory"))
    assert node.code_version == stage_version("human_trajectory", main)  # the definitions' preset
    with pytest.raises(ValueError, match="no field"):
        load_config("main_job", {"policy.no_such_field": 1})


def test_lineage_human_chain_and_fan_in():
    asset_graph = defs.resolve_asset_graph()
    parents = lambda name: {k.to_user_string() for k in asset_graph.get(dg.AssetKey(name)).parent_keys}  # noqa
    assert parents("keypoints_2d") == {"raw_human_demo", "camera_rig"}
    assert parents("keypoints_3d") == {"keypoints_2d", "camera_rig"}
    assert parents("human_trajectory") == {"keypoints_3d"}
    assert parents("feasibility_replay") == {"human_trajectory"}
    assert parents("robot_trajectory") == {"raw_robot_demo"}
    assert parents("object_state") == {"raw_human_demo", "camera_rig", "human_trajectory"}
    assert parents("robot_object_state") == {"raw_robot_demo", "camera_rig", "robot_trajectory"}
    assert parents("human_verdict") == {"keypoints_2d", "human_trajectory", "feasibility_replay", "object_state"}
    assert parents("task_demos") == {"human_verdict", "robot_verdict", "human_trajectory",
                                     "feasibility_replay", "robot_trajectory", "object_state", "robot_object_state"}
    assert parents("training_chunks") == parents("keypoint_chunks") == {"task_demos"}
    assert parents("policy_xdiffusion") == {"training_chunks", "kstar_annotations"}
    assert parents("policy_pointpolicy") == {"keypoint_chunks"}
    assert parents("policy_tracks") == {"training_chunks"}


def test_pipeline_library_imports_no_dagster():
    import subprocess
    import sys

    code = ("import sys, pipeline.process, pipeline.learning.dataset, pipeline.eval.bench, pipeline.cli; "
            "sys.exit(any(m == 'dagster' or m.startswith('dagster.') for m in sys.modules))")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


SESSION = {"format_version": 1, "session": "calib_000",
           "cameras": {"cam0": {"width": 320, "height": 240}, "cam1": {"width": 320, "height": 240}},
           "board": {"type": "checkerboard", "inner_corners": [8, 5], "square_size_m": 0.03, "origin_square": "black"},
           "anchor": {"image": "anchor.png", "T_base_from_board": [[1.0, 0.0, 0.0, 0.4], [0.0, -1.0, 0.0, 0.05],
                                                                   [0.0, 0.0, -1.0, 0.001], [0.0, 0.0, 0.0, 1.0]]}}


def _raw_tree(root):
    """Minimal folders the sensor can see (it hashes; it does not parse beyond the demos' meta.json)."""
    for kind, name, main_file in [("calibration", "calib_000", "session.json"), ("robot", "r-0", "meta.json"),
                                  ("robot", "r-1", "meta.json"), ("human", "h-0", "meta.json")]:
        folder = root / kind / name
        folder.mkdir(parents=True)
        content = {"format_version": 1, "demo_id": name, "embodiment": kind, "task": "push_plate",
                   "calibration": "calib_000", "cameras": ["cam0", "cam1"], "fps": 10.0, "num_frames": 5}
        if kind == "calibration":
            content = SESSION
        (folder / main_file).write_text(json.dumps(content))
        # The files registration checks a demo for (it does not parse them): a keypoint file per camera (human),
        # the episode (robot).
        for cam in ("cam0", "cam1"):
            (folder / cam).mkdir()
            (folder / cam / ("keypoints.jsonl" if kind == "human" else "data.bin")).write_bytes(name.encode())
        if kind == "robot":
            (folder / "episode.parquet").write_bytes(name.encode())


def _tick(instance, root, cursor):
    result = automation.evaluate_raw_sensor(instance, root, cursor, [k.job_name for k in __import__('assets_defs.raw', fromlist=['RAW_KINDS']).RAW_KINDS], settle_seconds=0)
    for request in result.dynamic_partitions_requests:  # what the daemon does with them
        instance.add_dynamic_partitions(request.partitions_def_name, list(request.partition_keys))
    for event in result.asset_events:
        instance.report_runless_asset_event(event)
    return result


def test_sensor_is_idempotent_and_reacts_to_changes(tmp_path):
    _raw_tree(tmp_path)
    with dg.instance_for_test() as instance:
        first = _tick(instance, tmp_path, None)
        keys = {(r.job_name, r.partition_key) for r in first.run_requests}
        # The demos wait until their session's camera_rig exists (keypoints and object state need it).
        assert keys == {("calibration_job", "calib_000")}
        assert set(instance.get_dynamic_partitions("robot_demos")) == {"r-0", "r-1"}
        assert set(instance.get_dynamic_partitions("human_demos")) == {"h-0"}
        assert instance.get_dynamic_partitions("tasks") == ["push_plate"]

        second = _tick(instance, tmp_path, first.cursor)
        assert second.run_requests == [] and second.asset_events == []
        assert second.dynamic_partitions_requests == []

        # Without the cursor (e.g. reset), the same content gives the same run keys: the daemon dedupes them.
        again = _tick(instance, tmp_path, None)
        assert {r.run_key for r in again.run_requests} == {r.run_key for r in first.run_requests}

        instance.report_runless_asset_event(dg.AssetMaterialization("camera_rig", partition="calib_000"))
        ready = _tick(instance, tmp_path, second.cursor)
        assert sorted((r.job_name, r.partition_key) for r in ready.run_requests) == [
            ("human_demo_job", "h-0"), ("robot_demo_job", "r-0"), ("robot_demo_job", "r-1")]
        record = instance.get_latest_data_version_record(dg.AssetKey("raw_robot_demo"), True, "r-0")
        run_key = next(r.run_key for r in ready.run_requests if r.partition_key == "r-0")
        assert run_key == f"robot:r-0:{record.event_log_entry.tags[DATA_VERSION_TAG]}"

        (tmp_path / "robot" / "r-1" / "cam0" / "data.bin").write_bytes(b"new take")
        third = _tick(instance, tmp_path, ready.cursor)
        assert sorted((r.job_name, r.partition_key) for r in third.run_requests) == [("robot_demo_job", "r-1")]
        old_r1 = next(r.run_key for r in ready.run_requests if r.partition_key == "r-1")
        new_r1 = next(r.run_key for r in third.run_requests if r.partition_key == "r-1")
        assert new_r1 != old_r1 and new_r1.startswith("robot:r-1:")
        assert _tick(instance, tmp_path, third.cursor).run_requests == []


def test_sensor_definition_waits_for_folders_to_settle(tmp_path):
    _raw_tree(tmp_path)
    sensor = defs.resolve_sensor_def("raw_data_sensor")
    with dg.instance_for_test() as instance:
        context = dg.build_sensor_context(instance=instance, resources={"raw": RawData(root=str(tmp_path))})
        fresh = sensor(context)
        assert fresh.run_requests == []  # just written: maybe still being copied
        old = time.time() - 60
        for path in tmp_path.rglob("*"):
            os.utime(path, (old, old))
        context = dg.build_sensor_context(instance=instance, resources={"raw": RawData(root=str(tmp_path))})
        settled = sensor(context)
        assert len(settled.run_requests) == 1  # the calibration; the demos wait for its rig
        assert all(r.run_config["execution"]["config"]["multiprocess"]["max_concurrent"] >= 1
                   for r in settled.run_requests)


def test_retrain_schedule_retrains_only_tasks_whose_own_demos_changed(tmp_path):
    """Each demo feeds the fan-in of the task its registration recorded; a verdict of one task's demo never
    retrains another task."""
    from assets_defs.raw import KIND_BY_NAME, RawFolder, observation

    schedule = defs.resolve_schedule_def("retrain_schedule")
    with dg.instance_for_test() as instance:
        instance.add_dynamic_partitions("robot_demos", ["r-0", "r-1", "r-2"])
        instance.add_dynamic_partitions("human_demos", ["h-0"])
        instance.add_dynamic_partitions("tasks", ["push_plate", "stack_cups"])
        for kind, demo, task in [("robot", "r-0", "push_plate"), ("robot", "r-1", "stack_cups"),
                                 ("robot", "r-2", "push_plate"), ("human", "h-0", "stack_cups")]:
            instance.report_runless_asset_event(observation(RawFolder(KIND_BY_NAME[kind], demo, "fp", "hash", task)))

        def evaluate():
            context = dg.build_schedule_context(instance=instance, resources={"raw": RawData(root=str(tmp_path))},
                                              repository_def=defs.get_repository_def())
            return schedule.evaluate_tick(context)

        def verdict(demo, asset="robot_verdict"):
            instance.report_runless_asset_event(dg.AssetMaterialization(asset, partition=demo))

        def trained(task):  # what a training_job run of the task leaves: its manifest and fan-in
            for asset in ("task_demos", "training_chunks"):
                instance.report_runless_asset_event(dg.AssetMaterialization(asset, partition=task))

        def split(requests):
            """(training runs as (task, new outputs), manifest-only runs as tasks)."""
            manifest_only = [r for r in requests if r.asset_selection == [dg.AssetKey("task_demos")]]
            return ([(r.partition_key, r.tags["xdiff/new_demo_outputs"]) for r in requests if r not in manifest_only],
                    [r.partition_key for r in manifest_only])

        assert evaluate().skip_message and not evaluate().run_requests
        verdict("r-0")
        fired = evaluate().run_requests
        # push_plate retrains; stack_cups only refreshes its manifest (its data version will not change).
        assert split(fired) == ([("push_plate", "1")], ["stack_cups"])
        trained("push_plate")
        assert split(evaluate().run_requests) == ([], ["stack_cups"])
        instance.report_runless_asset_event(dg.AssetMaterialization("task_demos", partition="stack_cups"))
        assert not evaluate().run_requests  # trained or refreshed since: nothing new
        verdict("h-0", "human_verdict")
        verdict("r-1")
        verdict("r-2")
        second = split(evaluate().run_requests)
        assert sorted(second[0]) == [("push_plate", "1"), ("stack_cups", "2")] and second[1] == []
        trained("stack_cups")
        third = evaluate().run_requests
        assert [r.partition_key for r in third] == ["push_plate"]
        assert third[0].run_key != fired[0].run_key
