"""Verdicts that tell the truth, on a temporary instance: registration refuses an unknown task and an unknown
calibration session with demo, file and field while the valid demos beside them are processed in the same run;
one-frame human and robot demos get usable=False with a red `trainable` check; the fan-in leaves out exactly the
demos whose current verdict is not usable; a folder registration refuses after it was processed (an id clash)
leaves the training chunks at the next fan-in, and its current verdict says why."""

import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import dagster as dg  # noqa: E402
import pandas as pd  # noqa: E402
import pytest  # noqa: E402

from assets_defs import sample  # noqa: E402
from instance_helpers import run_main_job  # noqa: E402
from pipeline.geometry import synthetic_rig as syn  # noqa: E402
from pipeline.io.store import OutputStore  # noqa: E402
from pipeline.learning.dataset import DemoOutputs, assemble_task_chunks, task_manifest  # noqa: E402
from pipeline.learning.learning_config import ChunkConfig  # noqa: E402
from pipeline.quality import TRAINABLE  # noqa: E402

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
    from pipeline.learning.dataset import current_task_verdicts

    cfg = ChunkConfig(horizon=4, n_obs_steps=1, n_action_steps=2)
    demos = [_demo("r-0", "robot", 12, True), _demo("h-0", "human", 12, True), _demo("h-novideo", "human", 12, False)]
    current = {d.demo: d.verdict for d in current_task_verdicts(sample.TASK, demos)}
    assert not current["h-novideo"]["usable"]
    assert current["h-novideo"]["reason"] == ("no object state (no video) while other demos of task push_plate have "
                                              "it [demo=h-novideo, field=video]")
    task = assemble_task_chunks(sample.TASK, demos, cfg)
    assert task.excluded == {"h-novideo": current["h-novideo"]["reason"]}
    assert task.object_columns == ["obj_plate_x", "obj_plate_y", "obj_plate_z"] and sorted(task.demos) == ["h-0", "r-0"]
    # Where no demo of the task has video, a demo without video is trained on (without object state).
    alone = assemble_task_chunks(sample.TASK, [_demo("r-0", "robot", 12, False), demos[2]], cfg)
    assert alone.excluded == {} and alone.object_columns == [] and sorted(alone.demos) == ["h-novideo", "r-0"]
    # Registration now, stale content and a gone folder: each an unusable current verdict with its reason.
    task = assemble_task_chunks(sample.TASK, demos[:2], cfg, current_hashes={"r-0": "changed"},
                                refused={"h-0": "demo id is also used by a robot demo [demo=h-0, field=demo_id]"})
    assert "stale" in task.excluded["r-0"] and "field=raw_hash" in task.excluded["r-0"]
    assert task.excluded["h-0"].startswith("registration: the raw folder is refused now: demo id is also used")
    assert task.chunks is None
    gone = assemble_task_chunks(sample.TASK, demos[:1], cfg, current_hashes={})
    assert gone.excluded["r-0"].startswith("registration: the raw folder is gone")
