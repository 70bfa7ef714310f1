"""Verdicts that tell the truth, on a temporary instance: registration refuses an unknown task and an unknown
calibration session with demo, file and field while the valid demos beside them are processed in the same run;
one-frame human and robot demos, and a human demo whose video.mp4 is missing in a task whose other demos have
video, get usable=False with a red `trainable` check naming the reason; the fan-in leaves out exactly the demos
whose current verdict is not usable; a folder registration refuses after it was processed (an id clash) leaves
the training chunks at the next fan-in, and its current verdict says why; the object-state rule judged again
where the fan-in reads the verdicts (a demo with video registered later, or gone)."""

import json
import os
import shutil

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import dagster as dg  # noqa: E402
import pandas as pd  # noqa: E402
import pytest  # noqa: E402

from builders import sample  # noqa: E402
from instance_helpers import run_main_job  # noqa: E402
from builders import synthetic_rig as syn  # noqa: E402
from pipeline.io.store import OutputStore  # noqa: E402
from pipeline.learning.dataset import (DemoOutputs, assemble_task_chunks, current_task_verdicts,  # noqa: E402
                                       task_chunks_from_store, task_manifest)
from pipeline.learning.learning_config import ChunkConfig  # noqa: E402
from pipeline.quality import TRAINABLE, verdict_row, trainable_check  # noqa: E402
from pipeline.sim.generate import GenerateConfig, generate  # noqa: E402

UNKNOWN_TASK, UNKNOWN_SESSION = sample.human_id(10), sample.human_id(11)
ONE_FRAME_HUMAN, ONE_FRAME_ROBOT = sample.human_id(12), sample.robot_id(12)


def _edit_meta(raw, kind, demo, **changes):
    path = raw / kind / demo / "meta.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), **changes}))


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    world = tmp_path_factory.mktemp("verdicts")
    raw = world / "raw"
    sample.write_tiny_raw(raw, human=2, robot=2, seed=1)
    cams = syn.two_camera_rig()
    for demo in (UNKNOWN_TASK, UNKNOWN_SESSION):
        sample.write_human(raw, demo, cams, seed=7)
    _edit_meta(raw, "human", UNKNOWN_TASK, task="stack_towers")
    _edit_meta(raw, "human", UNKNOWN_SESSION, calibration="calib_999")
    sample.write_human(raw, ONE_FRAME_HUMAN, cams, seed=8, num_frames=1)
    sample.write_robot(raw, ONE_FRAME_ROBOT, seed=8, num_frames=1)
    summary = run_main_job(world)
    return world, summary


def _instance(world):
    return dg.DagsterInstance.from_config(str(world / "home"))


def _excluded(world):
    with _instance(world) as instance:
        record = instance.fetch_materializations(dg.AssetRecordsFilter(
            asset_key=dg.AssetKey("training_chunks"), asset_partitions=[sample.TASK]), limit=1).records[0]
        return record.asset_materialization.metadata["excluded_demos"].value


def _verdicts(world):
    rows = []
    for asset in ("human_verdict", "robot_verdict"):
        rows += pd.concat([pd.read_parquet(p) for p in sorted((world / "out" / asset).glob("*.parquet"))]).to_dict(
            "records")
    return {r["demo"]: r for r in rows}


