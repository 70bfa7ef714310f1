"""Per-demo check failures gathered per task, from the stored verdict rows (their `checks` JSON), so one check over
every task can say where a demo failed: the catalog shows a failed per-demo check only inside that demo's
partition, while this summary fails as long as any demo of any task fails one."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Iterable

from pipeline.errors import DataError
from pipeline.learning.dataset import VERDICT_ASSET
from pipeline.quality import ERROR


@dataclass
class DemoFailure:
    demo: str
    embodiment: str
    check: str  # "<stage>:<name>"
    reason: str
    severity: str

    @property
    def line(self) -> str:
        return f"{self.demo} ({self.check}: {self.reason})"


@dataclass
class TaskChecks:
    """Per task: how many demos have a verdict, and the failed per-demo checks of its demos."""
    demos: dict[str, int] = field(default_factory=dict)
    failures: dict[str, list[DemoFailure]] = field(default_factory=dict)

    @property
    def passed(self) -> bool:
        return not any(self.failures.values())

    @property
    def blocking(self) -> bool:
        """Some failure is an error (that demo is left out of training), not only a warning."""
        return any(f.severity == ERROR for fs in self.failures.values() for f in fs)

    def description(self) -> str:
        """Per task, the failing ones first: the demos an error keeps out of training, each with its failed checks
        and reasons, then each warning once with the demos it names; then the tasks whose demos all pass."""
        if not self.demos:
            return "no demo has a stored verdict yet"
        failing = [t for t in sorted(self.failures) if self.failures[t]]
        parts = []
        for task in failing:
            fs = self.failures[task]
            errors: dict[str, list[str]] = {}
            warnings: dict[tuple[str, str], list[str]] = {}
            for f in fs:
                if f.severity == ERROR:
                    errors.setdefault(f.demo, []).append(f"{f.check}: {f.reason}")
                else:
                    warnings.setdefault((f.check, f.reason), []).append(f.demo)
            bad = len({f.demo for f in fs})
            text = f"{task}: {bad} of {self.demos[task]} demo(s) fail a per-demo check"
            if errors:
                text += "; kept out of training: " + "; ".join(
                    f"{demo} ({'; '.join(reasons)})" for demo, reasons in sorted(errors.items()))
            if warnings:
                text += "; warnings: " + "; ".join(
                    f"{check}: {reason} ({', '.join(sorted(set(demos)))})" for (check, reason), demos in
                    sorted(warnings.items()))
            parts.append(text)
        passing = [t for t in sorted(self.demos) if t not in failing]
        if passing:
            parts.append("every demo passes its checks in " + ", ".join(f"{t} ({self.demos[t]})" for t in passing))
        return ". ".join(parts) + "."

    def as_json(self) -> dict:
        return {task: [{"demo": f.demo, "embodiment": f.embodiment, "check": f.check, "reason": f.reason,
                        "severity": f.severity} for f in self.failures.get(task, [])] for task in sorted(self.demos)}


def task_checks(store, demo_ids: dict[str, Iterable[str]]) -> TaskChecks:
    """The failed checks in the stored verdict rows of `demo_ids` ({"human": [...], "robot": [...]}), per task."""
    out = TaskChecks()
    for embodiment, ids in demo_ids.items():
        ids = list(ids)
        dataset = store.dataset(VERDICT_ASSET[embodiment], ids) if ids else None
        if dataset is None:
            continue
        for row in dataset.to_table(columns=["demo", "task", "checks"]).to_pylist():
            task = str(row["task"])
            out.demos[task] = out.demos.get(task, 0) + 1
            out.failures.setdefault(task, [])
            try:
                checks = json.loads(row["checks"] or "[]")
            except json.JSONDecodeError as exc:
                raise DataError(f"verdict row's checks are not JSON ({exc})", demo=str(row["demo"]),
                                path=str(store.asset_path(VERDICT_ASSET[embodiment], row["demo"])),
                                field="checks") from None
            for c in checks:
                if not c.get("passed", True):
                    out.failures[task].append(DemoFailure(str(row["demo"]), embodiment,
                                                          f"{c.get('stage')}:{c.get('name')}", str(c.get("reason")),
                                                          str(c.get("severity", ERROR))))
    return out
