"""The per-task demo manifest (pipeline.learning.dataset.task_manifest): its version moves with the task's own
demos only, which is what keeps a new demo of one task from marking another task's fan-in unsynced."""

import pandas as pd

from pipeline.io.store import OutputStore
from pipeline.learning.dataset import manifest_version, task_manifest


def _verdict(store, embodiment, demo, task, usable=True, reason=""):
    store.write_table(f"{embodiment}_verdict", demo, pd.DataFrame(
        [{"demo": demo, "embodiment": embodiment, "task": task, "usable": usable, "reason": reason}]))


def _trajectory(store, embodiment, demo, x):
    asset = "human_trajectory" if embodiment == "human" else "robot_trajectory"
    store.write_table(asset, demo, pd.DataFrame({"demo": [demo] * 3, "frame": [0, 1, 2], "x": [x, x, x]}))


def test_manifest_version_moves_with_the_tasks_own_demos_only(tmp_path):
    store = OutputStore(tmp_path)
    demos = {("robot", "a-robot-0"): "task_a", ("human", "a-human-0"): "task_a", ("human", "b-human-0"): "task_b"}
    for (embodiment, demo), task in demos.items():
        _verdict(store, embodiment, demo, task)
        _trajectory(store, embodiment, demo, 0.1)
    humans, robots = ["a-human-0", "b-human-0"], ["a-robot-0"]

    def version(task):
        return manifest_version(task_manifest(store, task, humans, robots), "code-1")

    a, b = version("task_a"), version("task_b")
    table = task_manifest(store, "task_a", humans, robots)
    assert list(zip(table.embodiment, table.demo)) == [("human", "a-human-0"), ("robot", "a-robot-0")]
    assert version("task_a") == a  # same content, same version
    # Another task's demo changes or joins: task_a's version stays.
    _trajectory(store, "human", "b-human-0", 0.2)
    humans.append("b-human-1")
    _verdict(store, "human", "b-human-1", "task_b")
    assert version("task_a") == a and version("task_b") != b
    # One of its own demos changes, is refused, or joins: it moves each time.
    _trajectory(store, "human", "a-human-0", 0.3)
    moved = version("task_a")
    assert moved != a
    _verdict(store, "robot", "a-robot-0", "task_a", usable=False, reason="robot:trajectory_jumps: too fast")
    refused = task_manifest(store, "task_a", humans, robots)
    assert not refused.set_index("demo").loc["a-robot-0", "usable"] and version("task_a") != moved
    humans.append("a-human-1")
    _verdict(store, "human", "a-human-1", "task_a")
    assert len(task_manifest(store, "task_a", humans, robots)) == 3
    # The code version is part of it.
    assert manifest_version(refused, "code-1") != manifest_version(refused, "code-2")