def test_unknown_task_and_session_are_refused_at_registration_and_the_rest_is_processed(world):
    world, summary = world
    assert not summary.failures, summary.table()
    lines = {demo: [line for line in summary.problems if f"demo={demo}" in line] for demo in
             (UNKNOWN_TASK, UNKNOWN_SESSION)}
    meta = {demo: str(world / "raw" / "human" / demo / "meta.json") for demo in lines}
    [task_line], [session_line] = lines[UNKNOWN_TASK], lines[UNKNOWN_SESSION]
    assert "unknown task 'stack_towers'" in task_line and f"file={meta[UNKNOWN_TASK]}" in task_line
    assert "field=task" in task_line
    assert "unknown calibration session 'calib_999'" in session_line and "field=calibration" in session_line
    assert f"file={meta[UNKNOWN_SESSION]}" in session_line
    # Nothing of theirs ran; every valid demo beside them was processed in the same run and trained on.
    assert not any((world / "out").rglob(f"{UNKNOWN_TASK}*")) and not any((world / "out").rglob(f"{UNKNOWN_SESSION}*"))
    with _instance(world) as instance:
        assert "stack_towers" not in instance.get_dynamic_partitions("tasks")
    trained = set(pd.read_parquet(world / "out" / "training_chunks" / f"{sample.TASK}.parquet",
                                  columns=["demo"])["demo"])
    assert trained == {sample.human_id(0), sample.human_id(1), sample.robot_id(0), sample.robot_id(1)}


def test_one_frame_demos_are_unusable_with_a_red_check_and_the_fan_in_excludes_exactly_the_unusable(world):
    world, _ = world
    verdicts = _verdicts(world)
    for demo in (ONE_FRAME_HUMAN, ONE_FRAME_ROBOT):
        assert not verdicts[demo]["usable"], verdicts[demo]
        reason = verdicts[demo]["reason"]
        assert "trainable: too few frames for one chunk: 1 frame in the demo" in reason
        assert f"demo={demo}" in reason and "meta.json" in reason and "field=num_frames" in reason
    with _instance(world) as instance:
        for asset, demo in (("human_verdict", ONE_FRAME_HUMAN), ("robot_verdict", ONE_FRAME_ROBOT)):
            records = instance.fetch_materializations(dg.AssetRecordsFilter(asset_key=dg.AssetKey(asset),
                                                                            asset_partitions=[demo]), limit=1).records
            assert records  # the verdict is materialized data: the run stays green
            evaluations = [e.get_dagster_event().event_specific_data for e in instance.all_logs(
                records[0].run_id, of_type=dg.DagsterEventType.ASSET_CHECK_EVALUATION)]
            [evaluation] = [e for e in evaluations if e.check_name == TRAINABLE and e.asset_key == dg.AssetKey(asset)]
            assert not evaluation.passed and evaluation.severity == dg.AssetCheckSeverity.ERROR
            assert "too few frames for one chunk" in evaluation.description and f"demo={demo}" in evaluation.description
    unusable = {d for d, v in verdicts.items() if not v["usable"]}
    assert unusable == {ONE_FRAME_HUMAN, ONE_FRAME_ROBOT}
    assert set(_excluded(world)) == unusable
    manifest = pd.read_parquet(world / "out" / "task_demos" / f"{sample.TASK}.parquet")
    assert set(manifest.loc[~manifest["usable"], "demo"]) == unusable


def test_a_demo_refused_after_it_was_processed_leaves_training_and_its_verdict_says_why(world, tmp_path):
    import shutil

    world = shutil.copytree(world[0], tmp_path / "world")
    clash = sample.human_id(0)
    sample.write_robot(world / "raw", clash, seed=3)  # a robot folder reusing an existing human demo's id
    summary = run_main_job(world)
    assert any(f"demo={clash}" in line and "also used by a human demo" in line for line in summary.problems)
    assert any(f"demo={clash}" in line and "also used by a robot demo" in line for line in summary.problems)
    # Its stored verdict still says usable; where the fan-in reads it, its current verdict says why it is not.
    assert _verdicts(world)[clash]["usable"]
    with _instance(world) as instance:
        humans = instance.get_dynamic_partitions("human_demos")
        robots = instance.get_dynamic_partitions("robot_demos")
    manifest = task_manifest(OutputStore(world / "out"), sample.TASK, humans, robots, world / "raw").set_index("demo")
    assert not manifest.loc[clash, "usable"]
    assert "registration: the raw folder is refused now" in manifest.loc[clash, "reason"]
    assert f"demo={clash}" in manifest.loc[clash, "reason"] and "field=demo_id" in manifest.loc[clash, "reason"]
    # The next fan-in leaves it out, with the same reason; registration names the task whose fan-in must run.
    from assets_defs.raw import refused_demo_tasks, scan_raw
    from pipeline.learning.dataset import task_chunks_from_store

    with _instance(world) as instance:
        assert refused_demo_tasks(instance, scan_raw(world / "raw")) == {sample.TASK: [clash]}
    task = task_chunks_from_store(OutputStore(world / "out"), world / "raw", sample.TASK, humans, robots,
                                  ChunkConfig(horizon=16))
    assert "also used by a robot demo" in task.excluded[clash] and clash not in task.demos
    assert sample.human_id(1) in task.demos
    assert set(task.excluded) == set(manifest.index[~manifest["usable"]])
    # The main job refreshes that task's manifest (the refusal changed no verdict) and its training drops the demo.
    assert "also used by a robot demo" in _excluded(world)[clash]
    with _instance(world) as instance:
        before = instance.event_log_storage.get_maximum_record_id()
    assert not run_main_job(world).failures  # and then it is in sync: nothing to refresh again
    with _instance(world) as instance:
        assert instance.fetch_materializations(dg.AssetRecordsFilter(
            asset_key=dg.AssetKey("task_demos"), after_storage_id=before), limit=5).records == []


