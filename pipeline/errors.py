"""Errors that name what was wrong: the file, the demo and the field."""

from __future__ import annotations

from pathlib import Path


class DataError(ValueError):
    """Bad input data. Always names the offending file, demo and field where known."""

    def __init__(self, message: str, *, path: str | Path | None = None, demo: str | None = None,
                 field: str | None = None) -> None:
        self.path = str(path) if path is not None else None
        self.demo = demo
        self.field = field
        where = []
        if demo is not None:
            where.append(f"demo={demo}")
        if path is not None:
            where.append(f"file={self.path}")
        if field is not None:
            where.append(f"field={field}")
        self.message = message
        super().__init__(f"{message} [{', '.join(where)}]" if where else message)
