"""Errors that name what was wrong: the file, the demo and the field.

`where(demo=..., file=..., field=...)` is the one formatter of that address: a DataError, a registration problem
(pipeline.io.registry.RawProblem), a data-quality check (pipeline.quality.Check) and a demo's verdict reason all
end their text with it, so every refusal reads the same way: `<reason> [demo=<id>, file=<path>, field=<name>]`.
"""

from __future__ import annotations

from pathlib import Path


def where(*, demo: str | None = None, file: str | Path | None = None, field: str | None = None,
          lead: tuple[str, ...] = ()) -> str:
    """'[demo=..., file=..., field=...]' for the parts that are known (after the `lead` parts); '' when none is."""
    parts = [*lead]
    if demo is not None:
        parts.append(f"demo={demo}")
    if file is not None:
        parts.append(f"file={file}")
    if field is not None:
        parts.append(f"field={field}")
    return f"[{', '.join(parts)}]" if parts else ""


def refusal(reason: str, *, demo: str | None = None, file: str | Path | None = None, field: str | None = None,
            lead: tuple[str, ...] = ()) -> str:
    """`reason` followed by where it was found (`where`): the text of every refusal."""
    address = where(demo=demo, file=file, field=field, lead=lead)
    return f"{reason} {address}" if address else reason


class DataError(ValueError):
    """Bad input data. Always names the offending file, demo and field where known."""

    def __init__(self, message: str, *, path: str | Path | None = None, demo: str | None = None,
                 field: str | None = None) -> None:
        self.path = str(path) if path is not None else None
        self.demo = demo
        self.field = field
        self.message = message
        super().__init__(refusal(message, demo=demo, file=self.path, field=field))
