"""Task registry: the paper's five tasks."""

from __future__ import annotations

from pipeline.sim.tasks.base import DISTRIBUTIONS, HumanStrategy, Task

TASK_NAMES = ("close_drawer", "pan_on_plate", "push_plate", "mug_on_rack", "bottle_upright")


def _load(name: str) -> type[Task] | None:
    if name == "push_plate":
        from pipeline.sim.tasks.push_plate import PushPlate
        return PushPlate
    if name == "pan_on_plate":
        try:
            from pipeline.sim.tasks.pan_on_plate import PanOnPlate
        except ModuleNotFoundError:
            return None
        return PanOnPlate
    if name == "close_drawer":
        try:
            from pipeline.sim.tasks.close_drawer import CloseDrawer
        except ModuleNotFoundError:
            return None
        return CloseDrawer
    return None


def implemented_tasks() -> list[str]:
    return [n for n in TASK_NAMES if _load(n) is not None]


def get_task(name: str) -> Task:
    if name not in TASK_NAMES:
        raise ValueError(f"unknown task {name!r}; known tasks: {', '.join(TASK_NAMES)}")
    cls = _load(name)
    if cls is None:
        raise ValueError(f"task {name!r} is registered but not implemented yet; implemented: "
                         f"{', '.join(implemented_tasks())}")
    return cls()


__all__ = ["DISTRIBUTIONS", "HumanStrategy", "Task", "TASK_NAMES", "get_task", "implemented_tasks"]
