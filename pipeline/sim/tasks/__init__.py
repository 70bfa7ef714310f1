"""Task registry: the paper's five tasks."""

from __future__ import annotations

import importlib

from pipeline.io.layout import TASK_NAMES  # the data format names the tasks; they are implemented here
from pipeline.sim.tasks.base import DISTRIBUTIONS, HumanStrategy, Task


_MODULES = {
    "push_plate": ("pipeline.sim.tasks.push_plate", "PushPlate"),
    "pan_on_plate": ("pipeline.sim.tasks.pan_on_plate", "PanOnPlate"),
    "close_drawer": ("pipeline.sim.tasks.close_drawer", "CloseDrawer"),
    "mug_on_rack": ("pipeline.sim.tasks.mug_on_rack", "MugOnRack"),
    "bottle_upright": ("pipeline.sim.tasks.bottle_upright", "BottleUpright"),
}


def _load(name: str) -> type[Task] | None:
    """The task's class, or None while its module is not written yet."""
    module_name, class_name = _MODULES[name]
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name != module_name:
            raise
        return None
    return getattr(module, class_name)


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
