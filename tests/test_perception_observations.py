"""Masked-image overlay, object keypoints, storage and error handling."""

from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from pipeline.errors import DataError
from pipeline.perception import ColorSegmenter, masked_image, object_state, segment
from pipeline.perception.observation_store import object_state_table, observation_rows, read_observations, write_observations
from pipeline.perception.observations import draw_ee_overlay, ee_keypoints
from builders.synthetic_scenes import SceneRenderer
from pipeline.perception.video import read_frames
from pipeline.sim.palette import task_palette


@pytest.fixture(scope="module")
def push_plate():
    renderer = SceneRenderer("push_plate")
    yield renderer
    renderer.close()


def _ee(world):
    import mujoco
    tcp = world.tcp_pose()
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, tcp[:3, :3].reshape(-1))
    return tcp, (tcp[:3, 3], q)


def test_overlay_identical_for_robot_and_human_frames_with_same_ee_pose(push_plate):
    from pipeline.sim.hand import GRASP_POINT_LOCAL
    state = {"plate_xy": [0.45, -0.12]}
    robot = push_plate.render(state)  # robot at home, hand parked
    tcp, ee = _ee(push_plate.world)
    hand_pose = tcp.copy()
    hand_pose[:3, 3] = tcp[:3, 3] - tcp[:3, :3] @ np.asarray(GRASP_POINT_LOCAL)  # hand grasp point on the TCP
    human = push_plate.render(state, hand_pose=hand_pose)
    seg = ColorSegmenter.for_task("push_plate")
    for cam in robot.frames:
        assert not np.array_equal(robot.frames[cam], human.frames[cam])  # the raw frames differ
        a = masked_image(seg.segment(robot.frames[cam]), ee, 0.05, robot.rig, cam)
        b = masked_image(seg.segment(human.frames[cam]), ee, 0.05, human.rig, cam)
        assert a.shape == (96, 96, 3) and a.dtype == np.uint8
        assert np.array_equal(a, b), cam
        # The overlay is there, and it follows the gripper width.
        no_overlay = masked_image(seg.segment(robot.frames[cam]), None, 0.05, robot.rig, cam)
        closed = masked_image(seg.segment(robot.frames[cam]), ee, 0.0, robot.rig, cam)
        assert (a != no_overlay).any() and (a != closed).any()


def test_overlay_lands_on_the_projected_tcp(push_plate):
    rig = push_plate.rig
    ee = (np.array([0.5, 0.0, 0.1]), np.array([0.0, 1.0, 0.0, 0.0]))
    img = draw_ee_overlay(np.zeros((480, 640, 3), np.uint8), ee, 0.04, rig, "cam0", (640, 480))
    u, v = rig.cameras["cam0"].project(ee_keypoints(*ee, 0.04)[2])
    assert img[int(round(v)), int(round(u))].tolist() == [255, 255, 255]
    tips = ee_keypoints(*ee, 0.08)
    assert np.isclose(np.linalg.norm(tips[0] - tips[1]), 0.08)


def test_object_centroids_within_1cm(push_plate):
    assert_centroids_within_1cm("push_plate", push_plate.render({"plate_xy": [0.5, -0.05]}))


def assert_centroids_within_1cm(task: str, scene) -> None:
    """Every object's triangulated keypoint vs the palette's reference point on the true pose."""
    masks = segment(scene.frames, ColorSegmenter.for_task(task))
    result = object_state(masks, scene.rig)
    assert result.valid.all()
    for i, info in enumerate(task_palette(task).objects):
        pose = scene.object_poses[info.name]
        truth = pose[:3, 3] + pose[:3, :3] @ np.asarray(info.reference_point)
        assert np.linalg.norm(result.position[i] - truth) < 0.01, (info.name, result.position[i] - truth)


@pytest.mark.parametrize("state", [
    {"cabinet_xy": [0.47, 0.0], "open": 0.13},  # narrow (robot) distribution
    {"cabinet_xy": [0.44, 0.16], "open": 0.06},  # wide: off to the side, drawer nearly shut
    {"cabinet_xy": [0.51, -0.15], "open": 0.16},  # wide: other side, drawer far out (tray in view)
    {"cabinet_xy": [0.47, 0.03], "open": 0.0},  # closed
])
def test_close_drawer_centroids_within_1cm(state):
    """Drawer: centre of its front panel's front face; cabinet: centre of its top (palette.REFERENCE_FACES)."""
    renderer = SceneRenderer("close_drawer")
    try:
        assert_centroids_within_1cm("close_drawer", renderer.render(state))
    finally:
        renderer.close()


def test_close_drawer_reference_points_are_face_centres():
    objects = {o.name: o for o in task_palette("close_drawer").objects}
    assert np.allclose(objects["drawer"].reference_point, (-0.02, 0.0, 0.10))  # panel front (body -x = world +x)
    assert np.allclose(objects["cabinet"].reference_point, (0.15, 0.0, 0.20))  # top of the cabinet
    assert objects["drawer"].slab_axis == 0 and objects["cabinet"].slab_axis == 2


def test_absent_object_is_flagged_not_triangulated(push_plate):
    scene = push_plate.render({"plate_xy": [0.5, -0.05]}, hide=("plate",))
    masks = segment(scene.frames, ColorSegmenter.for_task("push_plate"))
    result = object_state(masks, scene.rig)
    assert result.valid.tolist() == [False, True, True]
    assert np.isnan(result.position[0]).all()
    with pytest.raises(DataError):
        object_state({"cam0": masks["cam0"]}, scene.rig)


