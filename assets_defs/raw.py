"""Raw inputs under data/raw/: partition sets, external source assets and their content-hash versions.

Each raw folder (calibration session, human demo, robot demo) is one partition of an external
asset. Its data version is the content hash of the folder, reported as an AssetObservation,
so Dagster's staleness logic marks exactly the partitions downstream of a changed folder.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

import dagster as dg

from pipeline.io.folder_hash import content_hash, newest_mtime, stat_fingerprint
from pipeline.io import layout
from pipeline.errors import DataError

DATA_VERSION_TAG = "dagster/data_version"

from assets_defs.partitions import calibration_sessions, human_demos, robot_demos, tasks  # noqa: E402


@dataclass(frozen=True)
class RawKind:
    """One kind of raw folder: where it lives, its partition set, its source asset and its job."""

    name: str  # folder under data/raw/
    partitions_def: dg.DynamicPartitionsDefinition
    source_key: dg.AssetKey
    job_name: str
    list_keys: Callable[[Path], list[str]]

    def folder(self, raw_root: Path, key: str) -> Path:
        if self.name == "calibration":
            return layout.calibration_dir(raw_root, key)
        return layout.demo_dir(raw_root, self.name, key)


RAW_KINDS = (
    RawKind("calibration", calibration_sessions, dg.AssetKey("raw_calibration"), "calibration_job",
            layout.list_sessions),
    RawKind("human", human_demos, dg.AssetKey("raw_human_demo"), "human_demo_job",
            lambda root: layout.list_demos(root, "human")),
    RawKind("robot", robot_demos, dg.AssetKey("raw_robot_demo"), "robot_demo_job",
            lambda root: layout.list_demos(root, "robot")),
)
KIND_BY_NAME = {k.name: k for k in RAW_KINDS}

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
    kind: RawKind
    key: str
    fingerprint: str  # cheap stat-based fingerprint
    content_hash: str

    @property
    def cursor_key(self) -> str:
        return f"{self.kind.name}/{self.key}"

    @property
    def run_key(self) -> str:
        return f"{self.kind.name}:{self.key}:{self.content_hash}"


def scan_raw(raw_root: str | Path, known: dict[str, list[str]] | None = None,
             settle_seconds: float = 0.0) -> list[RawFolder]:
    """Every complete raw folder with its content hash.

    `known` maps "kind/key" to [fingerprint, hash] from an earlier scan: a folder whose stat
    fingerprint is unchanged reuses its hash instead of re-reading every byte. Folders written
    to within the last `settle_seconds` are skipped (they may still be being copied in).
    """
    raw_root = Path(raw_root)
    known = known or {}
    now = time.time()
    found = []
    for kind in RAW_KINDS:
        for key in kind.list_keys(raw_root):
            folder = kind.folder(raw_root, key)
            if settle_seconds and now - newest_mtime(folder) < settle_seconds:
                continue
            fingerprint = stat_fingerprint(folder)
            previous = known.get(f"{kind.name}/{key}")
            digest = previous[1] if previous and previous[0] == fingerprint else content_hash(folder)
            found.append(RawFolder(kind, key, fingerprint, digest))
    return found


def demo_task(raw_root: str | Path, folder: RawFolder) -> str | None:
    """The task named in a demo's meta.json (None for calibration sessions or unreadable metadata)."""
    if folder.kind.name == "calibration":
        return None
    try:
        return layout.read_meta(raw_root, folder.kind.name, folder.key).task
    except DataError:
        return None  # the demo's own run reports the problem


def new_tasks(instance: dg.DagsterInstance, raw_root: str | Path, folders: Iterable[RawFolder]) -> list[str]:
    found = {t for f in folders if (t := demo_task(raw_root, f))}
    return sorted(found - set(instance.get_dynamic_partitions(tasks.name)))


def observation(folder: RawFolder) -> dg.AssetObservation:
    return dg.AssetObservation(
        asset_key=folder.kind.source_key,
        partition=folder.key,
        tags={DATA_VERSION_TAG: folder.content_hash},
        metadata={"content_hash": folder.content_hash},
    )


def latest_observed_versions(instance: dg.DagsterInstance, kind: RawKind) -> dict[str, str]:
    """Partition key -> last recorded content hash of that raw folder."""
    out = {}
    for key in instance.get_dynamic_partitions(kind.partitions_def.name):
        record = instance.get_latest_data_version_record(kind.source_key, True, key)
        if record is not None and record.event_log_entry.tags:
            version = record.event_log_entry.tags.get(DATA_VERSION_TAG)
            if version:
                out[key] = version
    return out


def register_raw(instance: dg.DagsterInstance, folders: Iterable[RawFolder],
                 raw_root: str | Path | None = None) -> list[RawFolder]:
    """Add missing partitions and record new content hashes directly on `instance`.

    Used by `run.materialize_all` (outside a sensor). Returns the folders that were new or changed.
    """
    changed = []
    folders = list(folders)
    if raw_root is not None and (task_keys := new_tasks(instance, raw_root, folders)):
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