def _demo(demo, embodiment, frames, with_video):
    """Stored outputs of a smooth demo, with object state (a plate seen in every frame) when it has video."""
    import numpy as np

    t = np.arange(frames)
    trajectory = pd.DataFrame({"demo": demo, "embodiment": embodiment, "frame": t.astype(np.int32),
                               "timestamp": t / 10.0,
                               "ee_pos_x": 0.4 + 0.001 * t, "ee_pos_y": 0.0, "ee_pos_z": 0.2, "ee_rotvec_x": np.pi,
                               "ee_rotvec_y": 0.0, "ee_rotvec_z": 0.0, "gripper": 0.0})
    state = pd.DataFrame({"demo": demo, "frame": t.astype(np.int32), "obj_plate_x": 0.5, "obj_plate_y": 0.0,
                          "obj_plate_z": 0.01, "obj_plate_valid": True}) if with_video else None
    verdict = {"demo": demo, "embodiment": embodiment, "task": sample.TASK, "raw_hash": "h", "usable": True,
               "reason": "", "feasible": True, "has_object_state": with_video}
    return DemoOutputs(demo, embodiment, verdict, trajectory, state)


def test_a_demo_without_video_in_a_task_with_object_state_is_unusable_where_the_fan_in_reads_it():
    cfg = ChunkConfig(horizon=4, n_obs_steps=1, n_action_steps=2)
    demos = [_demo("r-0", "robot", 12, True), _demo("h-0", "human", 12, True), _demo("h-novideo", "human", 12, False)]
    # Rows only (no raw tree): the demos whose outputs have object state stand for the demos with video.
    current = {d.demo: d.verdict for d in current_task_verdicts(sample.TASK, demos)}
    assert not current["h-novideo"]["usable"]
    assert current["h-novideo"]["reason"] == ("no object state (no video) while other demos of task push_plate have "
                                              "video (2: h-0, r-0) [demo=h-novideo, field=video]")
    task = assemble_task_chunks(sample.TASK, demos, cfg)
    assert task.excluded == {"h-novideo": current["h-novideo"]["reason"]}
    assert task.object_columns == ["obj_plate_x", "obj_plate_y", "obj_plate_z"] and sorted(task.demos) == ["h-0", "r-0"]
    # Where no demo of the task has video, a demo without video is trained on (without object state).
    alone = assemble_task_chunks(sample.TASK, [_demo("r-0", "robot", 12, False), demos[2]], cfg)
    assert alone.excluded == {} and alone.object_columns == [] and sorted(alone.demos) == ["h-novideo", "r-0"]
    # With the raw tree read (`video`: each registered demo of the task -> its missing video files), the reason
    # names the cameras and the file; a demo of the task with video but no verdict yet counts too.
    missing = ["/raw/human/h-novideo/cam0/video.mp4", "/raw/human/h-novideo/cam1/video.mp4"]
    late = assemble_task_chunks(sample.TASK, [_demo("r-0", "robot", 12, False), demos[2]], cfg,
                                video={"r-0": ["/raw/robot/r-0/cam0/video.mp4"], "h-novideo": missing, "h-new": []})
    assert sorted(late.excluded) == ["h-novideo", "r-0"] and late.chunks is None
    assert "(1: h-new): no video.mp4 or frames/ in camera cam0, so" in late.excluded["r-0"]
    assert late.excluded["h-novideo"] == (
        "no object state (no video) while other demos of task push_plate have video (1: h-new): no video.mp4 or "
        "frames/ in camera cam0, cam1, so none of the task's objects is seen [demo=h-novideo, "
        "file=/raw/human/h-novideo/cam0/video.mp4, field=video]")
    # Registration now, stale content and a gone folder: each an unusable current verdict with its reason.
    task = assemble_task_chunks(sample.TASK, demos[:2], cfg, current_hashes={"r-0": "changed"},
                                refused={"h-0": "demo id is also used by a robot demo [demo=h-0, field=demo_id]"})
    assert "stale" in task.excluded["r-0"] and "field=raw_hash" in task.excluded["r-0"]
    assert task.excluded["h-0"].startswith("registration: the raw folder is refused now: demo id is also used")
    assert task.chunks is None
    gone = assemble_task_chunks(sample.TASK, demos[:1], cfg, current_hashes={})
    assert gone.excluded["r-0"].startswith("registration: the raw folder is gone")


