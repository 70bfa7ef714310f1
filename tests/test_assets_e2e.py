"""End to end on a temporary instance: full materialization, incremental reruns, bad-demo isolation."""

import json
import os
import shutil

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import dagster as dg  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import pytest  # noqa: E402
from builders import sample  # noqa: E402
from assets_defs import jobs  # noqa: E402
from assets_defs.definitions import ASSETS, defs  # noqa: E402
from assets_defs.run import unsynced_plan  # noqa: E402
from instance_helpers import FAN_IN, HUMAN_CHAIN, TINY, last_event_id, materialized_since, run_main_job  # noqa: E402,E501
from pipeline.learning.policy import DiffusionPolicy  # noqa: E402

ROBOT_CHAIN = ["robot_trajectory", "robot_object_state", "robot_verdict"]
@pytest.fixture(scope="module")
def baseline(tmp_path_factory):
    world = tmp_path_factory.mktemp("baseline")
    sample.write_tiny_raw(world / "raw", human=2, robot=2, seed=1)
    summary = run_main_job(world)
    return world, summary


@pytest.fixture
def world(baseline, tmp_path):
    copy = tmp_path / "world"
    shutil.copytree(baseline[0], copy)
    return copy


def test_whole_graph_materializes_with_metadata(baseline):
    world, summary = baseline
    assert not summary.failures, summary.table()
    done = materialized_since(world, 0)
    humans, robots = [sample.human_id(i) for i in range(2)], [sample.robot_id(i) for i in range(2)]
    expected = {("camera_rig", sample.SESSION)} | {(a, h) for a in HUMAN_CHAIN for h in humans} | \
        {(a, r) for a in ROBOT_CHAIN for r in robots} | {(a, sample.TASK) for a in FAN_IN}
    assert done == expected
    # Every asset's step, plus the step of the one non-partitioned check that runs with the manifest.
    assert set(summary.stage_seconds()) == {a for a, _ in expected} | {"task_demos_every_demo_passes"}
    with dg.DagsterInstance.from_config(str(world / "home")) as instance:
        record = instance.fetch_materializations(
            dg.AssetRecordsFilter(asset_key=dg.AssetKey("robot_trajectory"), asset_partitions=[robots[0]]),
            limit=1).records[0]
        meta = record.asset_materialization.metadata
        path = meta["dagster/uri"].value
        assert path == str(world / "out" / "robot_trajectory" / f"{robots[0]}.parquet")
        assert meta["dagster/row_count"].value == len(pd.read_parquet(path)) == 40
        assert "ee_pos_x" in [c.name for c in meta["dagster/column_schema"].value.columns]
        assert meta["plot/robot_trajectory/" + robots[0]].value.startswith("![")
        checks = instance.event_log_storage.get_latest_asset_check_execution_by_key(
            [dg.AssetCheckKey(dg.AssetKey("camera_rig"), "calibration_error")])
        assert checks
    from pipeline.learning.data import q_columns

    policy_dir = world / "out" / "policy_xdiffusion" / sample.TASK
    config = json.loads((policy_dir / "config.json").read_text())
    assert config["train"]["method"] == "xdiffusion"
    # 6D rotation for actions and q_t (the learning core's default), recorded in the checkpoint.
    assert config["action_columns"] == q_columns("rot6d") == config["state_columns"][:10]
    assert config["train"]["chunk"]["rotation"] == "rot6d"
    assert config["train"]["optim"]["warmup_steps"] == TINY["policy.optim.warmup_steps"]
    classifier = json.loads((world / "out" / "kstar_classifier" / sample.TASK / "config.json").read_text())
    assert classifier["action_dim"] == len(q_columns("rot6d"))
    # X-Diffusion with the replay prior is its own policy asset, trained from the same k* (issue 31).
    replay = json.loads((world / "out" / "policy_xd_replay" / sample.TASK / "config.json").read_text())
    assert replay["train"]["method"] == "xdiffusion_replay"
    clf_meta = _latest_metadata(world, "kstar_classifier", sample.TASK)
    assert 0.0 <= clf_meta["heldout_robot_kstar0_share"].value <= 1.0 and clf_meta["fold_splits"].value
    assert clf_meta[f"plot/kstar_classifier/{sample.TASK}_reliability"].value.startswith("![")
    policy = DiffusionPolicy.load(policy_dir)
    chunk = policy.predict_chunk(np.zeros((2, len(config["state_columns"]))))
    assert chunk.shape == (16, 10) and np.isfinite(chunk).all()
    # The sample demos have no video: policy_tracks is materialized untrained, saying why.
    mt = json.loads((world / "out" / "policy_tracks" / sample.TASK / "config.json").read_text())
    assert mt["trained"] is False and "masked images" in mt["reason"]
    kstar = pd.read_parquet(world / "out" / "kstar_annotations" / f"{sample.TASK}.parquet")
    assert {"demo", "frame", "kstar", "p_000", "p_099"} <= set(kstar.columns)
    assert set(kstar["demo"]) == set(humans) and kstar["kstar"].between(0, 100).all()
    assert not list((world / "out").rglob(".*.tmp"))


