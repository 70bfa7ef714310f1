"""Helpers shared by the stage assets."""

from __future__ import annotations

import contextlib
import hashlib
import warnings
from pathlib import Path
from typing import Iterator

import dagster as dg

from assets_defs.hashing import content_hash

from pipeline.errors import DataError

ALL_SESSIONS = dg.AllPartitionMapping()
# Output(data_version=...) is "beta" in Dagster 1.13; it is the documented way to state a version.
warnings.filterwarnings("ignore", message=r".*`data_version`.*", category=Warning)


@contextlib.contextmanager
def data_errors_as_failures() -> Iterator[None]:
    """Turn a DataError into a step Failure whose message and metadata name the file and field."""
    try:
        yield
    except DataError as exc:
        meta = {k: v for k, v in {"file": exc.path, "field": exc.field, "demo": exc.demo}.items() if v}
        raise dg.Failure(description=str(exc), metadata=meta, allow_retries=False) from exc


def check_result(name: str, passed: bool, blocking_severity: bool = True, **metadata) -> dg.AssetCheckResult:
    return dg.AssetCheckResult(
        check_name=name, passed=bool(passed),
        severity=dg.AssetCheckSeverity.ERROR if blocking_severity else dg.AssetCheckSeverity.WARN,
        metadata=metadata)


def raw_data_version(context: dg.AssetExecutionContext, folder: Path, *extra: str) -> dg.DataVersion:
    """Data version of an asset computed straight from a raw folder: hash(code version, folder content, extra).

    Dagster does not fold the observed versions of a *partitioned* source asset into its
    downstream data versions, so the per-demo root assets state theirs explicitly; everything
    downstream then gets new versions exactly when the raw bytes or the code change.
    """
    code = context.assets_def.code_versions_by_key[context.asset_key] or ""
    digest = hashlib.sha256("\0".join([code, content_hash(folder), *extra]).encode()).hexdigest()
    return dg.DataVersion(digest[:32])