def test_a_verdict_the_object_state_rule_alone_refused_is_usable_again_once_no_other_demo_has_video():
    cfg = ChunkConfig(horizon=4, n_obs_steps=1, n_action_steps=2)
    missing = ["/raw/human/h-novideo/cam0/video.mp4"]

    def judged(video_demos, frames=12):
        check = trainable_check("human_verdict", "h-novideo", sample.TASK, run_frames=frames, horizon=4,
                                num_frames=frames, meta_file="/raw/human/h-novideo/meta.json", has_video=False,
                                untriangulated=[], video_demos=video_demos, missing_video=missing)
        row = verdict_row("h-novideo", "human", sample.TASK, "h", [check]).iloc[0].to_dict()
        return check, DemoOutputs("h-novideo", "human", row, _demo("h-novideo", "human", 12, False).trajectory)

    check, refused = judged(["r-0", "h-novideo"])  # the verdict itself names the rule, the cameras and the file
    assert not check.passed and check.blocks and check.field == "video" and check.file == missing[0]
    assert check.figures["object_state_needed"] and check.figures["task_video_demos"] == 1
    assert not refused.verdict["usable"] and "human_verdict:trainable: no object state (no video)" in \
        refused.verdict["reason"]
    robot = _demo("r-0", "robot", 12, False)
    # The video demo is gone from the raw tree: the rule alone refused it, so it trains again ...
    again = assemble_task_chunks(sample.TASK, [robot, refused], cfg, video={"r-0": missing, "h-novideo": missing})
    assert again.excluded == {} and sorted(again.demos) == ["h-novideo", "r-0"]
    # ... but never from rows alone, and never when another reason refused it too.
    assert "h-novideo" in assemble_task_chunks(sample.TASK, [robot, refused], cfg).excluded
    _, short = judged(["r-0"], frames=2)
    assert "h-novideo" in assemble_task_chunks(sample.TASK, [robot, short], cfg,
                                               video={"r-0": missing, "h-novideo": missing}).excluded
    # Still judged with video present: the stored reason, not a second copy of it.
    kept = assemble_task_chunks(sample.TASK, [robot, refused], cfg, video={"r-0": [], "h-novideo": missing})
    assert kept.excluded["h-novideo"] == refused.verdict["reason"]


NO_VIDEO = "push_plate-human-0001"


