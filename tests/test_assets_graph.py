"""The Definitions, the raw-data sensor and the retraining schedule."""

import json
import os
import time

import dagster as dg
import pytest

from assets_defs import automation
from assets_defs.definitions import defs, graph
from assets_defs.raw import DATA_VERSION_TAG
from assets_defs.storage import RawData

PER_DEMO = {"camera_rig": "calibration_sessions", "keypoints_2d": "human_demos", "keypoints_3d": "human_demos",
            "retargeted_trajectory": "human_demos", "feasibility_replay": "human_demos",
            "robot_trajectory": "robot_demos", "object_state": "human_demos", "robot_object_state": "robot_demos"}
FAN_IN = ["training_chunks", "embodiment_classifier", "kstar_annotations", "policy_robot_only", "policy_naive",
          "policy_filtered", "policy_xdiffusion", "policy_demodiffusion",
          "training_chunks_keypoints", "policy_pointpolicy", "policy_motiontracks"]
FAN_IN = [a for a in FAN_IN if a not in graph.missing]  # pointpolicy waits for keypoint_state to work


def test_definitions_load_with_partitions_code_versions_and_checks():
    asset_graph = defs.resolve_asset_graph()
    keys = {k.to_user_string() for k in asset_graph.get_all_asset_keys()}
    assert set(PER_DEMO) | set(FAN_IN) | {"raw_calibration", "raw_human_demo", "raw_robot_demo"} <= keys
    for name in [*PER_DEMO, *FAN_IN]:
        node = asset_graph.get(dg.AssetKey(name))
        assert node.code_version, name
        partitions = node.partitions_def
        assert isinstance(partitions, dg.DynamicPartitionsDefinition), name
        assert partitions.name == PER_DEMO.get(name, "tasks"), name  # fan-in: one partition per task
    checks = {(c.asset_key.to_user_string(), c.name): c for a in graph.assets for c in a.check_specs}
    for asset, check in [("camera_rig", "calibration_error"), ("keypoints_2d", "keypoint_coverage"),
                         ("retargeted_trajectory", "trajectory_jumps"), ("robot_trajectory", "trajectory_jumps"),
                         ("embodiment_classifier", "classifier_heldout_accuracy"),
                         ("kstar_annotations", "kstar_distribution")]:
        assert checks[(asset, check)].blocking, (asset, check)
    assert not checks[("training_chunks", "feasibility_rate")].blocking
    assert not checks[("object_state", "object_visibility")].blocking
    assert not checks[("robot_object_state", "object_visibility")].blocking
    assert not checks[("policy_motiontracks", "image_observations")].blocking
    for job in ("calibration_job", "human_demo_job", "robot_demo_job", "training_job", "evaluation_job"):
        defs.resolve_job_def(job)
    assert defs.resolve_sensor_def("raw_data_sensor")
    assert defs.resolve_schedule_def("retrain_schedule").cron_schedule == automation.RETRAIN_CRON


def test_lineage_human_chain_and_fan_in():
    asset_graph = defs.resolve_asset_graph()
    parents = lambda name: {k.to_user_string() for k in asset_graph.get(dg.AssetKey(name)).parent_keys}  # noqa
    assert parents("keypoints_2d") == {"raw_human_demo", "camera_rig"}
    assert parents("keypoints_3d") == {"keypoints_2d", "camera_rig"}
    assert parents("retargeted_trajectory") == {"keypoints_3d"}
    assert parents("feasibility_replay") == {"retargeted_trajectory"}
    assert parents("robot_trajectory") == {"raw_robot_demo"}
    assert parents("object_state") == {"raw_human_demo", "camera_rig", "retargeted_trajectory"}
    assert parents("robot_object_state") == {"raw_robot_demo", "camera_rig", "robot_trajectory"}
    assert parents("training_chunks") == {"retargeted_trajectory", "feasibility_replay", "robot_trajectory",
                                          "object_state", "robot_object_state"}
    assert parents("policy_xdiffusion") == {"training_chunks", "kstar_annotations"}
    if "policy_pointpolicy" not in graph.missing:
        assert parents("policy_pointpolicy") == {"training_chunks_keypoints"}
    assert parents("policy_motiontracks") == {"training_chunks"}
    assert "policy_motiontracks" not in graph.missing


