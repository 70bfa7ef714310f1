"""The bench's committed ledger: small JSON files (per-job rollout outcomes, classifier summaries, calibration
points, the data summary of each task) under `docs/bench/<task>/`, keyed by the same fingerprints as the data
cache. A rerun, in this session or the next one, on a fresh clone, reads a job's outcome from here instead of
training it again, and skips generating a task's data when nothing of that task is left to compute.

    ledger = Ledger("docs/bench")
    ledger.get("push_plate", "xdiffusion-seed0-<fp>")   # dict or None
    ledger.put("push_plate", "xdiffusion-seed0-<fp>", entry)
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

from pipeline.io import atomic
from pipeline.io.names import name_problem

LEDGER_FORMAT = 1


class Ledger:
    def __init__(self, root: Optional[str | Path]) -> None:
        self.root = Path(root) if root else None

    def _path(self, task: str, key: str) -> Path:
        for part in (task, key):
            problem = name_problem(part)
            if problem:
                raise ValueError(f"ledger name {part!r}: {problem}")
        return self.root / task / f"{key}.json"

    def get(self, task: str, key: str) -> Optional[dict]:
        if self.root is None:
            return None
        path = self._path(task, key)
        if not path.is_file():
            return None
        try:
            doc = json.loads(path.read_text())
        except (OSError, ValueError):
            return None  # a torn or hand-edited file is recomputed, never trusted
        if not isinstance(doc, dict) or doc.get("ledger_format") != LEDGER_FORMAT:
            return None
        return doc.get("value")

    def put(self, task: str, key: str, value: dict) -> None:
        if self.root is None:
            return
        atomic.write_json(self._path(task, key), {"ledger_format": LEDGER_FORMAT, "value": value})
