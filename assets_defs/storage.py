"""Output storage on UPath: Parquet/JSON IO manager with atomic writes, and the output store resource.

Layout under `base_path` (local folder or any fsspec URL):
    <asset>/<partition>.parquet | .json     partitioned assets, one file per partition
    <asset>.parquet | .json                 unpartitioned assets
Every write goes to a hidden temp file in the same folder and is renamed into place, so a
failed step leaves either the previous complete file or nothing. pyarrow datasets skip the
hidden temp names.
"""

from __future__ import annotations

import json
import os
import uuid
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

import dagster as dg
import pandas as pd
import pyarrow as pa
import pyarrow.dataset as pads
import pyarrow.parquet as pq
from upath import UPath

from assets_defs.paths import default_outputs_root, default_raw_root

_LOCAL_PROTOCOLS = ("", "file", "local")


def _is_local(path: UPath) -> bool:
    return getattr(path, "protocol", "") in _LOCAL_PROTOCOLS


def atomic_write(path: UPath, write: Callable[[Any], None]) -> None:
    """Call `write(fh)` on a temp file next to `path`, then rename it onto `path`."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    try:
        with tmp.open("wb") as fh:
            write(fh)
        if _is_local(path):
            os.replace(tmp.path, path.path)
        else:  # object stores: copy-then-delete is the best rename they offer
            tmp.rename(path)
    finally:
        if tmp.exists():
            tmp.unlink()


def table_metadata(table: pa.Table, uri: str, partitioned: bool) -> dict[str, Any]:
    schema = dg.TableSchema(columns=[dg.TableColumn(f.name, str(f.type)) for f in table.schema])
    meta: dict[str, Any] = {
        "dagster/uri": dg.MetadataValue.path(uri),
        "dagster/row_count": table.num_rows,
        "dagster/column_schema": schema,
    }
    if partitioned:
        meta["dagster/partition_row_count"] = table.num_rows
    return meta


def _to_table(obj: pd.DataFrame | pa.Table) -> pa.Table:
    if isinstance(obj, pa.Table):
        return obj
    return pa.Table.from_pandas(obj, preserve_index=False)


class OutputStore(dg.ConfigurableResource):
    """Paths of stored outputs, and lazy pyarrow datasets over partitioned ones."""

    base_path: str = default_outputs_root()

    def root(self) -> UPath:
        return UPath(self.base_path)

    def asset_path(self, asset: str | dg.AssetKey, partition: str | None, suffix: str) -> UPath:
        parts = asset.path if isinstance(asset, dg.AssetKey) else [asset]
        if partition is None:
            return self.root().joinpath(*parts[:-1], f"{parts[-1]}{suffix}")
        return self.root().joinpath(*parts, f"{partition}{suffix}")

    def existing_partitions(self, asset: str, partitions: Iterable[str], suffix: str = ".parquet") -> list[str]:
        return [p for p in partitions if self.asset_path(asset, p, suffix).exists()]

    def dataset(self, asset: str, partitions: Iterable[str]) -> pads.Dataset | None:
        """Lazy dataset over the stored partitions of `asset` that are in `partitions`."""
        files = [self.asset_path(asset, p, ".parquet") for p in self.existing_partitions(asset, partitions)]
        if not files:
            return None
        fs = files[0].fs
        return pads.dataset([f.path for f in files], format="parquet", filesystem=fs)

    def read_json(self, asset: str, partition: str | None) -> dict:
        path = self.asset_path(asset, partition, ".json")
        if not path.exists():
            raise FileNotFoundError(f"{asset} has no stored output for partition {partition!r} at {path}")
        return json.loads(path.read_text())

    def write_artifact(self, name: str, data: bytes) -> UPath:
        """Side artifact (a plot, a report page) under <base>/artifacts/, written atomically."""
        path = self.root().joinpath("artifacts", name)
        atomic_write(path, lambda fh: fh.write(data))
        return path


class RawData(dg.ConfigurableResource):
    """Where the raw tree lives (docs/data-format.md)."""

    root: str = default_raw_root()

    def path(self) -> Path:
        return Path(self.root)


class ParquetJsonIOManager(dg.ConfigurableIOManager):
    """DataFrames / Arrow tables -> Parquet, dicts -> JSON, on UPath, with atomic writes.

    Records dagster/uri, dagster/row_count and dagster/column_schema on every Parquet output.
    """

    base_path: str = default_outputs_root()

    def _store(self) -> OutputStore:
        return OutputStore(base_path=self.base_path)

    @staticmethod
    def _partition(context: dg.OutputContext | dg.InputContext) -> str | None:
        return context.asset_partition_key if context.has_asset_partitions else None

    def handle_output(self, context: dg.OutputContext, obj: Any) -> None:
        partition = self._partition(context)
        if isinstance(obj, (pd.DataFrame, pa.Table)):
            table = _to_table(obj)
            path = self._store().asset_path(context.asset_key, partition, ".parquet")
            atomic_write(path, lambda fh: pq.write_table(table, fh))
            context.add_output_metadata(table_metadata(table, str(path), partition is not None))
        elif isinstance(obj, Mapping):
            path = self._store().asset_path(context.asset_key, partition, ".json")
            text = json.dumps(obj, indent=2, default=_json_default).encode()
            atomic_write(path, lambda fh: fh.write(text))
            context.add_output_metadata({"dagster/uri": dg.MetadataValue.path(str(path)),
                                         "keys": dg.MetadataValue.json(sorted(map(str, obj))[:50])})
        else:
            raise TypeError(f"{context.asset_key.to_user_string()}: cannot store {type(obj).__name__}; "
                            "return a DataFrame, an Arrow table or a dict")

    def load_input(self, context: dg.InputContext) -> Any:
        partition = self._partition(context)
        store = self._store()
        parquet = store.asset_path(context.asset_key, partition, ".parquet")
        if parquet.exists():
            with parquet.open("rb") as fh:
                return pq.read_table(fh).to_pandas()
        path = store.asset_path(context.asset_key, partition, ".json")
        if path.exists():
            return json.loads(path.read_text())
        raise FileNotFoundError(f"no stored output for {context.asset_key.to_user_string()} "
                                f"partition {partition!r} under {self.base_path}")


def _json_default(value: Any) -> Any:
    import numpy as np

    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serializable: {type(value).__name__}")
