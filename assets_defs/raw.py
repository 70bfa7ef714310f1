"""Raw inputs under data/raw/: partition sets, external source assets and their content-hash versions.

Each raw folder (calibration session, human demo, robot demo) is one partition of an external
asset. Its data version is the content hash of the folder, reported as an AssetObservation,
so Dagster's staleness logic marks exactly the partitions downstream of a changed folder.

Registration is per folder (pipeline.io.registry.scan_raw_tree): a folder that is unsafe, unreadable or
promises what the tree lacks (an unknown task or calibration session, a camera without its files) becomes a
problem that names it (demo, file, field), and never stops the others. A demo folder refused after it was
processed keeps its partition; `refused_demo_tasks` names the tasks whose fan-in must leave it out.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import dagster as dg

from pipeline.io.registry import RawProblem, scan_raw_tree

DATA_VERSION_TAG = "dagster/data_version"
TASK_METADATA = "task"  # recorded on each demo's observation: the task whose fan-in the demo feeds

from assets_defs.partitions import calibration_sessions, human_demos, robot_demos, tasks  # noqa: E402


@dataclass(frozen=True)
class RawKind:
    """One kind of raw folder: where it lives, its partition set, its source asset and its job."""

    name: str  # folder under data/raw/
    partitions_def: dg.DynamicPartitionsDefinition
    source_key: dg.AssetKey
    job_name: str


RAW_KINDS = (
    RawKind("calibration", calibration_sessions, dg.AssetKey("raw_calibration"), "calibration_job"),
    RawKind("human", human_demos, dg.AssetKey("raw_human_demo"), "human_demo_job"),
    RawKind("robot", robot_demos, dg.AssetKey("raw_robot_demo"), "robot_demo_job"),
)
KIND_BY_NAME = {k.name: k for k in RAW_KINDS}
KIND_BY_JOB = {k.job_name: k for k in RAW_KINDS}

raw_source_specs = [
    dg.AssetSpec(
        kind.source_key,
        partitions_def=kind.partitions_def,
        group_name="raw",
        description=f"Raw {kind.name} folders under data/raw/{kind.name}/ (data version = content hash).",
        kinds={"folder"},
    )
    for kind in RAW_KINDS
]


@dataclass(frozen=True)
class RawFolder:
    """A raw folder that passed registration."""

    kind: RawKind
    key: str
    fingerprint: str  # cheap stat-based fingerprint
    content_hash: str
    task: str | None = None  # from meta.json (None for calibration sessions)
    calibration: str | None = None  # the session a demo names

    @property
    def cursor_key(self) -> str:
        return f"{self.kind.name}/{self.key}"

    @property
    def run_key(self) -> str:
        """The run key of the per-folder run for this content; the sensor and the main job use the same one."""
        return f"{self.kind.name}:{self.key}:{self.content_hash}"


@dataclass(frozen=True)
class RawTree:
    folders: tuple[RawFolder, ...]
    problems: tuple[RawProblem, ...]

    def problem_lines(self, include_pending: bool = False) -> list[str]:
        return [p.message for p in self.problems if include_pending or not p.pending]


def scan_raw(raw_root: str | Path, known: dict[str, list[str]] | None = None,
             settle_seconds: float = 0.0) -> RawTree:
    """Every raw folder, each validated on its own: the registered ones, and the problems of the others.

    `known` maps "kind/key" to [fingerprint, hash] from an earlier scan: a folder whose stat
    fingerprint is unchanged reuses its hash instead of re-reading every byte. Folders written
    to within the last `settle_seconds` are pending problems (they may still be being copied in).
    """
    scan = scan_raw_tree(raw_root, known=known, settle_seconds=settle_seconds)
    folders = tuple(RawFolder(KIND_BY_NAME[e.kind], e.id, e.fingerprint, e.content_hash, e.task, e.calibration)
                    for e in scan.entries)
    return RawTree(folders, tuple(scan.problems))


def new_tasks(instance: dg.DagsterInstance, folders: Iterable[RawFolder]) -> list[str]:
    found = {f.task for f in folders if f.task}
    return sorted(found - set(instance.get_dynamic_partitions(tasks.name)))


def observation(folder: RawFolder) -> dg.AssetObservation:
    metadata = {"content_hash": folder.content_hash}
    if folder.task:
        metadata[TASK_METADATA] = folder.task
    return dg.AssetObservation(
        asset_key=folder.kind.source_key,
        partition=folder.key,
        tags={DATA_VERSION_TAG: folder.content_hash},
        metadata=metadata,
    )


def _latest_observation(instance: dg.DagsterInstance, kind: RawKind, key: str):
    record = instance.get_latest_data_version_record(kind.source_key, True, key)
    return record.event_log_entry if record is not None else None


def latest_observed_versions(instance: dg.DagsterInstance, kind: RawKind) -> dict[str, str]:
    """Partition key -> last recorded content hash of that raw folder."""
    out = {}
    for key in instance.get_dynamic_partitions(kind.partitions_def.name):
        entry = _latest_observation(instance, kind, key)
        if entry is not None and entry.tags and (version := entry.tags.get(DATA_VERSION_TAG)):
            out[key] = version
    return out


def observed_demo_tasks(instance: dg.DagsterInstance) -> dict[str, str]:
    """Demo id -> task, as recorded on each demo's latest observation (what the fan-in of that task reads)."""
    out = {}
    for kind in RAW_KINDS[1:]:
        for key in instance.get_dynamic_partitions(kind.partitions_def.name):
            entry = _latest_observation(instance, kind, key)
            observed = entry.asset_observation if entry is not None else None
            task = observed.metadata.get(TASK_METADATA) if observed is not None else None
            if task is not None:
                out[key] = task.value
    return out


