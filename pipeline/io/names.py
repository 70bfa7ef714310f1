"""Validation of names that come from data and become path components."""

from __future__ import annotations

import re
from pathlib import Path

from pipeline.errors import DataError

# The whole name must match (re.fullmatch): `$` would also accept a name ending in a newline.
SAFE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,127}")
MAX_NAME_LENGTH = 128


def name_problem(name: object) -> str | None:
    """Why `name` is not a safe single path component, in words; None when it is."""
    if not isinstance(name, str):
        return f"a name must be a string, got {type(name).__name__}"
    if not name:
        return "the name is empty"
    if not name.isascii():
        return "the name has non-ASCII characters"
    if any(ch.isspace() for ch in name):
        return "the name has white space (a space, tab or newline)"
    if ".." in name:
        return "the name contains '..'"
    if len(name) > MAX_NAME_LENGTH:
        return f"the name is longer than {MAX_NAME_LENGTH} characters"
    if SAFE_NAME.fullmatch(name) is None:
        return "the name must start with a letter or digit and use only letters, digits, '_', '.' and '-'"
    return None


def check_name(name: object, *, field: str, path: str | Path | None = None, demo: str | None = None) -> str:
    """Return `name` if it is a safe single path component, else raise DataError."""
    problem = name_problem(name)
    if problem is not None:
        raise DataError(f"unsafe or invalid name {name!r}: {problem}", path=path, demo=demo, field=field)
    return name


def child(root: str | Path, name: str, *, field: str, demo: str | None = None) -> Path:
    """`root / name` after checking that `name` is a safe component and stays inside `root`."""
    check_name(name, field=field, path=root, demo=demo)
    root = Path(root)
    out = root / name
    if out.resolve().parent != root.resolve():
        raise DataError(f"name {name!r} escapes {root}", path=root, demo=demo, field=field)
    return out