def test_second_run_without_changes_does_nothing(world):
    before = last_event_id(world)
    summary = run_main_job(world)
    assert summary.runs == []
    assert materialized_since(world, before) == set()


def test_adding_one_demo_reruns_only_its_partitions_and_the_fan_in(world):
    from builders import synthetic_rig as syn

    before = last_event_id(world)
    new = sample.human_id(7)
    sample.write_human(world / "raw", new, syn.two_camera_rig(), seed=77)
    summary = run_main_job(world)
    assert not summary.failures, summary.table()
    assert materialized_since(world, before) == {(a, new) for a in HUMAN_CHAIN} | {(a, sample.TASK) for a in FAN_IN}


def test_changing_one_robot_demo_reruns_only_that_partition_and_the_fan_in(world):
    before = last_event_id(world)
    demo = sample.robot_id(1)
    episode_path = world / "raw" / "robot" / demo / "episode.parquet"
    episode = pd.read_parquet(episode_path)
    episode["ee_pos_z"] += 0.01
    episode.to_parquet(episode_path)
    summary = run_main_job(world)
    assert not summary.failures, summary.table()
    assert materialized_since(world, before) == {(a, demo) for a in ROBOT_CHAIN} | {(a, sample.TASK) for a in FAN_IN}


def test_new_retargeting_code_version_stales_only_retargeting_and_downstream(world):
    bumped = dg.map_asset_specs(
        lambda spec: spec.replace_attributes(code_version=f"{spec.code_version}-bumped")
        if spec.key == dg.AssetKey("human_trajectory") else spec, ASSETS)
    from assets_defs.raw import raw_source_specs

    asset_graph = dg.Definitions(assets=[*raw_source_specs, *bumped], resources=defs.resources).resolve_asset_graph()
    humans = [sample.human_id(i) for i in range(2)]
    with dg.DagsterInstance.from_config(str(world / "home")) as instance:
        def plan(job, partitions):
            keys = getattr(jobs, job).selection.resolve(asset_graph)
            return {p: sorted(k.to_user_string() for k in v)
                    for p, v in unsynced_plan(instance, asset_graph, keys, partitions).items()}

        assert plan("human_demo_job", humans) == {h: ["feasibility_replay", "human_trajectory", "human_verdict",
                                                      "object_state"] for h in humans}
        assert plan("calibration_job", [sample.SESSION]) == {}
        assert plan("robot_demo_job", [sample.robot_id(i) for i in range(2)]) == {}
        # The unchanged definitions see nothing to do.
        current = defs.resolve_asset_graph()
        keys = jobs.human_demo_job.selection.resolve(current)
        assert unsynced_plan(instance, current, keys, humans) == {}


def test_malformed_demo_fails_only_its_partition(world):
    from builders import synthetic_rig as syn

    before = last_event_id(world)
    good, bad = sample.human_id(8), sample.human_id(9)
    sample.write_human(world / "raw", good, syn.two_camera_rig(), seed=88)
    sample.write_human(world / "raw", bad, syn.two_camera_rig(), seed=99)
    keypoints = world / "raw" / "human" / bad / "cam1" / "keypoints.jsonl"
    lines = keypoints.read_text().splitlines()
    record = json.loads(lines[5])
    del record["timestamp"]
    lines[5] = json.dumps(record)
    keypoints.write_text("\n".join(lines) + "\n")

    summary = run_main_job(world)
    failed = summary.failures
    assert [(r.job, r.partition) for r in failed] == [("human_demo_job", bad)]
    message = " ".join(failed[0].errors)
    assert f"file={keypoints}" in message and "field=timestamp" in message
    done = materialized_since(world, before)
    assert {(a, good) for a in HUMAN_CHAIN} <= done
    assert not any(p == bad for _, p in done)
    assert ("training_chunks", sample.TASK) in done
    assert not list((world / "out").rglob(f"{bad}*")) and not list((world / "out").rglob(".*.tmp"))