@pytest.fixture(scope="module")
def video_world(tmp_path_factory):
    """A recorded task (the simulator's push_plate: a robot and a human demo with video in both cameras) and a copy
    of the human demo whose video.mp4 is missing in both cameras (a demo has video in every camera or in none, so
    registration accepts it), run through the main job."""
    world = tmp_path_factory.mktemp("video")
    generate(GenerateConfig(task="push_plate", robot_demos=1, human_demos=1, seed=3, out=world / "sim", workers=1,
                            calibration_views=4, truth_masks=False), progress=False)
    raw = world / "raw"
    shutil.move(str(world / "sim" / "raw"), str(raw))
    source, copy = raw / "human" / sample.human_id(0), raw / "human" / NO_VIDEO
    shutil.copytree(source, copy)
    for cam in ("cam0", "cam1"):
        (copy / cam / "video.mp4").unlink()
    _edit_meta(raw, "human", NO_VIDEO, demo_id=NO_VIDEO)
    return world, run_main_job(world)


def _check_evaluations(world, asset, demo):
    with _instance(world) as instance:
        records = instance.fetch_materializations(dg.AssetRecordsFilter(asset_key=dg.AssetKey(asset),
                                                                        asset_partitions=[demo]), limit=1).records
        assert records  # the verdict is materialized data: the run stays green
        return {e.check_name: e for e in (ev.get_dagster_event().event_specific_data for ev in instance.all_logs(
            records[0].run_id, of_type=dg.DagsterEventType.ASSET_CHECK_EVALUATION)) if e.asset_key == dg.AssetKey(asset)}


def test_a_demo_without_video_beside_demos_with_video_is_unusable_with_a_red_check(video_world):
    world, summary = video_world
    assert not summary.failures and not summary.problems, summary.table()
    verdicts = _verdicts(world)
    assert set(verdicts) == {sample.human_id(0), NO_VIDEO, sample.robot_id(0)}
    row = verdicts[NO_VIDEO]
    video_file = str(world / "raw" / "human" / NO_VIDEO / "cam0" / "video.mp4")
    assert not row["usable"] and not row["has_object_state"]
    assert row["reason"] == (
        f"human_verdict:trainable: no object state (no video) while other demos of task push_plate have video (2: "
        f"{sample.human_id(0)}, {sample.robot_id(0)}): no video.mp4 or frames/ in camera cam0, cam1, so none of the "
        f"task's objects is seen [demo={NO_VIDEO}, file={video_file}, field=video]")
    # The recorded demos beside it are usable, with object state.
    for demo in (sample.human_id(0), sample.robot_id(0)):
        assert verdicts[demo]["usable"] and verdicts[demo]["has_object_state"], verdicts[demo]
    # Its trainable check is red (ERROR, failed), naming demo, file and field; object_visibility stays a warning.
    evaluation = _check_evaluations(world, "human_verdict", NO_VIDEO)[TRAINABLE]
    assert not evaluation.passed and evaluation.severity == dg.AssetCheckSeverity.ERROR
    assert f"demo={NO_VIDEO}" in evaluation.description and f"file={video_file}" in evaluation.description
    assert "field=video" in evaluation.description and "no object state (no video)" in evaluation.description
    visibility = _check_evaluations(world, "object_state", NO_VIDEO)["object_visibility"]
    assert not visibility.passed and visibility.severity == dg.AssetCheckSeverity.WARN
    # The summary check over every demo is red and names it.
    with _instance(world) as instance:
        [record] = instance.fetch_materializations(dg.AssetRecordsFilter(
            asset_key=dg.AssetKey("task_demos"), asset_partitions=[sample.TASK]), limit=1).records
        [summary_check] = [e.get_dagster_event().event_specific_data for e in instance.all_logs(
            record.run_id, of_type=dg.DagsterEventType.ASSET_CHECK_EVALUATION)
            if e.get_dagster_event().event_specific_data.check_name == "every_demo_passes"]
    assert not summary_check.passed and summary_check.severity == dg.AssetCheckSeverity.ERROR
    assert f"kept out of training: {NO_VIDEO} (human_verdict:trainable: no object state" in summary_check.description
    # The fan-in's exclusion list, the manifest and the verdicts agree: exactly the unusable verdicts.
    unusable = {d for d, v in verdicts.items() if not v["usable"]}
    assert unusable == {NO_VIDEO}
    excluded = _excluded(world)
    assert set(excluded) == unusable and excluded[NO_VIDEO] == row["reason"]
    manifest = pd.read_parquet(world / "out" / "task_demos" / f"{sample.TASK}.parquet").set_index("demo")
    assert set(manifest.index[~manifest["usable"]]) == unusable and manifest.loc[NO_VIDEO, "reason"] == row["reason"]
    trained = set(pd.read_parquet(world / "out" / "training_chunks" / f"{sample.TASK}.parquet", columns=["demo"])["demo"])
    assert trained == {sample.human_id(0), sample.robot_id(0)}


