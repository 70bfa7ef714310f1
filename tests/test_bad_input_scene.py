"""Optional input, scene class: meta.json `scene` is optional (docs/data-format.md). Without it the feasibility
replay runs from the layout recovered from the demo's own object state, or is skipped with a reason."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from pipeline.errors import DataError
from pipeline.geometry.feasibility import replay_trajectory, scene_from_object_state

generate = pytest.importorskip("pipeline.sim.generate")
DEMO = "push_plate-robot-0000"


@pytest.fixture(scope="module")
def robot_demo(tmp_path_factory):
    """A robot expert demo: its true TCP path replays successfully from its own scene."""
    out = tmp_path_factory.mktemp("scene")
    generate.generate(generate.GenerateConfig(task="push_plate", robot_demos=1, human_demos=0, seed=0, out=out,
                                              workers=1, render_video=False, calibration_views=4), progress=False)
    meta = json.loads((out / "raw" / "robot" / DEMO / "meta.json").read_text())
    truth = pd.read_parquet(out / "truth" / "robot" / DEMO / "trajectory.parquet")
    trajectory = truth.assign(demo=DEMO)
    # Stand-in for the perception stage's object_state: the plate's keypoint in every frame (noise 1 mm).
    rng = np.random.default_rng(0)
    object_state = pd.DataFrame({
        "demo": DEMO, "frame": truth["frame"].to_numpy(np.int32),
        "obj_plate_x": truth["obj_plate_x"] + rng.normal(0, 0.001, len(truth)),
        "obj_plate_y": truth["obj_plate_y"] + rng.normal(0, 0.001, len(truth)),
        "obj_plate_z": truth["obj_plate_z"], "obj_plate_valid": True})
    return meta, trajectory, object_state


def test_scene_is_recovered_from_the_demos_first_frames(robot_demo):
    meta, _, object_state = robot_demo
    state, why = scene_from_object_state("push_plate", object_state, demo=DEMO)
    assert why is None
    assert np.linalg.norm(np.subtract(state["plate_xy"], meta["scene"]["plate_xy"])) < 0.002


def test_replay_without_scene_matches_the_replay_with_it(robot_demo):
    meta, trajectory, object_state = robot_demo
    given = replay_trajectory(trajectory, "push_plate", meta["scene"])
    recovered = replay_trajectory(trajectory, "push_plate", None, object_state=object_state)
    assert given.feasible is True and given.scene_source == "meta.json"
    assert recovered.feasible is True and not recovered.skipped and recovered.scene_source == "object_state"
    # The scene matters: the same path from a plate 12 cm away does not do the task.
    moved = replay_trajectory(trajectory, "push_plate", {"plate_xy": [meta["scene"]["plate_xy"][0] + 0.12,
                                                                      meta["scene"]["plate_xy"][1]]})
    assert moved.feasible is False


def test_replay_is_skipped_with_a_reason_when_no_scene_can_be_had(robot_demo):
    _, trajectory, object_state = robot_demo
    skipped = replay_trajectory(trajectory, "push_plate", None)
    assert skipped.skipped and skipped.feasible is None and "meta.json has no 'scene'" in skipped.skip_reason
    unseen = object_state.assign(obj_plate_valid=False)
    skipped = replay_trajectory(trajectory, "push_plate", None, object_state=unseen)
    assert skipped.skipped and "plate is seen in 0" in skipped.skip_reason


def test_layouts_with_a_yaw_are_not_guessed():
    state = pd.DataFrame({"demo": "d", "frame": np.arange(5), "obj_mug_x": 0.5, "obj_mug_y": 0.0, "obj_mug_z": 0.05,
                          "obj_mug_valid": True, "obj_rack_x": 0.6, "obj_rack_y": 0.1, "obj_rack_z": 0.06,
                          "obj_rack_valid": True})
    recovered, why = scene_from_object_state("mug_on_rack", state, demo="d")
    assert recovered is None and "mug_yaw" in why


def test_a_scene_that_does_not_fit_the_task_names_demo_and_field(robot_demo):
    _, trajectory, _ = robot_demo
    with pytest.raises(DataError) as err:
        replay_trajectory(trajectory, "push_plate", {"bottle_xy": [0.5, 0.0]})
    assert err.value.demo == DEMO and err.value.field == "scene"
