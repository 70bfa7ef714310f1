"""Object orientation from a coloured part (pan handle, mug handle, bottle cap) on rendered frames."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.geometry.rig import Rig
from pipeline.perception import ColorSegmenter, object_state, segment
from pipeline.perception.observations import state_columns, state_names
from pipeline.perception.segmentation_eval import direction_error_deg, evaluate_segmentation
from builders.synthetic_scenes import SceneRenderer, write_mini_dataset
from pipeline.sim.palette import task_palette

ORIENTED = {"pan_on_plate": ("pan", "handle"), "mug_on_rack": ("mug", "handle"), "bottle_upright": ("bottle", "cap")}


def _true_direction(info, pose: np.ndarray) -> np.ndarray:
    return pose[:3, :3] @ (np.asarray(info.part_reference_point) - np.asarray(info.reference_point))


@pytest.mark.parametrize("task", sorted(ORIENTED))
def test_orientation_within_10_degrees_on_wide_starts(task):
    obj, part = ORIENTED[task]
    info = next(o for o in task_palette(task).objects if o.name == obj)
    assert info.part == part
    renderer = SceneRenderer(task)
    segmenter = ColorSegmenter.for_task(task)
    errors = []
    try:
        rng = np.random.default_rng(11)
        for _ in range(4):
            state = renderer.truth.task.sample_state(rng, "wide")
            scene = renderer.render(state)
            result = object_state(segment(scene.frames, segmenter), scene.rig)
            i = result.objects.index(obj)
            assert result.valid[i] and result.part_valid[i], state
            truth = _true_direction(info, scene.object_poses[obj])
            errors.append(direction_error_deg(result.part_direction()[i], truth))
            # The direction tells the two ends apart: against the reversed truth it is far off.
            assert direction_error_deg(result.part_direction()[i], -truth) > 90.0
    finally:
        renderer.close()
    assert np.median(errors) <= 10.0 and max(errors) <= 20.0, errors


def test_objects_without_a_part_have_no_part_keypoint():
    renderer = SceneRenderer("push_plate")
    try:
        scene = renderer.render({"plate_xy": [0.5, -0.05]})
        result = object_state(segment(scene.frames, ColorSegmenter.for_task("push_plate")), scene.rig)
    finally:
        renderer.close()
    assert result.parts == (None, None, None) and not result.part_valid.any()
    assert np.isnan(result.part_direction()).all()
    assert list(result.row()) == state_columns("push_plate") == [f"obj_{o}_{a}" for o in ("plate", "fork", "knife")
                                                                 for a in "xyz"]


def test_state_columns_name_the_part_after_the_objects():
    assert state_names("pan_on_plate") == ("pan", "plate", "pan_handle")
    assert state_columns("mug_on_rack")[-3:] == ["obj_mug_handle_x", "obj_mug_handle_y", "obj_mug_handle_z"]
    assert state_names("bottle_upright") == ("bottle", "bottle_cap")


def test_part_colour_must_differ_from_the_rest_of_the_object():
    import pipeline.sim.palette as palette

    original = dict(palette.PART_GEOMS)
    palette.task_palette.cache_clear()
    try:  # the bottle's neck is teal like its body: a colour segmenter cannot find it
        palette.PART_GEOMS[("bottle_upright", "bottle")] = ("neck", ("bottle_neck",), False)
        with pytest.raises(ValueError, match="colour of its own"):
            palette.task_palette("bottle_upright")
    finally:
        palette.PART_GEOMS.clear()
        palette.PART_GEOMS.update(original)
        palette.task_palette.cache_clear()


def test_demo_table_and_eval_report_carry_the_orientation(tmp_path):
    from pipeline.geometry.rig import load_rig
    from pipeline.perception.demo import build_demo_observations

    write_mini_dataset(tmp_path, "mug_on_rack", num_frames=2)
    rig = load_rig(tmp_path / "truth" / "calibration" / "calib_000" / "rig.json")
    result = build_demo_observations(tmp_path / "raw", "robot", "mug_on_rack-robot-0000", rig)
    table = result.object_state
    for col in ("obj_mug_handle_x", "obj_mug_handle_y", "obj_mug_handle_z", "obj_mug_handle_valid"):
        assert col in table.columns
    assert table["obj_mug_handle_valid"].all()
    report = evaluate_segmentation(tmp_path / "raw", tmp_path / "truth", stride=1, progress=False)
    row = report.rows().set_index("object").loc["mug"]
    assert row["n_orientation"] == 2 and row["orientation_deg"] <= 10.0 and row["orientation_coverage"] == 1.0
    assert np.isnan(report.rows().set_index("object").loc["rack", "orientation_deg"])