def _latest_metadata(world, asset, partition):
    with dg.DagsterInstance.from_config(str(world / "home")) as instance:
        record = instance.fetch_materializations(dg.AssetRecordsFilter(
            asset_key=dg.AssetKey(asset), asset_partitions=[partition]), limit=1).records[0]
        return record.asset_materialization.metadata


def test_demo_failing_a_quality_check_is_green_data_and_stays_out_of_training(world):
    """A failed per-demo check is data: the run is green, the check is red with the reason in words, the demo's
    verdict row says why, and the fan-in (which reads verdict rows, not run history) leaves the demo out in this
    and every later run, until its raw data is fixed."""
    from builders import synthetic_rig as syn

    bad = sample.human_id(5)
    sample.write_human(world / "raw", bad, syn.two_camera_rig(), seed=55)
    path = world / "raw" / "human" / bad / "cam1" / "keypoints.jsonl"
    original = path.read_text()
    records = [json.loads(line) for line in original.splitlines()]
    for record in records:  # cam1 sees the hand in 1 frame of 3 (< 50 %); the gaps are short enough to fill
        if record["frame"] % 3:
            record["hands"] = []
    path.write_text("".join(json.dumps(r) + "\n" for r in records))

    first = run_main_job(world)
    assert not first.failures, first.table()
    verdict = pd.read_parquet(world / "out" / "human_verdict" / f"{bad}.parquet")
    assert not verdict["usable"].iloc[0] and "keypoint_coverage" in verdict["reason"].iloc[0]
    assert "camera cam1 sees the hand in" in verdict["reason"].iloc[0]
    with dg.DagsterInstance.from_config(str(world / "home")) as instance:
        check = instance.event_log_storage.get_latest_asset_check_execution_by_key(
            [dg.AssetCheckKey(dg.AssetKey("keypoints_2d"), "keypoint_coverage")])
        evaluation = next(iter(check.values())).evaluation
        assert not evaluation.passed and evaluation.severity == dg.AssetCheckSeverity.ERROR
    excluded = _latest_metadata(world, "training_chunks", sample.TASK)["excluded_demos"].value
    assert "keypoint_coverage" in excluded[bad]
    demos = set(pd.read_parquet(world / "out" / "training_chunks" / f"{sample.TASK}.parquet", columns=["demo"])["demo"])
    assert bad not in demos and {sample.human_id(0), sample.human_id(1)} <= demos
    assert run_main_job(world).runs == []  # a stable state: the blocked demo is not rescheduled

    # Fixing the raw data re-runs its chain; the check passes and the demo is trained on again.
    path.write_text(original)
    third = run_main_job(world)
    assert not third.failures, third.table()
    assert bad not in _latest_metadata(world, "training_chunks", sample.TASK)["excluded_demos"].value


def test_fan_in_is_partitioned_by_task(world):
    other = "close_drawer"  # a task the project knows (registration refuses an unknown one)
    sample.write_robot(world / "raw", f"{other}-robot-0000", seed=5, task=other)
    summary = run_main_job(world)
    with dg.DagsterInstance.from_config(str(world / "home")) as instance:
        assert sorted(instance.get_dynamic_partitions("tasks")) == sorted([sample.TASK, other])

        def chunk_meta(task):
            record = instance.fetch_materializations(dg.AssetRecordsFilter(
                asset_key=dg.AssetKey("training_chunks"), asset_partitions=[task]), limit=1).records[0]
            return record.asset_materialization.metadata

        assert (chunk_meta(other)["robot_demos"].value, chunk_meta(other)["human_demos"].value) == (1, 0)
        assert (chunk_meta(sample.TASK)["robot_demos"].value, chunk_meta(sample.TASK)["human_demos"].value) == (2, 2)
    demos = pd.read_parquet(world / "out" / "training_chunks" / f"{other}.parquet", columns=["demo"])["demo"]
    assert set(demos) == {f"{other}-robot-0000"}
    # The new task has no human demos: its classifier fails, and only there.
    assert [(r.job, r.partition) for r in summary.failures] == [("training_job", other)]
    assert "no human demos" in " ".join(summary.failures[0].errors)