def test_main_job_training_budget():
    from assets_defs.main_job import MAIN_JOB_TRAINING
    from assets_defs.settings import TrainingSettings

    settings = TrainingSettings(**MAIN_JOB_TRAINING)  # every key is a real setting
    assert settings.policy_lr == 1e-3 and 0 < settings.policy_warmup_steps < settings.policy_steps <= 500
    assert settings.image_policy_steps <= settings.policy_steps and settings.image_batch_size <= settings.batch_size
    full = TrainingSettings()  # the UI default: the paper bench's validated budget (docs/evaluation.md)
    assert full.policy_steps == 6000 and full.policy_lr == 1e-3 and full.policy_steps > 10 * settings.policy_steps


def test_stage_import_records_why_an_asset_is_missing():
    from assets_defs.stages import human

    try:
        assert human._stage_import("probe_a", "pipeline.no_such_module", "x") is None
        assert "no_such_module" in human.MISSING["probe_a"]
        assert human._stage_import("probe_b", "pipeline.schema", "Q_COLUMNS", needs="probe_a") is None
        assert human.MISSING["probe_b"] == "needs probe_a"
        assert human._stage_import("probe_c", "pipeline.schema", "NOT_A_NAME") is None
        (cols,) = human._stage_import("probe_d", "pipeline.schema", "Q_COLUMNS")
        assert len(cols) == 7 and "probe_d" not in human.MISSING
    finally:
        for key in ("probe_a", "probe_b", "probe_c", "probe_d"):
            human.MISSING.pop(key, None)


def _raw_tree(root):
    """Minimal folders the sensor can see (it hashes; it does not parse beyond the demos' meta.json)."""
    for kind, name, main_file in [("calibration", "calib_000", "session.json"), ("robot", "r-0", "meta.json"),
                                  ("robot", "r-1", "meta.json"), ("human", "h-0", "meta.json")]:
        folder = root / kind / name
        folder.mkdir(parents=True)
        content = {"format_version": 1, "demo_id": name, "embodiment": kind, "task": "push_plate",
                   "calibration": "calib_000", "cameras": ["cam0", "cam1"], "fps": 10.0, "num_frames": 5}
        (folder / main_file).write_text(json.dumps(content))
        (folder / "cam0").mkdir()
        (folder / "cam0" / "data.bin").write_bytes(name.encode())


def _tick(instance, root, cursor):
    result = automation.evaluate_raw_sensor(instance, root, cursor, list(graph.jobs), settle_seconds=0)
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


def test_retrain_schedule_fires_only_after_new_demo_outputs():
    schedule = defs.resolve_schedule_def("retrain_schedule")
    with dg.instance_for_test() as instance:
        instance.add_dynamic_partitions("robot_demos", ["r-0", "r-1"])
        instance.add_dynamic_partitions("tasks", ["push_plate", "stack_cups"])

        def evaluate():
            return schedule.evaluate_tick(dg.build_schedule_context(instance=instance,
                                                                    repository_def=defs.get_repository_def()))

        assert evaluate().skip_message and not evaluate().run_requests
        instance.report_runless_asset_event(dg.AssetMaterialization("robot_trajectory", partition="r-0"))
        fired = evaluate().run_requests
        assert sorted(r.partition_key for r in fired) == ["push_plate", "stack_cups"]
        assert all(r.tags["xdiff/new_demo_outputs"] == "1" for r in fired)
        for task in ("push_plate", "stack_cups"):
            instance.report_runless_asset_event(dg.AssetMaterialization("training_chunks", partition=task))
        assert not evaluate().run_requests  # trained since: nothing new
        instance.report_runless_asset_event(dg.AssetMaterialization("robot_trajectory", partition="r-0"))
        instance.report_runless_asset_event(dg.AssetMaterialization("robot_trajectory", partition="r-1"))
        instance.report_runless_asset_event(dg.AssetMaterialization("training_chunks", partition="stack_cups"))
        second = evaluate().run_requests
        assert [(r.partition_key, r.tags["xdiff/new_demo_outputs"]) for r in second] == [("push_plate", "2")]
        assert second[0].run_key != next(r.run_key for r in fired if r.partition_key == "push_plate")
