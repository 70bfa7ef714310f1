"""The flow a lab lives in, on a CI-sized persistent instance: per-folder registration beside bad folders, the
sensor after the main job, a new demo retraining only its own task, clean-up after `kill -9`, and the main job's
console output."""

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import dagster as dg  # noqa: E402
import pytest  # noqa: E402

from assets_defs import automation  # noqa: E402
from assets_defs.definitions import defs  # noqa: E402
from assets_defs.raw import RAW_KINDS  # noqa: E402
from assets_defs.run import REPOSITORY_LABEL  # noqa: E402
from builders import sample  # noqa: E402
from pipeline.io import layout  # noqa: E402
from pipeline.learning.methods import METHOD_TABLE  # noqa: E402
from instance_helpers import FAN_IN, HUMAN_CHAIN, TINY, last_event_id, materialized_since, run_main_job  # noqa: E402,E501

REPO = Path(__file__).resolve().parent.parent
OTHER = "pan_on_plate"
OTHER_SCENE = {"pan_xy": [0.5, 0.0], "pan_yaw": 0.0}
JOBS = [k.job_name for k in RAW_KINDS]


def _human(raw, demo_id, seed, task=sample.TASK, scene=None):
    from builders import synthetic_rig as syn

    sample.write_human(raw, demo_id, syn.two_camera_rig(), seed=seed)
    if task != sample.TASK:
        meta = layout.read_meta(raw, "human", demo_id).raw
        layout.write_meta(raw, {**{k: v for k, v in meta.items() if k != "format_version"}, "task": task,
                                "scene": scene})


def _bad_folders(raw):
    """Four folders registration must refuse, each for its own reason, beside the good ones."""
    bad_meta = raw / "human" / "push_plate-human-0090"
    bad_meta.mkdir(parents=True)
    (bad_meta / "meta.json").write_bytes(b'{"demo_id": "push_plate-human-0090", "task": "\xff\xfe"}')
    (raw / "human" / "push_plate-human-0091").symlink_to(raw / "human" / sample.human_id(0))
    dangling = raw / "robot" / "push_plate-robot-0092"
    shutil.copytree(raw / "robot" / sample.robot_id(0), dangling)
    layout.write_meta(raw, {**{k: v for k, v in layout.read_meta(raw, "robot", sample.robot_id(0)).raw.items()
                               if k != "format_version"}, "demo_id": dangling.name})
    (dangling / "extra.bin").symlink_to(raw / "does-not-exist.bin")
    spaced = raw / "robot" / "push plate robot"
    shutil.copytree(raw / "robot" / sample.robot_id(1), spaced)
    return {"push_plate-human-0090": "UTF-8", "push_plate-human-0091": "symbolic link",
            "push_plate-robot-0092": "dangling", "push plate robot": "name rule"}



def _sensor(instance, world, cursor=None, log=None):
    """One evaluation of the raw sensor, and what the daemon does with its partitions and observations."""
    result = automation.evaluate_raw_sensor(instance, world / "raw", cursor, JOBS, settle_seconds=0, log=log)
    for request in result.dynamic_partitions_requests:
        instance.add_dynamic_partitions(request.partitions_def_name, list(request.partition_keys))
    for event in result.asset_events:
        instance.report_runless_asset_event(event)
    return result


@pytest.fixture(scope="module")
def baseline(tmp_path_factory):
    world = tmp_path_factory.mktemp("flow")
    raw = sample.write_tiny_raw(world / "raw", human=2, robot=2, seed=1)
    for i in range(2):
        sample.write_robot(raw, f"{OTHER}-robot-{i:04d}", seed=5 + i, task=OTHER)
        _human(raw, f"{OTHER}-human-{i:04d}", seed=6 + i, task=OTHER, scene=OTHER_SCENE)
    bad = _bad_folders(raw)
    return world, run_main_job(world), bad


@pytest.fixture
def world(baseline, tmp_path):
    copy = tmp_path / "world"
    shutil.copytree(baseline[0], copy, symlinks=True)
    link = copy / "raw" / "human" / "push_plate-human-0091"  # keep the symlinked folder pointing inside the copy
    link.unlink()
    link.symlink_to(copy / "raw" / "human" / sample.human_id(0))
    dangling = copy / "raw" / "robot" / "push_plate-robot-0092" / "extra.bin"
    dangling.unlink()
    dangling.symlink_to(copy / "raw" / "does-not-exist.bin")
    return copy


