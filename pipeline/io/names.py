"""Validation of names that come from data and become path components."""

from __future__ import annotations

import re
from pathlib import Path

from pipeline.errors import DataError

SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,127}$")


def check_name(name: object, *, field: str, path: str | Path | None = None, demo: str | None = None) -> str:
    """Return `name` if it is a safe single path component, else raise DataError."""
    if not isinstance(name, str) or not SAFE_NAME.match(name) or ".." in name:
        raise DataError(f"unsafe or invalid name {name!r}", path=path, demo=demo, field=field)
    return name


def child(root: str | Path, name: str, *, field: str, demo: str | None = None) -> Path:
    """`root / name` after checking that `name` is a safe component and stays inside `root`."""
    check_name(name, field=field, path=root, demo=demo)
    root = Path(root)
    out = root / name
    if out.resolve().parent != root.resolve():
        raise DataError(f"name {name!r} escapes {root}", path=root, demo=demo, field=field)
    return out
