"""The evaluation starts: rollout r of a bench seed starts from the same seeded state for every method."""

from __future__ import annotations

import numpy as np

from pipeline.sim.tasks import TASK_NAMES, get_task


def initial_state(task_name: str, rollout: int, bench_seed: int, task=None, distribution: str = "wide") -> dict:
    """The seeded start of rollout `rollout` (wide: the evaluation distribution): identical for every method."""
    task = task or get_task(task_name)
    rng = np.random.default_rng([int(bench_seed), TASK_NAMES.index(task_name), int(rollout)])
    return task.sample_state(rng, distribution)