def test_bad_folders_are_reported_per_folder_and_never_stop_the_others(baseline, world):
    _, summary, bad = baseline
    assert not summary.failures, summary.table()
    for name, reason in bad.items():
        lines = [p for p in summary.problems if ascii(name) in p]
        assert len(lines) == 1 and reason in lines[0], (name, summary.problems)
        assert "REFUSED" in summary.table() and ascii(name) in summary.table()
    done = materialized_since(baseline[0], 0)
    for task in (sample.TASK, OTHER):
        assert {(a, task) for a in FAN_IN} <= done
    assert not any(p in bad for _, p in done)
    # The sensor logs each refused folder once, naming it and the reason, and goes on with the others.
    logged = []
    with dg.DagsterInstance.from_config(str(world / "home")) as instance:
        first = _sensor(instance, world, log=logged.append)
        expected = [f"raw folder refused: {p}".replace(str(baseline[0]), str(world)) for p in summary.problems]
        assert sorted(logged) == sorted(expected)
        again = []
        _sensor(instance, world, first.cursor, log=again.append)
        assert again == []


def test_sensor_after_the_main_job_requests_nothing_then_exactly_one_run_for_a_new_demo(world):
    with dg.DagsterInstance.from_config(str(world / "home")) as instance:
        # The main job's runs show under their jobs (the UI filters a job's runs by this repository label).
        for kind, count in (("human_demo_job", 4), ("robot_demo_job", 4), ("calibration_job", 1)):
            runs = instance.get_run_records(dg.RunsFilter(job_name=kind, tags={".dagster/repository": REPOSITORY_LABEL}))
            assert len(runs) == count
            assert all(r.dagster_run.tags[automation.RUN_KEY_TAG].startswith(kind.split("_")[0]) for r in runs)
        started = time.perf_counter()
        first = _sensor(instance, world)  # switched on after `make demo`: no cursor
        assert first.run_requests == [] and first.asset_events == []
        new = sample.human_id(7)
        _human(world / "raw", new, seed=77)
        second = _sensor(instance, world, first.cursor)
        assert [(r.job_name, r.partition_key) for r in second.run_requests] == [("human_demo_job", new)]
        hash_ = second.run_requests[0].tags[automation.RAW_HASH_TAG]
        assert second.run_requests[0].run_key == f"human:{new}:{hash_}"
        # A sensor with a lost cursor also requests only the new demo.
        assert [r.partition_key for r in _sensor(instance, world).run_requests] == [new]
        print(f"sensor: {len(first.run_requests)} then {len(second.run_requests)} run request(s), "
              f"{time.perf_counter() - started:.2f} s for three evaluations")


def test_a_new_demo_of_one_task_retrains_only_that_task(world):
    from dagster._core.definitions.data_version import StaleStatus

    from assets_defs.executors import per_demo_execution
    from assets_defs.run import run_config_for, stale_resolver

    before = last_event_id(world)
    new = sample.human_id(7)
    _human(world / "raw", new, seed=77)
    summary = run_main_job(world)
    assert not summary.failures, summary.table()
    assert sorted((r.partition, r.assets) for r in summary.runs if r.job == "training_job") == [
        (OTHER, ["task_demos"]), (sample.TASK, sorted(a for a in FAN_IN if a != "task_demos")),
        (sample.TASK, ["task_demos"])]
    # The other task's manifest was refreshed (same content, same data version), nothing below it ran.
    assert materialized_since(world, before) == ({(a, new) for a in HUMAN_CHAIN} | {(a, sample.TASK) for a in FAN_IN}
                                                 | {("task_demos", OTHER)})
    graph = defs.resolve_asset_graph()
    fan_in_keys = [dg.AssetKey(a) for a in FAN_IN]
    with dg.DagsterInstance.from_config(str(world / "home")) as instance:
        assert automation.retrain_requests(instance, world / "raw") == []
        resolver = stale_resolver(instance, graph)
        assert all(resolver.get_status(k, t) == StaleStatus.FRESH for k in fan_in_keys for t in (sample.TASK, OTHER))
        # A new demo of the other task, processed by its per-demo job (as the sensor would launch it): the
        # schedule asks to retrain that task, and to refresh the first task's manifest alone.
        other = f"{OTHER}-robot-0005"
        sample.write_robot(world / "raw", other, seed=55, task=OTHER)
        result = _sensor(instance, world)
        assert [r.partition_key for r in result.run_requests] == [other]
        config = {**run_config_for(world / "raw", world / "out", "ci", TINY), **per_demo_execution(True)}
        assert defs.resolve_job_def("robot_demo_job").execute_in_process(
            run_config=config, instance=instance, partition_key=other).success
        requests = automation.retrain_requests(instance, world / "raw")
        assert sorted((r.partition_key, r.tags["xdiff/new_demo_outputs"], r.asset_selection or []) for r in requests) \
            == [(OTHER, "1", []), (sample.TASK, "0", [dg.AssetKey("task_demos")])]
        # Run the manifests as those requests would: Dagster's own stale resolver (what the UI shows) then marks
        # the other task's fan-in unsynced and leaves the first task's fresh.
        training = defs.resolve_job_def("training_job")
        for task in (sample.TASK, OTHER):
            assert training.execute_in_process(run_config=run_config_for(world / "raw", world / "out", "ci", TINY),
                                               instance=instance, partition_key=task,
                                               asset_selection=[dg.AssetKey("task_demos")]).success
        resolver = stale_resolver(instance, graph)
        assert resolver.get_status(dg.AssetKey("training_chunks"), OTHER) == StaleStatus.STALE
        assert [c.dependency.asset_key for c in resolver.get_stale_causes(dg.AssetKey("training_chunks"), OTHER)] \
            == [dg.AssetKey("task_demos")]
        assert all(resolver.get_status(k, sample.TASK) == StaleStatus.FRESH for k in fan_in_keys)
        assert resolver.get_status(dg.AssetKey("task_demos"), OTHER) == StaleStatus.FRESH


