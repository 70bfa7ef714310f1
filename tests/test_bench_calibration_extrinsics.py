"""bench/calibration_extrinsics.py --decompose: each camera's centre error split into its anchor-corner and its
intrinsics share, against the truth of a synthetic session (docs/geometry.md, "The full calibration")."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

import calibration_extrinsics as bench  # noqa: E402
from builders import synthetic_rig as syn  # noqa: E402

from pipeline.geometry import calibration as cal  # noqa: E402
from pipeline.geometry.rig import CameraModel, Rig, write_rig  # noqa: E402

BOARD = syn.BoardSpec(8, 5, 0.045, origin_black=True)


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    root = tmp_path_factory.mktemp("calib_decompose")
    cams = syn.two_camera_rig()
    syn.write_calibration_session(root / "raw", "calib_000", cams, BOARD, num_views=8, seed=3)
    write_rig(root / "truth" / "calibration" / "calib_000" / "rig.json", Rig("calib_000", cams))
    return root, cams


def test_the_true_corners_with_the_true_intrinsics_give_the_true_camera(session):
    """The decomposition's conventions (board object points, T_base_from_board, centre in the base frame)."""
    root, cams = session
    spec = cal.read_session(root / "raw", "calib_000")
    obj = spec.board.object_points()
    for cam in cams.values():
        seen = CameraModel("c", cam.width, cam.height, cam.K, cam.dist, cam.T_cam_from_base @ spec.T_base_from_board)
        T = bench._pnp(obj, seen.project(obj), cam.K, cam.dist, spec.T_base_from_board)
        assert bench._centre_mm(T, cam) < 1e-3


def test_decompose_reports_every_camera_against_truth(session):
    root, cams = session
    rows = bench.decompose(root / "raw", root / "truth", "calib_000")
    assert [r["camera"] for r in rows] == list(cams)
    full = cal.calibrate_session(root / "raw", "calib_000").rig
    for row in rows:
        cam = cams[row["camera"]]
        assert all(np.isfinite(v) for k, v in row.items() if k != "camera"), row
        assert 0 < row["anchor_rms_px"] < 0.1, row
        assert row["pnp_true_K_mm"] < 3.0 and row["true_corners_est_K_mm"] < 5.0, row
        assert 0 < row["focal_std_pct"] < 0.5, row
        expected = 1000 * np.linalg.norm(full.cameras[row["camera"]].center_base - cam.center_base)
        assert row["pipeline_mm"] == pytest.approx(expected, abs=1e-9)
        assert row["focal_pct"] == pytest.approx(100 * (full.cameras[row["camera"]].K[0, 0] / cam.K[0, 0] - 1))
