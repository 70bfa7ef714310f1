"""The raw-data sensor and the retraining schedule."""

from __future__ import annotations

import json
from typing import Callable, Iterable, Sequence

import dagster as dg

from assets_defs.executors import per_demo_execution
from assets_defs.jobs import PER_DEMO_JOBS
from assets_defs.raw import RAW_KINDS, RawFolder, latest_observed_versions, new_tasks, observation, \
    observed_demo_tasks, scan_raw, tasks
from assets_defs.resources import RawData
from pipeline.errors import DataError
from pipeline.io import layout

SENSOR_INTERVAL_S = 30
SETTLE_SECONDS = 5.0  # a folder must be unchanged this long before it is picked up
RETRAIN_CRON = "0 */6 * * *"
RUN_KEY_TAG = "dagster/run_key"  # the sensor's run key; the main job tags its per-folder runs with the same key
RAW_HASH_TAG = "xdiff/raw_hash"
# What a requested run does, in words ("retrain push_plate", "refresh manifest pan_on_plate", "process human demo
# push_plate-human-0003"): the tick preview's "Preview run config and tags" and the run's page show it.
DOES_TAG = "xdiff/does"


def _calibration_ready(instance: dg.DagsterInstance, folder: RawFolder) -> bool:
    """A demo waits until the camera rig of its calibration session exists (human keypoints and the
    object state of both embodiments need it)."""
    if not folder.calibration:
        return True
    records = instance.fetch_materializations(
        dg.AssetRecordsFilter(asset_key=dg.AssetKey("camera_rig"), asset_partitions=[folder.calibration]),
        limit=1).records
    return bool(records)


def run_exists(instance: dg.DagsterInstance, run_key: str) -> bool:
    """Whether a run for this folder content was already launched, by the sensor or by the main job."""
    return bool(instance.get_run_records(dg.RunsFilter(tags={RUN_KEY_TAG: run_key}), limit=1))


def evaluate_raw_sensor(instance: dg.DagsterInstance, raw_root, cursor: str | None,
                        job_names: Iterable[str], settle_seconds: float,
                        log: Callable[[str], None] | None = None) -> dg.SensorResult:
    """Add partitions, record content hashes and request runs for new or changed raw folders.

    The cursor remembers [stat fingerprint, content hash] per folder, so a tick re-hashes only
    folders whose files changed. A folder's content that already has a run with its run key
    "<kind>:<id>:<hash>" (launched by this sensor or by the main job) is not requested again, so a
    sensor switched on after `make demo` requests nothing until a folder changes. A folder refused by
    registration is logged with its reason (once per reason, through the cursor) and never stops the others.
    """
    state: dict = json.loads(cursor) if cursor else {}
    known: dict[str, list[str]] = {k: v for k, v in state.items() if not k.startswith("!")}
    logged_problems = set(state.get("!problems", []))
    jobs = set(job_names)
    tree = scan_raw(raw_root, known, settle_seconds=settle_seconds)
    new_state: dict = dict(known)
    problems_now = []
    for line in tree.problem_lines():
        problems_now.append(line)
        if log is not None and line not in logged_problems:
            log(f"raw folder refused: {line}")
    partition_requests, events, runs = [], [], []
    task_keys = new_tasks(instance, tree.folders)
    if task_keys:
        partition_requests.append(tasks.build_add_request(task_keys))
    for kind in RAW_KINDS:
        existing = set(instance.get_dynamic_partitions(kind.partitions_def.name))
        mine: list[RawFolder] = [f for f in tree.folders if f.kind is kind]
        new_keys = sorted({f.key for f in mine} - existing)
        if new_keys:
            partition_requests.append(kind.partitions_def.build_add_request(new_keys))
        observed = None
        for folder in mine:
            if known.get(folder.cursor_key, [None, None])[1] == folder.content_hash:
                new_state[folder.cursor_key] = [folder.fingerprint, folder.content_hash]
                continue
            if kind.name in ("human", "robot") and kind.job_name in jobs and not _calibration_ready(instance, folder):
                continue  # not recorded in the cursor: retried on the next tick
            if observed is None:
                observed = latest_observed_versions(instance, kind)
            if observed.get(folder.key) != folder.content_hash:
                events.append(observation(folder))
            new_state[folder.cursor_key] = [folder.fingerprint, folder.content_hash]
            if kind.job_name in jobs and not run_exists(instance, folder.run_key):
                changed = "new" if folder.cursor_key not in known else "changed"
                runs.append(dg.RunRequest(job_name=kind.job_name, partition_key=folder.key,
                                          run_key=folder.run_key, run_config=per_demo_execution(),
                                          tags={RAW_HASH_TAG: folder.content_hash,
                                                DOES_TAG: f"process {changed} {_folder_noun(kind.name)} {folder.key}"}))
    if problems_now:
        new_state["!problems"] = sorted(problems_now)
    return dg.SensorResult(run_requests=runs, dynamic_partitions_requests=partition_requests,
                           asset_events=events, cursor=json.dumps(new_state, sort_keys=True))