def test_storage_round_trip_and_gap_filling(tmp_path):
    rng = np.random.default_rng(0)
    images = rng.integers(0, 255, (4, 96, 96, 3), dtype=np.uint8)
    present = np.array([[True, False]] * 4)
    table = observation_rows("d-0", "cam0", images, present, ("pan", "plate"))
    path = write_observations(tmp_path / "obs.parquet", table)
    back = read_observations(path, "cam0")
    assert np.array_equal(back["d-0"], images)
    assert pd.read_parquet(path)["present_plate"].tolist() == [False] * 4
    pos = np.full((4, 2, 3), np.nan)
    pos[0, 0], pos[3, 0] = [0.0, 0.0, 0.0], [0.3, 0.0, 0.0]
    valid = ~np.isnan(pos[..., 0])
    state = object_state_table("d-0", ("pan", "plate"), pos, valid)
    assert np.allclose(state["obj_pan_x"], [0.0, 0.1, 0.2, 0.3])
    assert state["obj_pan_valid"].tolist() == [True, False, False, True]
    assert state["obj_plate_x"].isna().all()  # never seen: left missing, flagged invalid


def test_missing_and_undecodable_frames_name_demo_and_frame(tmp_path):
    cam = tmp_path / "cam0"
    (cam / "frames").mkdir(parents=True)
    img = np.zeros((8, 8, 3), np.uint8)
    cv2.imwrite(str(cam / "frames" / "000000.png"), img)
    (cam / "frames" / "000001.png").write_bytes(b"not a png")
    with pytest.raises(DataError, match="frame 1") as err:
        read_frames(cam, demo="demo-7", num_frames=2)
    assert err.value.demo == "demo-7"
    with pytest.raises(DataError, match="frame 2"):
        (cam / "frames" / "000001.png").unlink()
        cv2.imwrite(str(cam / "frames" / "000001.png"), img)
        read_frames(cam, demo="demo-7", num_frames=3)
    video_cam = tmp_path / "cam1"
    video_cam.mkdir()
    writer = cv2.VideoWriter(str(video_cam / "video.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 10, (16, 16))
    for _ in range(2):
        writer.write(np.zeros((16, 16, 3), np.uint8))
    writer.release()
    assert read_frames(video_cam, demo="d", num_frames=2).shape == (2, 16, 16, 3)
    with pytest.raises(DataError, match="frame 2") as err:
        read_frames(video_cam, demo="d", num_frames=3)
    assert err.value.demo == "d"
    with pytest.raises(DataError, match="no video"):
        read_frames(tmp_path / "nowhere", demo="d")


def test_roi_crop_keeps_overlay_registered(push_plate):
    rig = push_plate.rig
    ee = (np.array([0.5, 0.0, 0.1]), np.array([0.0, 1.0, 0.0, 0.0]))
    masks = np.zeros((3, 480, 640), bool)
    u, v = rig.cameras["cam0"].project(ee_keypoints(*ee, 0.04)[2])
    roi = (int(u) - 96, int(v) - 96, int(u) + 96, int(v) + 96)
    img = masked_image(masks, ee, 0.04, rig, "cam0", size=96, roi=roi)
    cu, cv_ = ((u - roi[0] + 0.5) / 2 - 0.5, (v - roi[1] + 0.5) / 2 - 0.5)  # 192 px -> 96 px
    assert img[int(round(cv_)), int(round(cu))].tolist() == [255, 255, 255]
    with pytest.raises(DataError, match="roi"):
        masked_image(masks, ee, 0.04, rig, "cam0", roi=(0, 0, 700, 100))


def test_the_rollout_observer_shows_the_image_policy_what_training_showed_it(push_plate):
    """The same frame and end-effector pose give the image-state policy the same pixels in a rollout (Perceiver,
    drawn at the stored size, then resized) as in training (stored PNGs resized by stack_cameras); drawing the
    overlay straight at the policy's size, as the rollout observer did before, does not."""
    from pipeline.runtime.observer import Perceiver
    from pipeline.learning.image_chunks import stack_cameras
    from pipeline.perception.observation_store import encode_png

    frame = push_plate.render({"plate_xy": [0.47, -0.08]})
    tcp, ee = _ee(push_plate.world)
    seg = ColorSegmenter.for_task("push_plate")
    cameras = sorted(frame.frames)
    stored = pd.DataFrame([{"demo": "robot_000", "camera": c, "frame": 0,
                            "png": encode_png(masked_image(seg.segment(frame.frames[c]), ee, 0.05, frame.rig, c))}
                           for c in cameras])
    trained_on = stack_cameras(stored, 48)[0]
    perceiver = Perceiver("push_plate", frame.rig, tuple(seg.objects), 48, segmenter=seg)
    _, shown = perceiver.step(frame.frames, ee[0], ee[1], 0.05, want_image=True)
    assert shown.shape == trained_on.shape == (3 * len(cameras), 48, 48)
    assert np.array_equal(shown, trained_on)
    direct = np.concatenate([masked_image(seg.segment(frame.frames[c]), ee, 0.05, frame.rig, c, 48).transpose(2, 0, 1)
                             for c in cameras])
    assert (direct != trained_on).sum() > 20
