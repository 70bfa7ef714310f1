"""`xdiff view`: the Rerun recording is readable with Rerun's own reader and holds the expected entities."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from pipeline.geometry.retarget import panda_fk, unified_table
from pipeline.geometry.rig import Rig
from pipeline.geometry.synthetic_rig import hand_track, hand_keypoints, two_camera_rig
from pipeline.interop.rerun_view import (DemoView, RolloutStep, entity_paths, write_demo_recording,
                                         write_rollout_recording)
from pipeline.perception.segmentation import Segmentation

pytest.importorskip("rerun")
T = 12


class _SquareSegmenter:
    """Two objects: the bright and the dark half of the frame (enough to exercise masks and object points)."""

    objects = ("plate", "fork")

    def segment(self, rgb: np.ndarray) -> Segmentation:
        labels = np.zeros(rgb.shape[:2], np.uint8)
        labels[100:140, 100:160] = 1
        labels[60:90, 200:240] = 2
        return Segmentation.from_label_map(labels, self.objects)


def _view() -> DemoView:
    rig = Rig("calib_000", two_camera_rig())
    R, wrist, aperture = hand_track(T, np.random.default_rng(0))
    points3d = hand_keypoints(R, wrist, aperture)
    rows_3d, rows_2d = [], []
    for t in range(T):
        for j in range(21):
            rows_3d.append(("d", t, t / 10, j, *points3d[t, j], 0.5, 2, "measured"))
        for name, cam in rig.cameras.items():
            uv = cam.project(points3d[t])
            for j in range(21):
                rows_2d.append(("d", name, t, t / 10, j, uv[j, 0], uv[j, 1], 0.9))
    points = pd.DataFrame(rows_3d, columns=["demo", "frame", "timestamp", "joint", "x", "y", "z", "reproj_err_px",
                                            "num_views", "status"])
    kp2d = pd.DataFrame(rows_2d, columns=["demo", "camera", "frame", "timestamp", "joint", "u", "v", "confidence"])
    tcp = panda_fk(np.tile([0.0, -0.6, 0.0, -2.2, 0.0, 1.7, 0.8], (T, 1)) + np.linspace(0, 0.3, T)[:, None])
    closed = (np.arange(T) > 5).astype(float)
    traj = unified_table("d", "human", "push_plate", np.arange(T), np.arange(T) / 10, tcp[:, :3, 3], tcp[:, :3, :3],
                         closed, np.where(closed > 0, 0.02, 0.07))
    frames = {cam: (lambda: (np.full((240, 320, 3), 40 + 10 * t, np.uint8) for t in range(T))) for cam in rig.cameras}
    return DemoView("push_plate-human-0001", "human", "push_plate", 10.0, T, trajectory=traj, rig=rig, frames=frames,
                    keypoints_2d=kp2d, points_3d=points, segmenter=_SquareSegmenter(), kstar={0: 14, 4: 100, 8: 2})


def test_demo_recording_has_every_layer(tmp_path):
    out = tmp_path / "demo.rrd"
    counts = write_demo_recording(_view(), out)
    assert counts["images"] == 2 * T and counts["keypoints_2d"] == 2 * T and counts["hand_3d"] == T
    assert counts["tcp"] == T and counts["kstar"] == 3 and counts["masks"] == 2 * T
    paths = entity_paths(out)
    for cam in ("cam0", "cam1"):
        assert f"/world/cameras/{cam}" in paths  # pose + pinhole (static)
        for sub in ("image", "image/keypoints", "image/masks"):
            assert "frame" in paths[f"/world/cameras/{cam}/{sub}"], sub
    for entity in ("/world/hand", "/world/tcp", "/plots/gripper/closed", "/plots/gripper/width", "/plots/kstar"):
        assert {"frame", "time"} <= paths[entity], entity
    assert "/world/tcp_path" in paths


def test_rollout_recording(tmp_path):
    rig = Rig("calib_000", two_camera_rig())
    steps = [RolloutStep(np.array([0.5, 0.0, 0.3 - 0.01 * t]), np.array([0.0, 1.0, 0.0, 0.0]), 0.08,
                         np.tile([0.5, 0.0, 0.2, 0.0, 0.0, 0.0, float(t > 3)], (4, 1)),
                         {"cam0": np.zeros((240, 320, 3), np.uint8)}) for t in range(6)]
    out = tmp_path / "rollout.rrd"
    counts = write_rollout_recording(steps, out, fps=10, rig=rig, success=True)
    assert counts == {"steps": 6, "images": 6}
    paths = entity_paths(out)
    assert "frame" in paths["/world/action"] and "frame" in paths["/world/cameras/cam0/image"]
    assert "frame" in paths["/plots/action/6"]
