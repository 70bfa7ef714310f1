"""Helpers shared by the stage assets."""

from __future__ import annotations

import contextlib
from typing import Iterator

import dagster as dg

from pipeline.errors import DataError

ALL_SESSIONS = dg.AllPartitionMapping()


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
