"""The output store: every stage's result under one root (a local folder or any fsspec URL), one layout.

    <root>/<asset>/<partition>.parquet | .json     per-demo and per-task outputs
    <root>/<asset>/<partition>/config.json, model.pt   model artifacts (pipeline.learning.artifact)
    <root>/<asset>.parquet | .json                  unpartitioned outputs
    <root>/artifacts/...                            plots and report pages

The asset graph's IO managers and the bench write through this class, so the bench's per-demo cache *is*
an output store: the fan-in reads both the same way. Every write is atomic (`atomic_write`): on a local
folder a hidden temp file renamed into place (pyarrow datasets skip the hidden names), on an object store one
whole-object upload.
"""

from __future__ import annotations

import io
import json
import os
import uuid
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import pandas as pd
import pyarrow as pa
import pyarrow.dataset as pads
import pyarrow.parquet as pq
from upath import UPath

from pipeline.io.atomic import json_default

_LOCAL_PROTOCOLS = ("", "file", "local")


def is_local(path: UPath) -> bool:
    return getattr(path, "protocol", "") in _LOCAL_PROTOCOLS


def atomic_write(path: UPath | Path, write: Callable[[Any], None]) -> None:
    """Call `write(fh)` and make the result appear at `path` whole or not at all.

    Local folders: write a hidden temp file next to `path`, then rename it over `path` (POSIX rename is atomic).
    Object stores: write into memory, then upload the whole object in one request (`fs.pipe_file`: one PUT, or
    one multipart upload for a big object, which S3 makes visible only when it completes), so a reader gets
    the old object or the new one, and a writer that fails or is killed leaves neither a partial object nor
    a temp object behind. Objects are held in memory once while they are written.
    """
    path = UPath(path)
    if not is_local(path):
        buffer = io.BytesIO()
        write(buffer)
        path.fs.pipe_file(path.path, buffer.getvalue())
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    try:
        with tmp.open("wb") as fh:
            write(fh)
        os.replace(tmp.path, path.path)
    finally:
        if tmp.exists():
            tmp.unlink()


def to_arrow(obj: pd.DataFrame | pa.Table) -> pa.Table:
    return obj if isinstance(obj, pa.Table) else pa.Table.from_pandas(obj, preserve_index=False)


class OutputStore:
    def __init__(self, root: str | Path | UPath) -> None:
        self.root = UPath(root)

    def asset_path(self, asset: str | Sequence[str], partition: str | None, suffix: str = ".parquet") -> UPath:
        parts = [asset] if isinstance(asset, str) else list(asset)
        if partition is None:
            return self.root.joinpath(*parts[:-1], f"{parts[-1]}{suffix}")
        return self.root.joinpath(*parts, f"{partition}{suffix}")

    def folder(self, asset: str, partition: str | None = None) -> UPath:
        """<root>/<asset>[/<partition>]/: where a model artifact lives."""
        path = self.root.joinpath(asset)
        return path / partition if partition is not None else path

    def exists(self, asset: str, partition: str | None, suffix: str = ".parquet") -> bool:
        return self.asset_path(asset, partition, suffix).exists()

    def write_table(self, asset: str, partition: str | None, table: pd.DataFrame | pa.Table) -> UPath:
        arrow = to_arrow(table)
        path = self.asset_path(asset, partition, ".parquet")
        atomic_write(path, lambda fh: pq.write_table(arrow, fh))
        return path

    def read_table(self, asset: str, partition: str | None, columns: list[str] | None = None) -> pa.Table:
        path = self.asset_path(asset, partition, ".parquet")
        if not path.exists():
            raise FileNotFoundError(f"{asset} has no stored output for partition {partition!r} at {path}")
        with path.open("rb") as fh:
            return pq.read_table(fh, columns=columns)

    def read_frame(self, asset: str, partition: str | None, columns: list[str] | None = None) -> pd.DataFrame:
        return self.read_table(asset, partition, columns).to_pandas()

    def write_json(self, asset: str, partition: str | None, obj: Any) -> UPath:
        path = self.asset_path(asset, partition, ".json")
        text = json.dumps(obj, indent=2, default=json_default).encode()
        atomic_write(path, lambda fh: fh.write(text))
        return path

    def read_json(self, asset: str, partition: str | None) -> dict:
        path = self.asset_path(asset, partition, ".json")
        if not path.exists():
            raise FileNotFoundError(f"{asset} has no stored output for partition {partition!r} at {path}")
        return json.loads(path.read_text())

    def existing_partitions(self, asset: str, partitions: Iterable[str], suffix: str = ".parquet") -> list[str]:
        return [p for p in partitions if self.asset_path(asset, p, suffix).exists()]

    def dataset(self, asset: str, partitions: Iterable[str]) -> pads.Dataset | None:
        """Lazy dataset over the stored partitions of `asset` that are in `partitions`."""
        files = [self.asset_path(asset, p, ".parquet") for p in self.existing_partitions(asset, partitions)]
        if not files:
            return None
        return pads.dataset([f.path for f in files], format="parquet", filesystem=files[0].fs)

    def write_artifact(self, name: str, data: bytes) -> UPath:
        """Side artifact (a plot, a report page) under <root>/artifacts/, written atomically."""
        path = self.root.joinpath("artifacts", name)
        atomic_write(path, lambda fh: fh.write(data))
        return path