def _folder_noun(kind: str) -> str:
    return {"calibration": "calibration session", "human": "human demo", "robot": "robot demo"}.get(kind, kind)


@dg.sensor(name="raw_data_sensor", jobs=list(PER_DEMO_JOBS), minimum_interval_seconds=SENSOR_INTERVAL_S,
           description="Watches data/raw/ for new or changed demo folders.")
def raw_data_sensor(context: dg.SensorEvaluationContext, raw: RawData) -> dg.SensorResult:
    return evaluate_raw_sensor(context.instance, raw.path(), context.cursor,
                               [k.job_name for k in RAW_KINDS], SETTLE_SECONDS, log=context.log.warning)


def per_demo_updates_since(instance: dg.DagsterInstance, leaf_keys: Sequence[dg.AssetKey],
                           fan_in_key: dg.AssetKey, task: str | None = None,
                           demos: Sequence[str] | None = None) -> tuple[int, int]:
    """(per-demo leaf materializations [of `demos`] after the last fan-in materialization [of `task`],
    newest storage id)."""
    last = instance.fetch_materializations(
        dg.AssetRecordsFilter(asset_key=fan_in_key, asset_partitions=[task] if task else None), limit=1).records
    after = last[0].storage_id if last else None
    count, newest = 0, after or 0
    if demos is not None and not demos:
        return count, newest
    for key in leaf_keys:
        cursor = None
        while True:
            page = instance.fetch_materializations(
                dg.AssetRecordsFilter(asset_key=key, after_storage_id=after,
                                      asset_partitions=list(demos) if demos is not None else None),
                limit=1000, cursor=cursor)
            count += len(page.records)
            newest = max([newest, *(r.storage_id for r in page.records)])
            if not page.has_more:
                break
            cursor = page.cursor
    return count, newest


def demos_by_task(instance: dg.DagsterInstance, raw_root=None) -> dict[str, list[str]]:
    """Task -> its demo ids: from each demo's registration (the task on its observation), else its meta.json."""
    found = observed_demo_tasks(instance)
    for kind in RAW_KINDS[1:]:
        for demo in instance.get_dynamic_partitions(kind.partitions_def.name):
            if demo in found or raw_root is None:
                continue
            try:
                found[demo] = layout.read_meta(raw_root, kind.name, demo).task
            except (DataError, OSError):
                continue  # refused by registration; its problem is reported there
    out: dict[str, list[str]] = {}
    for demo, task in sorted(found.items()):
        out.setdefault(task, []).append(demo)
    return out


# Per-demo outputs whose new materializations mean a task has new training data.
RETRAIN_LEAVES = [dg.AssetKey("human_verdict"), dg.AssetKey("robot_verdict")]
# Each task's demo manifest, the root of its fan-in (assets_defs/stages/training.py).
MANIFEST_KEY = dg.AssetKey("task_demos")


def retrain_requests(instance: dg.DagsterInstance, raw_root=None) -> list[dg.RunRequest]:
    """One training run per task whose own demos got new verdicts since that task's last fan-in; for every other
    task whose manifest (task_demos) predates some demo's new verdict, a run of that manifest alone (a second,
    no data is read but verdict rows and digests), which leaves its data version, and so its fan-in, as it was."""
    by_task = demos_by_task(instance, raw_root)
    requests = []
    for task in instance.get_dynamic_partitions(tasks.name):
        count, newest = per_demo_updates_since(instance, RETRAIN_LEAVES, dg.AssetKey("training_chunks"), task,
                                               by_task.get(task, []))
        if count:
            requests.append(dg.RunRequest(partition_key=task, run_key=f"retrain-{task}-after-{newest}",
                                          tags={"xdiff/new_demo_outputs": str(count),
                                                DOES_TAG: f"retrain {task} ({count} new demo output(s))"}))
            continue
        others, newest = per_demo_updates_since(instance, RETRAIN_LEAVES, MANIFEST_KEY, task)
        if others:
            requests.append(dg.RunRequest(partition_key=task, run_key=f"manifest-{task}-after-{newest}",
                                          asset_selection=[MANIFEST_KEY],
                                          tags={"xdiff/new_demo_outputs": "0",
                                                DOES_TAG: f"refresh manifest {task} (no new demos of its own; "
                                                          "its training stays as it is)"}))
    return requests


@dg.schedule(name="retrain_schedule", job_name="training_job", cron_schedule=RETRAIN_CRON,
             description="Retrains a task's fan-in assets when that task's demos got new outputs since its last "
                         "training (other tasks' demos do not count).")
def retrain_schedule(context: dg.ScheduleEvaluationContext, raw: RawData):
    return retrain_requests(context.instance, raw.path()) or \
        dg.SkipReason("no new per-demo materializations of any task's demos since its last training run")
