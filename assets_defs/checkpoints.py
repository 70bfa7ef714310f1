"""Model checkpoints: state dict + normalizer tensors in a .pt file, config and metrics in JSON.

Only tensors and plain containers are saved, and loading uses torch.load(weights_only=True),
so a checkpoint can never execute code when loaded. Passing a model object is refused.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass, field
from typing import Any, Mapping

import dagster as dg
from upath import UPath

from assets_defs.paths import default_outputs_root
from assets_defs.storage import _json_default, atomic_write

WEIGHTS_FILE = "weights.pt"
CONFIG_FILE = "config.json"


@dataclass
class Checkpoint:
    state_dict: Mapping[str, Any]  # parameter name -> torch.Tensor
    config: dict[str, Any]  # everything needed to rebuild the model (JSON)
    normalizer: Mapping[str, Any] = field(default_factory=dict)  # name -> tensor / array
    metrics: dict[str, Any] = field(default_factory=dict)  # JSON, e.g. held-out accuracy, losses


def _tensor_dict(values: Mapping[str, Any], what: str) -> dict[str, Any]:
    import numpy as np
    import torch

    if isinstance(values, torch.nn.Module):
        raise TypeError(f"{what}: pass model.state_dict(), never the model object")
    out = {}
    for key, value in values.items():
        if isinstance(value, Mapping):  # nested (e.g. a normalizer's obs/action parts): dotted keys
            out.update({f"{key}.{k}": v for k, v in _tensor_dict(value, f"{what}[{key!r}]").items()})
            continue
        if isinstance(value, np.ndarray):
            value = torch.from_numpy(value)
        if isinstance(value, (int, float)):
            value = torch.tensor(value)
        if not isinstance(value, torch.Tensor):
            raise TypeError(f"{what}[{key!r}] is {type(value).__name__}, expected a tensor")
        out[str(key)] = value.detach().cpu()
    return out


def unflatten(values: Mapping[str, Any]) -> dict[str, Any]:
    """Inverse of the dotted-key flattening: {"action.scale": t} -> {"action": {"scale": t}}."""
    out: dict[str, Any] = {}
    for key, value in values.items():
        *parents, leaf = key.split(".")
        node = out
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return out


def save_checkpoint(folder: UPath, ckpt: Checkpoint) -> dict[str, Any]:
    """Write weights and config atomically; return Dagster metadata describing them."""
    import torch

    payload = {"state_dict": _tensor_dict(ckpt.state_dict, "state_dict"),
               "normalizer": _tensor_dict(ckpt.normalizer, "normalizer")}
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    weights = buffer.getvalue()
    config_text = json.dumps({"config": ckpt.config, "metrics": ckpt.metrics}, indent=2,
                             default=_json_default).encode()
    atomic_write(folder / WEIGHTS_FILE, lambda fh: fh.write(weights))
    atomic_write(folder / CONFIG_FILE, lambda fh: fh.write(config_text))
    num_params = int(sum(t.numel() for t in payload["state_dict"].values()))
    meta: dict[str, Any] = {"dagster/uri": dg.MetadataValue.path(str(folder)),
                            "num_parameters": num_params, "weights_bytes": len(weights),
                            "config": dg.MetadataValue.json(json.loads(config_text)["config"])}
    for key, value in ckpt.metrics.items():
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            meta[f"metric/{key}"] = float(value)
    return meta


def load_checkpoint(folder: UPath) -> Checkpoint:
    import torch

    with (folder / WEIGHTS_FILE).open("rb") as fh:
        payload = torch.load(io.BytesIO(fh.read()), map_location="cpu", weights_only=True)
    meta = json.loads((folder / CONFIG_FILE).read_text())
    return Checkpoint(state_dict=payload["state_dict"], config=meta["config"],
                      normalizer=payload.get("normalizer", {}), metrics=meta.get("metrics", {}))


class CheckpointIOManager(dg.ConfigurableIOManager):
    """Stores `Checkpoint` outputs under <base_path>/<asset>[/<partition>]/{weights.pt,config.json}."""

    base_path: str = default_outputs_root()

    def folder(self, key: dg.AssetKey, partition: str | None = None) -> UPath:
        """<base>/<asset>/ or, for a partitioned asset, <base>/<asset>/<partition>/."""
        path = UPath(self.base_path).joinpath(*key.path)
        return path / partition if partition is not None else path

    def _context_folder(self, context: dg.OutputContext | dg.InputContext) -> UPath:
        return self.folder(context.asset_key, context.asset_partition_key if context.has_asset_partitions else None)

    def handle_output(self, context: dg.OutputContext, obj: Checkpoint) -> None:
        if not isinstance(obj, Checkpoint):
            raise TypeError(f"{context.asset_key.to_user_string()}: expected a Checkpoint, got "
                            f"{type(obj).__name__}")
        context.add_output_metadata(save_checkpoint(self._context_folder(context), obj))

    def load_input(self, context: dg.InputContext) -> Checkpoint:
        return load_checkpoint(self._context_folder(context))