def refused_demo_tasks(instance: dg.DagsterInstance, tree: RawTree) -> dict[str, list[str]]:
    """Task -> its demos that were registered before (they have a partition) and that registration refuses now
    (an id clash with a later folder, say; pending folders left out). Their stored verdicts still say what they
    said, so nothing below them is unsynced; the fan-in leaves them out where it reads the verdicts
    (pipeline.quality.current_verdict), and these are the tasks whose manifest must be refreshed for it to run."""
    tasks_of = observed_demo_tasks(instance)
    partitions = {kind.name: set(instance.get_dynamic_partitions(kind.partitions_def.name)) for kind in RAW_KINDS[1:]}
    out: dict[str, list[str]] = {}
    for problem in tree.problems:
        if problem.pending or problem.demo is None or problem.demo not in partitions.get(problem.kind, ()):
            continue
        if (task := tasks_of.get(problem.demo)) is not None:
            out.setdefault(task, []).append(problem.demo)
    return {task: sorted(set(demos)) for task, demos in sorted(out.items())}


def register_raw(instance: dg.DagsterInstance, folders: Iterable[RawFolder]) -> list[RawFolder]:
    """Add missing partitions and record new content hashes directly on `instance`.

    Used by `run.materialize_all` (outside a sensor). Returns the folders that were new or changed.
    """
    changed = []
    folders = list(folders)
    if task_keys := new_tasks(instance, folders):
        instance.add_dynamic_partitions(tasks.name, task_keys)
    for kind in RAW_KINDS:
        mine = [f for f in folders if f.kind is kind]
        existing = set(instance.get_dynamic_partitions(kind.partitions_def.name))
        new_keys = [f.key for f in mine if f.key not in existing]
        if new_keys:
            instance.add_dynamic_partitions(kind.partitions_def.name, new_keys)
        versions = latest_observed_versions(instance, kind)
        for f in mine:
            if versions.get(f.key) != f.content_hash:
                instance.report_runless_asset_event(observation(f))
                changed.append(f)
    return changed
