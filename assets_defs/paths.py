"""Default locations, overridable by environment (XDIFF_RAW_ROOT, XDIFF_OUTPUTS_ROOT) or run config."""

from __future__ import annotations

import os
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent


def default_raw_root() -> str:
    return os.environ.get("XDIFF_RAW_ROOT", str(REPO_ROOT / "data" / "raw"))


def default_outputs_root() -> str:
    return os.environ.get("XDIFF_OUTPUTS_ROOT", str(REPO_ROOT / "data" / "outputs"))


def run_config_for(raw_root: str | Path, outputs_root: str | Path, training: dict | None = None) -> dict:
    """Run config that points every resource of a run at the given raw and output roots.

    `training` overrides TrainingSettings fields (steps, batch size, ...)."""
    raw, out = str(raw_root), str(outputs_root)
    return {"loggers": {"console": {"config": {"log_level": "INFO"}}}, "resources": {
        "raw": {"config": {"root": raw}},
        "store": {"config": {"base_path": out}},
        "io_manager": {"config": {"base_path": out}},
        "checkpoint_io_manager": {"config": {"base_path": out}},
        "training": {"config": dict(training or {})},
    }}
