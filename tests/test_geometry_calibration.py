"""Calibration against synthetic captures with known cameras (distortion included)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.errors import DataError
from pipeline.geometry import calibration as cal
from builders import synthetic_rig as syn
from pipeline.geometry.rig import CameraModel, load_rig, make_T, rotation_angle_deg

BOARD = syn.BoardSpec(8, 5, 0.045, origin_black=True)  # 9 x 6 squares: not 180-degree symmetric


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    raw = tmp_path_factory.mktemp("calib") / "raw"
    cams = syn.two_camera_rig()
    syn.write_calibration_session(raw, "calib_000", cams, BOARD, num_views=12, seed=3)
    return raw, cams


@pytest.fixture(scope="module")
def result(session):
    raw, _ = session
    return cal.calibrate_session(raw, "calib_000")


def test_intrinsics_and_extrinsics_match_truth(session, result):
    _, truth = session
    assert set(result.rig.cameras) == {"cam0", "cam1"}
    assert all(v is not None for v in result.joint_refinement.values())  # simultaneous views were used
    for name, cam in result.rig.cameras.items():
        true = truth[name]
        assert cam.rms_px < 0.3
        assert cam.num_boards == 12
        assert abs(cam.K[0, 0] / true.K[0, 0] - 1) < 0.005
        assert abs(cam.K[1, 1] / true.K[1, 1] - 1) < 0.005
        assert np.linalg.norm(cam.center_base - true.center_base) < 0.005
        assert rotation_angle_deg(cam.R, true.R) < 0.5


def test_joint_refinement_beats_independent_pnp(session, result):
    raw, truth = session
    alone = cal.calibrate_session(raw, "calib_000", cal.CalibrationConfig(refine_jointly=False))
    err = lambda r: sum(np.linalg.norm(r.rig.cameras[n].center_base - truth[n].center_base) for n in truth)
    assert err(result) < err(alone)


def test_rig_json_round_trip(tmp_path, session):
    raw, _ = session
    out = tmp_path / "rig.json"
    res = cal.calibrate_and_write(raw, "calib_000", out, cal.CalibrationConfig(refine_jointly=False))
    obj = json.loads(out.read_text())
    assert obj["format_version"] == 1 and obj["session"] == "calib_000"
    assert set(obj["cameras"]["cam0"]) >= {"width", "height", "K", "dist", "T_cam_from_base", "rms_px", "num_boards"}
    back = load_rig(out)
    np.testing.assert_allclose(back.cameras["cam1"].K, res.rig.cameras["cam1"].K)
    assert back.cameras["cam0"].num_boards == 12


@pytest.mark.parametrize("spin", [0.0, np.pi])
def test_origin_square_resolves_180_degree_turn(spin):
    cam = syn.two_camera_rig()["cam0"]
    rng = np.random.default_rng(1)
    R = np.array([[np.cos(spin), -np.sin(spin), 0], [np.sin(spin), np.cos(spin), 0], [0, 0, 1]])
    T = make_T(R, [0.0, 0.0, 0.5]) @ make_T(np.eye(3), -BOARD.center())
    img = syn.render_board(cam, T, BOARD, rng=rng)
    corners = cal.detect_board(img, BOARD)
    expected = CameraModel("c", cam.width, cam.height, cam.K, cam.dist, T).project(BOARD.object_points())
    assert corners is not None
    assert np.abs(corners - expected).max() < 0.5


def test_too_few_boards_names_session_and_camera(tmp_path):
    raw = tmp_path / "raw"
    syn.write_calibration_session(raw, "calib_bad", syn.two_camera_rig(), BOARD, num_views=3, seed=0)
    with pytest.raises(DataError) as err:
        cal.calibrate_session(raw, "calib_bad")
    assert "calib_bad" in str(err.value) and "cam0" in str(err.value)
    assert err.value.field == "cameras.cam0"


def test_missing_camera_folder(tmp_path, session):
    raw, _ = session
    import shutil

    copy = tmp_path / "raw"
    shutil.copytree(raw / "calibration", copy / "calibration")
    shutil.rmtree(copy / "calibration/calib_000/cam1")
    with pytest.raises(DataError) as err:
        cal.calibrate_session(copy, "calib_000")
    assert "cam1" in str(err.value) and err.value.path.endswith("cam1")
