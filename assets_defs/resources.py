"""Resources: where raw data and outputs live, the run's config (a preset plus overrides), and the IO
managers, which only call pipeline.io.store and the model artifacts' save/load."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Mapping

import dagster as dg
import pandas as pd
import pyarrow as pa

from pipeline.config import RunConfig, load_config
from pipeline.io.store import OutputStore, to_arrow
from pipeline.learning.classifier import ClassifierResult
from pipeline.learning.policy import DiffusionPolicy

REPO_ROOT = Path(__file__).resolve().parent.parent
# The config the definitions are built for: every asset's code_version is its stage version under it
# (pipeline.config.asset_version), so `XDIFF_PRESET=paper make ui` or XDIFF_OVERRIDES='{"policy.num_steps": 500}'
# shows exactly the stages that read a changed key as unsynced in the UI. Runs default to the same config.
PRESET = os.environ.get("XDIFF_PRESET", "main_job")


def _env_overrides() -> dict[str, Any]:
    text = os.environ.get("XDIFF_OVERRIDES", "").strip()
    if not text:
        return {}
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"XDIFF_OVERRIDES is not JSON ({exc}); expected e.g. '{{\"policy.num_steps\": 500}}'") from None
    if not isinstance(value, dict):
        raise ValueError("XDIFF_OVERRIDES must be a JSON object of dotted config keys, e.g. '{\"policy.num_steps\": 500}'")
    return value


OVERRIDES = _env_overrides()
DEFINITIONS_CONFIG = load_config(PRESET, OVERRIDES)  # fails the definitions' import loudly on an unknown key


def default_raw_root() -> str:
    return os.environ.get("XDIFF_RAW_ROOT", str(REPO_ROOT / "data" / "raw"))


def default_outputs_root() -> str:
    return os.environ.get("XDIFF_OUTPUTS_ROOT", str(REPO_ROOT / "data" / "outputs"))


class RawData(dg.ConfigurableResource):
    """Where the raw tree lives (docs/data-format.md)."""

    root: str = default_raw_root()

    def path(self) -> Path:
        return Path(self.root)


class Store(dg.ConfigurableResource):
    """The output store (pipeline.io.store.OutputStore) the assets read side inputs from."""

    base_path: str = default_outputs_root()

    def get(self) -> OutputStore:
        return OutputStore(self.base_path)


class Settings(dg.ConfigurableResource):
    """The run's pipeline.config.RunConfig: a named preset plus dotted overrides ({"policy.num_steps": 500})."""

    preset: str = PRESET
    overrides: dict[str, Any] = OVERRIDES

    def config(self) -> RunConfig:
        return load_config(self.preset, self.overrides)


def _partition(context: dg.OutputContext | dg.InputContext) -> str | None:
    return context.asset_partition_key if context.has_asset_partitions else None


def _asset_name(key: dg.AssetKey) -> list[str]:
    return list(key.path)


class ParquetJsonIOManager(dg.ConfigurableIOManager):
    """DataFrames / Arrow tables -> Parquet, dicts -> JSON, written atomically through the output store."""

    base_path: str = default_outputs_root()

    def handle_output(self, context: dg.OutputContext, obj: Any) -> None:
        store, partition, asset = OutputStore(self.base_path), _partition(context), _asset_name(context.asset_key)
        if isinstance(obj, (pd.DataFrame, pa.Table)):
            table = to_arrow(obj)
            path = store.write_table(asset, partition, table)
            schema = dg.TableSchema(columns=[dg.TableColumn(f.name, str(f.type)) for f in table.schema])
            context.add_output_metadata({"dagster/uri": dg.MetadataValue.path(str(path)),
                                         "dagster/row_count": table.num_rows, "dagster/column_schema": schema})
        elif isinstance(obj, Mapping):
            path = store.write_json(asset, partition, obj)
            context.add_output_metadata({"dagster/uri": dg.MetadataValue.path(str(path))})
        else:
            raise TypeError(f"{context.asset_key.to_user_string()}: cannot store {type(obj).__name__}; "
                            "return a DataFrame, an Arrow table or a dict")

    def load_input(self, context: dg.InputContext) -> Any:
        store, partition, asset = OutputStore(self.base_path), _partition(context), _asset_name(context.asset_key)
        if store.exists(asset, partition, ".parquet"):
            return store.read_frame(asset, partition)
        return store.read_json(asset, partition)


class ModelIOManager(dg.ConfigurableIOManager):
    """Model artifacts (a DiffusionPolicy or ClassifierResult; anything with save(folder, ...)/load(folder)) under
    <base>/<asset>/<partition>/{config.json, model.pt}; inputs load back through the class named by the output."""

    base_path: str = default_outputs_root()

    def folder(self, asset: str, partition: str | None):
        return OutputStore(self.base_path).folder(asset, partition)

    def handle_output(self, context: dg.OutputContext, obj: Any) -> None:
        folder = self.folder(context.asset_key.to_user_string(), _partition(context))
        obj.save(folder)
        context.add_output_metadata({"dagster/uri": dg.MetadataValue.path(str(folder))})

    def load_input(self, context: dg.InputContext) -> Any:
        folder = self.folder(context.asset_key.to_user_string(), _partition(context))
        cls = ClassifierResult if context.asset_key.to_user_string() == "kstar_classifier" else DiffusionPolicy
        return cls.load(folder)


def resources(raw_root: str | None = None, outputs_root: str | None = None) -> dict[str, Any]:
    raw, out = raw_root or default_raw_root(), outputs_root or default_outputs_root()
    return {"raw": RawData(root=raw), "store": Store(base_path=out), "settings": Settings(),
            "io_manager": ParquetJsonIOManager(base_path=out), "model_io_manager": ModelIOManager(base_path=out)}


def run_config_for(raw_root: str | Path, outputs_root: str | Path, preset: str | None = None,
                   overrides: dict | None = None) -> dict:
    """Run config pointing every resource of a run at the given roots and config."""
    raw, out = str(raw_root), str(outputs_root)
    return {"resources": {
        "raw": {"config": {"root": raw}}, "store": {"config": {"base_path": out}},
        "io_manager": {"config": {"base_path": out}}, "model_io_manager": {"config": {"base_path": out}},
        "settings": {"config": {"preset": preset or PRESET,
                                "overrides": dict(OVERRIDES if overrides is None else overrides)}},
    }}
