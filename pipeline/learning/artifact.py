"""One on-disk form for every trained model: `<folder>/config.json` + `<folder>/model.pt`.

config.json holds everything needed to rebuild the model (plain JSON: configs, shapes, column names,
metrics); model.pt holds one flat {dotted name: tensor} state dict -- the nets' parameters *and* the
normalizers -- saved with torch.save and loaded with torch.load(weights_only=True), so loading a model
never runs code. Both files are written to temp names and renamed. `folder` may be a local path or a
UPath on an object store.
"""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch
from upath import UPath

from pipeline.errors import DataError
from pipeline.io.atomic import json_default
from pipeline.io.store import atomic_write

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.pt"


def flatten(tree: Mapping[str, Any], prefix: str = "") -> dict[str, torch.Tensor]:
    """{"a": {"b": t}} -> {"a.b": t}; only tensors (numpy arrays are converted) may sit at the leaves."""
    out: dict[str, torch.Tensor] = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, torch.nn.Module):
            raise TypeError(f"{name}: pass module.state_dict(), never the module")
        if isinstance(value, Mapping):
            out.update(flatten(value, f"{name}."))
            continue
        if isinstance(value, np.ndarray):
            value = torch.from_numpy(value)
        if not isinstance(value, torch.Tensor):
            raise TypeError(f"{name} is {type(value).__name__}, expected a tensor")
        out[name] = value.detach().cpu().contiguous()
    return out


def subtree(flat: Mapping[str, torch.Tensor], prefix: str) -> dict[str, Any]:
    """The nested dict under `prefix.` of a flat state dict (inverse of flatten)."""
    out: dict[str, Any] = {}
    for key, value in flat.items():
        if not key.startswith(prefix + "."):
            continue
        *parents, leaf = key[len(prefix) + 1:].split(".")
        node = out
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return out


def module_state(flat: Mapping[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    """The flat state dict of one module stored under `prefix.`."""
    cut = len(prefix) + 1
    return {k[cut:]: v for k, v in flat.items() if k.startswith(prefix + ".")}


def save_artifact(folder: str | Path | UPath, config: dict[str, Any], tensors: Mapping[str, Any]) -> UPath:
    folder = UPath(folder)
    buffer = io.BytesIO()
    torch.save(flatten(tensors), buffer)
    weights = buffer.getvalue()
    text = json.dumps(config, indent=2, sort_keys=True, default=json_default).encode()
    atomic_write(folder / WEIGHTS_FILE, lambda fh: fh.write(weights))
    atomic_write(folder / CONFIG_FILE, lambda fh: fh.write(text))
    return folder


def load_artifact(folder: str | Path | UPath, expected_format: str) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    folder = UPath(folder)
    config_path, weights_path = folder / CONFIG_FILE, folder / WEIGHTS_FILE
    for path in (config_path, weights_path):
        if not path.exists():
            raise DataError("model artifact file is missing", path=str(path), field=path.name)
    try:
        config = json.loads(config_path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataError(f"model config is not valid JSON: {exc}", path=str(config_path)) from exc
    if config.get("format") != expected_format:
        raise DataError(f"not a {expected_format} artifact (format {config.get('format')!r})", path=str(config_path),
                        field="format")
    try:
        with weights_path.open("rb") as fh:
            tensors = torch.load(io.BytesIO(fh.read()), map_location="cpu", weights_only=True)
    except Exception as exc:  # a truncated or foreign file
        raise DataError(f"cannot load model weights: {exc}", path=str(weights_path)) from exc
    return config, tensors