def test_the_fan_in_judges_the_object_state_rule_on_the_raw_tree_as_it_stands_now(world, video_world, tmp_path):
    """The verdicts stay as they were made; where the fan-in reads them, the rule reads the raw tree now."""
    # A keypoints-only task (the sample tree: no demo has video) trains without object state; once one of its
    # demos has video, every other demo of it is out, with the reason, whatever its stored verdict said.
    tiny = shutil.copytree(world[0], tmp_path / "tiny")
    joined = sample.human_id(0)
    for cam in ("cam0", "cam1"):
        (tiny / "raw" / "human" / joined / cam / "frames").mkdir()
        (tiny / "raw" / "human" / joined / cam / "frames" / "000000.png").write_bytes(b"a frame")
    with _instance(tiny) as instance:
        humans = instance.get_dynamic_partitions("human_demos")
        robots = instance.get_dynamic_partitions("robot_demos")
    assert _verdicts(tiny)[sample.human_id(1)]["usable"]
    manifest = task_manifest(OutputStore(tiny / "out"), sample.TASK, humans, robots, tiny / "raw").set_index("demo")
    assert "stale" in manifest.loc[joined, "reason"]
    for demo in (sample.human_id(1), sample.robot_id(0), sample.robot_id(1)):
        assert not manifest.loc[demo, "usable"]
        assert manifest.loc[demo, "reason"].startswith(f"no object state (no video) while other demos of task "
                                                       f"push_plate have video (1: {joined}): no video.mp4 or frames/ "
                                                       f"in camera cam0, cam1"), manifest.loc[demo, "reason"]

    world = shutil.copytree(video_world[0], tmp_path / "world")
    with _instance(world) as instance:
        humans = instance.get_dynamic_partitions("human_demos")
        robots = instance.get_dynamic_partitions("robot_demos")
    store, cfg = OutputStore(world / "out"), ChunkConfig(horizon=16)
    # Both demos with video lose their video: the stored verdict was refused by the rule alone, so it trains again.
    for demo in (sample.human_id(0),):
        for cam in ("cam0", "cam1"):
            (world / "raw" / "human" / demo / cam / "video.mp4").unlink()
    for cam in ("cam0", "cam1"):
        (world / "raw" / "robot" / sample.robot_id(0) / cam / "video.mp4").unlink()
    task = task_chunks_from_store(store, None, sample.TASK, humans, robots, cfg)
    assert set(task.excluded) == {NO_VIDEO}  # rows alone: nothing is lifted
    manifest = task_manifest(store, sample.TASK, humans, robots, world / "raw").set_index("demo")
    # The two others' raw bytes changed (stale), and the demo without video is no longer refused for video.
    assert manifest.loc[NO_VIDEO, "usable"] and manifest.loc[NO_VIDEO, "reason"] == ""
    assert {d for d in manifest.index if "stale" in manifest.loc[d, "reason"]} == {sample.human_id(0),
                                                                                   sample.robot_id(0)}
