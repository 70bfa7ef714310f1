"""The raw-data sensor and the retraining schedule."""

from __future__ import annotations

import json
from typing import Iterable, Sequence

import dagster as dg

from assets_defs.executors import per_demo_execution
from assets_defs.jobs import PER_DEMO_JOBS
from assets_defs.raw import RAW_KINDS, RawFolder, new_tasks, observation, scan_raw, tasks
from assets_defs.resources import RawData
from pipeline.errors import DataError
from pipeline.io import layout

SENSOR_INTERVAL_S = 30
SETTLE_SECONDS = 5.0  # a folder must be unchanged this long before it is picked up
RETRAIN_CRON = "0 */6 * * *"


def _calibration_ready(instance: dg.DagsterInstance, raw_root, demo_id: str, embodiment: str = "human") -> bool:
    """A demo waits until the camera rig of its calibration session exists (human keypoints and the
    object state of both embodiments need it)."""
    try:
        session = layout.read_meta(raw_root, embodiment, demo_id).calibration
    except DataError:
        return True  # let the run fail on its own partition with the real message
    if not session:
        return True
    records = instance.fetch_materializations(
        dg.AssetRecordsFilter(asset_key=dg.AssetKey("camera_rig"), asset_partitions=[session]), limit=1).records
    return bool(records)


def evaluate_raw_sensor(instance: dg.DagsterInstance, raw_root, cursor: str | None,
                        job_names: Iterable[str], settle_seconds: float) -> dg.SensorResult:
    """Add partitions, record content hashes and request runs for new or changed raw folders.

    The cursor remembers [stat fingerprint, content hash] per folder, so a tick re-hashes only
    folders whose files changed; the run_key "<kind>:<id>:<hash>" makes requests idempotent even
    if the cursor is lost.
    """
    known: dict[str, list[str]] = json.loads(cursor) if cursor else {}
    jobs = set(job_names)
    folders = scan_raw(raw_root, known, settle_seconds=settle_seconds)
    state = dict(known)
    partition_requests, events, runs = [], [], []
    task_keys = new_tasks(instance, raw_root, folders)
    if task_keys:
        partition_requests.append(tasks.build_add_request(task_keys))
    for kind in RAW_KINDS:
        existing = set(instance.get_dynamic_partitions(kind.partitions_def.name))
        mine: list[RawFolder] = [f for f in folders if f.kind is kind]
        new_keys = sorted({f.key for f in mine} - existing)
        if new_keys:
            partition_requests.append(kind.partitions_def.build_add_request(new_keys))
        for folder in mine:
            if known.get(folder.cursor_key, [None, None])[1] == folder.content_hash:
                state[folder.cursor_key] = [folder.fingerprint, folder.content_hash]
                continue
            if kind.name in ("human", "robot") and kind.job_name in jobs and \
                    not _calibration_ready(instance, raw_root, folder.key, kind.name):
                continue  # not recorded in the cursor: retried on the next tick
            events.append(observation(folder))
            state[folder.cursor_key] = [folder.fingerprint, folder.content_hash]
            if kind.job_name in jobs:
                runs.append(dg.RunRequest(job_name=kind.job_name, partition_key=folder.key,
                                          run_key=folder.run_key, run_config=per_demo_execution(),
                                          tags={"xdiff/raw_hash": folder.content_hash}))
    return dg.SensorResult(run_requests=runs, dynamic_partitions_requests=partition_requests,
                           asset_events=events, cursor=json.dumps(state, sort_keys=True))


@dg.sensor(name="raw_data_sensor", jobs=list(PER_DEMO_JOBS), minimum_interval_seconds=SENSOR_INTERVAL_S,
           description="Watches data/raw/ for new or changed demo folders.")
def raw_data_sensor(context: dg.SensorEvaluationContext, raw: RawData) -> dg.SensorResult:
    return evaluate_raw_sensor(context.instance, raw.path(), context.cursor,
                               [k.job_name for k in RAW_KINDS], SETTLE_SECONDS)


def per_demo_updates_since(instance: dg.DagsterInstance, leaf_keys: Sequence[dg.AssetKey],
                           fan_in_key: dg.AssetKey, task: str | None = None) -> tuple[int, int]:
    """(per-demo leaf materializations after the last fan-in materialization [of `task`], newest storage id)."""
    last = instance.fetch_materializations(
        dg.AssetRecordsFilter(asset_key=fan_in_key, asset_partitions=[task] if task else None), limit=1).records
    after = last[0].storage_id if last else None
    count, newest = 0, after or 0
    for key in leaf_keys:
        cursor = None
        while True:
            page = instance.fetch_materializations(
                dg.AssetRecordsFilter(asset_key=key, after_storage_id=after), limit=1000, cursor=cursor)
            count += len(page.records)
            newest = max([newest, *(r.storage_id for r in page.records)])
            if not page.has_more:
                break
            cursor = page.cursor
    return count, newest


# Per-demo outputs whose new materializations mean a task has new training data.
RETRAIN_LEAVES = [dg.AssetKey("human_verdict"), dg.AssetKey("robot_verdict")]


@dg.schedule(name="retrain_schedule", job_name="training_job", cron_schedule=RETRAIN_CRON,
             description="Retrains each task's fan-in assets when demos arrived since its last training.")
def retrain_schedule(context: dg.ScheduleEvaluationContext):
    requests = []
    for task in context.instance.get_dynamic_partitions(tasks.name):
        count, newest = per_demo_updates_since(context.instance, RETRAIN_LEAVES, dg.AssetKey("training_chunks"), task)
        if count:
            requests.append(dg.RunRequest(partition_key=task, run_key=f"retrain-{task}-after-{newest}",
                                          tags={"xdiff/new_demo_outputs": str(count)}))
    return requests or dg.SkipReason("no per-demo materializations since the last training run")