def test_kill_minus_9_mid_materialization_leaves_no_started_run_and_no_temp_file(world):
    for i in (7, 8):
        _human(world / "raw", sample.human_id(i), seed=70 + i)
    stale_temp = world / "out" / "keypoints_2d" / ".push_plate-human-0007.parquet.k1ll3d.tmp"
    code = ("import sys; from assets_defs.run import materialize_all; "
            f"materialize_all(sys.argv[1] + '/raw', sys.argv[1] + '/out', sys.argv[1] + '/home', mode='in_process', "
            f"preset='ci', overrides={TINY!r}, log=lambda _: None, console_log_level='CRITICAL')")
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-c", code, str(world)], env=env, cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 180
        with dg.DagsterInstance.from_config(str(world / "home")) as instance:
            while time.time() < deadline and proc.poll() is None:
                started = instance.get_run_records(dg.RunsFilter(statuses=[dg.DagsterRunStatus.STARTED],
                                                                 job_name="human_demo_job"))
                if started:
                    break
                time.sleep(0.2)
            assert started, "the subprocess never started a per-demo run"
            time.sleep(1.0)  # mid-run: some steps done, some not
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
            stale_temp.write_bytes(b"")  # what a writer killed between write and rename leaves
            old = time.time() - 5
            os.utime(stale_temp, (old, old))
            killed = started[0].dagster_run.run_id
            assert instance.get_run_by_id(killed).status == dg.DagsterRunStatus.STARTED
    finally:
        if proc.poll() is None:
            proc.kill()
    summary = run_main_job(world)
    assert not summary.failures, summary.table()
    assert killed in summary.swept_runs and str(stale_temp) in summary.swept_temp_files
    assert not list((world / "out").rglob(".*.tmp"))
    with dg.DagsterInstance.from_config(str(world / "home")) as instance:
        assert instance.get_run_by_id(killed).status == dg.DagsterRunStatus.FAILURE
        active = instance.get_run_records(dg.RunsFilter(statuses=[dg.DagsterRunStatus.STARTED,
                                                                  dg.DagsterRunStatus.STARTING,
                                                                  dg.DagsterRunStatus.NOT_STARTED]))
        assert active == []
    assert {("human_verdict", sample.human_id(7)), ("human_verdict", sample.human_id(8))} <= \
        materialized_since(world, 0)


def test_main_job_console_names_a_blocked_demo_in_one_line_without_a_stack_trace(world):
    bad = sample.human_id(5)
    _human(world / "raw", bad, seed=55)
    path = world / "raw" / "human" / bad / "cam1" / "keypoints.jsonl"
    records = [json.loads(line) for line in path.read_text().splitlines()]
    for record in records:  # cam1 sees the hand in 1 frame of 3
        if record["frame"] % 3:
            record["hands"] = []
    path.write_text("".join(json.dumps(r) + "\n" for r in records))
    (world / "dagster_home").symlink_to(world / "home")
    (world / "outputs").symlink_to(world / "out")
    overrides = [arg for key, value in TINY.items() for arg in ("--set", f"{key}={value}")]
    out = subprocess.run([sys.executable, "-m", "assets_defs.main_job", "--data", str(world), "--no-sample",
                          "--preset", "ci", "--mode", "in_process", *overrides],
                         env={**os.environ, "PYTHONPATH": str(REPO)}, cwd=REPO, capture_output=True, text=True,
                         timeout=280)
    console = out.stdout + out.stderr
    assert out.returncode == 0, console
    assert "Traceback" not in console and "DagsterAssetCheckFailedError" not in console
    assert "Attaching a spec with an empty prefix" not in console
    assert " - DEBUG - " not in console and "STEP_START" not in console
    line = next(l for l in console.splitlines() if f"excluded {bad}:" in l)
    assert "keypoint_coverage" in line and "cam1" in line
    assert f"{sample.TASK}: kept" in console and "policy final loss:" in console and "make ui" in console
    log = (world / "main_job.log").read_text()
    assert "STEP_START" in log and "human_demo_job" in log


