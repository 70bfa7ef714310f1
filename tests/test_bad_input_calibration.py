"""Bad input, calibration class: a non-rigid anchor transform is refused with the file and field; a stereo
refinement that cannot be used is dropped with a recorded, logged reason."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest

from pipeline.errors import DataError
from pipeline.geometry import calibration as cal
from builders import synthetic_rig as syn

BOARD = syn.BoardSpec(8, 5, 0.045, origin_black=True)
GOOD_R = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # board face up, det +1


def _write_session(raw, T, name="calib_000"):
    folder = raw / "calibration" / name
    folder.mkdir(parents=True)
    (folder / "session.json").write_text(json.dumps({
        "format_version": 1, "session": name,
        "cameras": {"cam0": {"width": 320, "height": 240}, "cam1": {"width": 320, "height": 240}},
        "board": {"type": "checkerboard", "inner_corners": [8, 5], "square_size_m": 0.045, "origin_square": "black"},
        "anchor": {"image": "anchor.png", "T_base_from_board": np.asarray(T).tolist()}}))
    return folder / "session.json"


def _T(R, t=(0.42, -0.1, 0.006)):
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def test_rigid_anchor_is_accepted_to_the_stated_tolerance(tmp_path):
    R = GOOD_R + 0.3 * cal.RIGID_TOLERANCE * np.eye(3)[[1, 2, 0]]  # tiny rounding in a surveyed matrix
    _write_session(tmp_path, _T(R))
    spec = cal.read_session(tmp_path, "calib_000")
    np.testing.assert_allclose(spec.T_base_from_board[:3, :3], R)


@pytest.mark.parametrize("R, match", [
    (GOOD_R @ np.diag([1.0, 1.0, -1.0]), "reflection"),  # mirrored: det -1
    (GOOD_R @ np.array([[1.0, 0.2, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]), "sheared"),
    (1.01 * GOOD_R, "not orthonormal"),  # scaled by 1 %
])
def test_non_rigid_anchor_transform_is_refused(tmp_path, R, match):
    path = _write_session(tmp_path, _T(R))
    with pytest.raises(DataError) as err:
        cal.read_session(tmp_path, "calib_000")
    assert match in str(err.value)
    assert err.value.path == str(path) and "calib_000" in err.value.path  # the session is named by its file
    assert err.value.field == "anchor.T_base_from_board"


@pytest.mark.parametrize("T, match", [
    (np.vstack([_T(GOOD_R)[:3], [0.0, 0.0, 0.1, 1.0]]), "last row"),
    ([[1, 0, 0], [0, 1, 0], [0, 0, 1]], "4x4"),
    ([["1", 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], "4x4"),
    ("identity", "4x4"),
])
def test_malformed_anchor_matrix(tmp_path, T, match):
    _write_session(tmp_path, T)
    with pytest.raises(DataError) as err:
        cal.read_session(tmp_path, "calib_000")
    assert err.value.field == "anchor.T_base_from_board" and err.value.path.endswith("calib_000/session.json")


def test_stereo_refinement_dropped_for_non_simultaneous_views_is_recorded(tmp_path, caplog):
    raw = tmp_path / "raw"
    syn.write_calibration_session(raw, "calib_000", syn.two_camera_rig(), BOARD, num_views=10, seed=3)
    cam1 = raw / "calibration" / "calib_000" / "cam1"
    names = sorted(p.name for p in cam1.glob("board_*.png"))
    for name in names:  # same file names, but each now holds another instant's view
        (cam1 / name).rename(cam1 / f"tmp_{name}")
    for k, name in enumerate(names):
        (cam1 / f"tmp_{name}").rename(cam1 / names[(k + 1) % len(names)])
    with caplog.at_level(logging.WARNING, logger="pipeline.geometry.calibration"):
        result = cal.calibrate_session(raw, "calib_000")
    assert not result.stereo_refined
    assert result.joint_refinement == {"cam0": None, "cam1": None}
    assert "not taken at the same instant" in result.stereo_reason and "stereo RMS" in result.stereo_reason
    assert len(result.warnings) == 1 and "calib_000" in result.warnings[0]
    assert any("stereo refinement dropped" in r.getMessage() for r in caplog.records)
    meta = result.metadata()
    assert meta["stereo_refined"] is False and meta["warnings"] == result.warnings
    # Simultaneous views keep the refinement and no warning.
    good = tmp_path / "good"
    syn.write_calibration_session(good, "calib_000", syn.two_camera_rig(), BOARD, num_views=10, seed=3)
    ok = cal.calibrate_session(good, "calib_000")
    assert ok.stereo_refined and ok.stereo_reason is None and not ok.warnings


def test_subpix_window_follows_the_corner_spacing():
    """Small (far, oblique) squares get small windows; large ones larger, within SUBPIX_WINDOW_RANGE."""
    cam = syn.two_camera_rig()["cam0"]
    near = syn.random_board_pose(cam, BOARD, np.random.default_rng(0), distance=(0.55, 0.56), max_tilt_deg=5)
    far = syn.random_board_pose(cam, BOARD, np.random.default_rng(0), distance=(1.0, 1.01), max_tilt_deg=5)
    from pipeline.geometry.rig import CameraModel

    def windows(T):
        corners = CameraModel("c", cam.width, cam.height, cam.K, cam.dist, T).project(BOARD.object_points())
        return cal.subpix_windows(corners, BOARD), cal.corner_spacing(corners, BOARD)

    w_near, s_near = windows(near)
    w_far, s_far = windows(far)
    assert w_far.max() < w_near.min()
    assert (w_far <= np.round(0.5 * s_far) + 1e-9).all() and (w_far >= cal.SUBPIX_WINDOW_RANGE[0]).all()