def test_main_job_runs_carry_the_code_location_origin_and_say_what_they_do(baseline):
    from dagster._core.storage.tags import CODE_LOCATION_TAG

    from assets_defs.run import CODE_LOCATION, ENTRY_TAG

    with dg.DagsterInstance.from_config(str(baseline[0] / "home")) as instance:
        runs = [r.dagster_run for r in instance.get_run_records(dg.RunsFilter(tags={ENTRY_TAG: "materialize_all"}))]
        assert len(runs) >= 12
        does = {}
        for run in runs:
            # What the UI's Overview timeline groups runs by: the code location and repository of `make ui`.
            origin = run.remote_job_origin
            assert origin is not None, run.job_name
            assert origin.location_name == CODE_LOCATION and origin.repository_origin.repository_name == \
                "__repository__" and origin.job_name == run.job_name
            assert run.tags[CODE_LOCATION_TAG] == CODE_LOCATION
            assert run.job_code_origin is not None  # still reconstructable in step processes
            does[(run.job_name, run.tags.get("dagster/partition"), tuple(sorted(a.to_user_string()
                                                                              for a in run.asset_selection or ())))] \
                = run.tags[automation.DOES_TAG]
    assert does[("human_demo_job", sample.human_id(0), tuple(sorted(HUMAN_CHAIN)))] == \
        f"process human demo {sample.human_id(0)}"
    assert does[("training_job", sample.TASK, ("task_demos",))] == f"refresh manifest {sample.TASK}"
    retrain = does[("training_job", sample.TASK, tuple(sorted(a for a in FAN_IN if a != "task_demos")))]
    assert retrain.startswith(f"retrain {sample.TASK}: ") and retrain.endswith(" and 8 policies"), retrain
    assert any(v.startswith("process robot demo ") for v in does.values())
    assert any(v.startswith("process calibration session ") for v in does.values())


def test_training_progress_names_policy_step_and_time_left(world, monkeypatch):
    import io

    from assets_defs import run as run_module
    from assets_defs.main_job import PhaseBars
    from assets_defs.run import materialize_all

    monkeypatch.setattr(run_module, "PROGRESS_INTERVAL_S", 0.2)
    statuses, console = [], io.StringIO()
    bars = PhaseBars(stream=console, every_s=0.0)

    def progress(status):
        statuses.append(status)
        bars(status)

    # A new policy budget stales every policy of both tasks and nothing else: one training run per task.
    summary = materialize_all(world / "raw", world / "out", world / "home", mode="in_process", preset="ci",
                              overrides={**TINY, "policy.num_steps": 6}, log=lambda _: None, progress=progress)
    assert not summary.failures, summary.table()
    training = [s for s in statuses if s.phase == "training"]
    assert training and training[0].done == 0 and training[-1].done == training[-1].total == 2
    # The low-dim policies at 6 steps, per task (the image policy's budget is a key of its own).
    lowdim = [spec.asset for spec in METHOD_TABLE.values() if spec.state_kind != "image"]
    assert sorted((r.partition, tuple(r.assets)) for r in summary.runs) == \
        [(task, tuple(sorted(lowdim))) for task in sorted((OTHER, sample.TASK))]
    assert training[0].steps_total == 2 * len(lowdim) * 6
    mid = [s for s in training if s.done < s.total and any(" step " in r for r in s.running)]
    assert mid, [s.running for s in training]
    assert any(re.search(r"^(push_plate|pan_on_plate) policy_\w+ step [1-6]/6$", r) for s in mid for r in s.running)
    assert any(s.seconds_left is not None and s.seconds_left > 0 for s in mid)
    assert all(0 <= s.steps_done <= s.steps_total for s in training)
    assert [s.steps_done for s in training] == sorted(s.steps_done for s in training)  # never goes back
    lines = [l for l in console.getvalue().splitlines() if l.strip().startswith("training")]
    assert any(re.search(r"policy steps \d+/\d+ .*about .* left .*now: \S+ policy_\w+ step \d+/6", l) for l in lines), \
        lines
    assert "2/2 runs" in lines[-1] and "left" not in lines[-1]
