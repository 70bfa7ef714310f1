"""Triangulation: exactness, confidence weighting, N views, noise target, gaps and smoothing."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from pipeline.errors import DataError
from builders import synthetic_rig as syn
from pipeline.geometry import triangulation as tri
from pipeline.geometry.rig import Rig
from pipeline.schema import KEYPOINT_COLUMNS


def _cameras(third=False, dist=(-0.08, 0.03, 0.001, -0.001, 0.0)):
    cams = syn.workspace_rig()
    cams = {n: syn.default_camera(n, c.center_base, [0.5, 0.0, 0.1], width=640, height=480, fx=c.K[0, 0], dist=dist)
            for n, c in cams.items()}
    if third:
        cams["cam2"] = syn.default_camera("cam2", [0.6, 0.9, 0.8], [0.5, 0.0, 0.1], width=640, height=480,
                                          fx=520.0, dist=dist)
    return cams


def _track(frames=60, seed=0):
    R, wrist, aperture = syn.hand_track(frames, np.random.default_rng(seed))
    return syn.hand_keypoints(R, wrist, aperture)


def _table(cams, kp3, noise_px, seed=0, conf=None):
    rng = np.random.default_rng(seed)
    F = len(kp3)
    rows = []
    for c, (name, cam) in enumerate(cams.items()):
        uv = cam.project(kp3) + rng.normal(0, noise_px, (F, 21, 2))
        cf = np.full((F, 21), 0.9) if conf is None else conf[c]
        rows.append(pd.DataFrame({"demo": "d", "camera": name, "frame": np.repeat(np.arange(F), 21),
                                  "timestamp": np.repeat(np.arange(F) / 10.0, 21), "joint": np.tile(np.arange(21), F),
                                  "u": uv[..., 0].ravel(), "v": uv[..., 1].ravel(), "confidence": cf.ravel()}))
    return pd.concat(rows, ignore_index=True)[KEYPOINT_COLUMNS]


def test_noise_free_is_exact_with_distortion_and_three_views():
    cams = _cameras(third=True)
    kp3 = _track()
    pts = tri.triangulate_demo(_table(cams, kp3, 0.0), Rig("s", cams), tri.TriangulationConfig(smooth_window=0))
    assert list(pts.columns) == tri.POINT_COLUMNS
    assert np.abs(tri.points_array(pts) - kp3).max() < 1e-6
    assert (pts["num_views"] == 3).all() and pts["reproj_err_px"].max() < 1e-3


def test_low_confidence_view_is_skipped():
    cams = _cameras(third=True)
    kp3 = _track(frames=10)
    F = len(kp3)
    table = _table(cams, kp3, 0.0, conf=np.stack([np.full((F, 21), 0.9), np.full((F, 21), 0.9), np.full((F, 21), 0.1)]))
    table.loc[table["camera"] == "cam2", "u"] += 40.0  # a wrong but low-confidence detection
    cfg = tri.TriangulationConfig(smooth_window=0)
    pts = tri.triangulate_demo(table, Rig("s", cams), cfg)
    assert np.abs(tri.points_array(pts) - kp3).max() < 1e-6 and (pts["num_views"] == 2).all()
    table.loc[table["camera"] == "cam2", "confidence"] = 0.9  # trusted: caught by its reprojection error
    pts = tri.triangulate_demo(table, Rig("s", cams), cfg)
    assert np.abs(tri.points_array(pts) - kp3).max() < 1e-6 and (pts["num_views"] == 2).all()
    loose = tri.TriangulationConfig(smooth_window=0, max_reproj_px=100.0)  # not caught: the error shows
    pts = tri.triangulate_demo(table, Rig("s", cams), loose)
    assert np.abs(tri.points_array(pts) - kp3).max() > 0.005


def test_one_pixel_noise_meets_the_5mm_target():
    cams = _cameras()
    kp3 = _track(frames=80)
    table = _table(cams, kp3, 1.0, seed=4)
    raw = tri.triangulate_demo(table, Rig("s", cams), tri.TriangulationConfig(smooth_window=0))
    smooth = tri.triangulate_demo(table, Rig("s", cams))
    err_raw = np.linalg.norm(tri.points_array(raw) - kp3, axis=-1)
    err = np.linalg.norm(tri.points_array(smooth) - kp3, axis=-1)
    assert np.median(err) <= 0.005 and np.percentile(err, 90) <= 0.01
    assert np.median(err) < np.median(err_raw)  # smoothing helps
    assert 0.3 < np.nanmedian(raw["reproj_err_px"]) < 1.5


def test_short_gaps_filled_long_gaps_flagged():
    cams = _cameras()
    kp3 = _track(frames=60)
    table = _table(cams, kp3, 0.5)
    short = (table["camera"] == "cam0") & table["frame"].isin([10, 11])
    long_ = (table["camera"] == "cam1") & table["frame"].between(30, 41)
    partial = (table["camera"] == "cam1") & (table["frame"] == 50) & (table["joint"] < 5)
    table.loc[partial, "confidence"] = 0.05
    pts = tri.triangulate_demo(table[~short & ~long_], Rig("s", cams), num_frames=60)
    status = pts.set_index(["frame", "joint"])["status"]
    assert (status.loc[[10, 11]] == tri.STATUS_FILLED).all()
    assert (status.loc[list(range(30, 42))] == tri.STATUS_GAP).all()
    assert status.loc[(50, 0)] == tri.STATUS_FILLED and status.loc[(50, 8)] == tri.STATUS_MEASURED
    X = tri.points_array(pts)
    assert np.isnan(X[30:42]).all() and np.isfinite(X[:30]).all() and np.isfinite(X[42:]).all()
    assert np.linalg.norm(X[10:12] - kp3[10:12], axis=-1).max() < 0.01
    assert pts["timestamp"].notna().all()


def test_batched_dlt_matches_opencv_per_point():
    import cv2

    cams = list(_cameras(dist=(0, 0, 0, 0, 0)).values())
    pts = np.random.default_rng(0).uniform([0.3, -0.2, 0.0], [0.7, 0.2, 0.4], (500, 3))
    uv = np.stack([c.project(pts) for c in cams]) + np.random.default_rng(1).normal(0, 1, (2, 500, 2))
    xy = np.stack([c.undistort_normalized(uv[i]) for i, c in enumerate(cams)])
    P = np.stack([c.T_cam_from_base[:3] for c in cams])
    ours = tri.triangulate_dlt(P, xy, np.ones((2, 500)), reweight_by_depth=False)
    h = cv2.triangulatePoints(P[0], P[1], xy[0].T, xy[1].T)
    np.testing.assert_allclose(ours, (h[:3] / h[3]).T, atol=5e-4)  # same DLT rows; cv2 solves the homogeneous form
    truth_err = np.linalg.norm(ours - pts, axis=1)
    assert np.median(truth_err) < 0.005


def test_unknown_camera_and_single_view():
    cams = _cameras()
    table = _table(cams, _track(frames=5), 0.0)
    with pytest.raises(DataError, match="not in rig"):
        tri.triangulate_demo(table.replace({"camera": {"cam1": "camX"}}), Rig("s", cams))
    with pytest.raises(DataError, match="two cameras"):
        tri.triangulate_demo(table[table["camera"] == "cam0"], Rig("s", cams))


def test_joints_hidden_in_one_camera_fall_back_to_low_confidence_views():
    """A long run where cam1 only guesses some joints (confidence 0.2, 6 px noise): those joints are
    triangulated from both views, weighted, flagged low_confidence and given a larger sigma_m."""
    cams = _cameras()
    kp3 = _track(frames=40)
    F = len(kp3)
    conf = np.full((2, F, 21), 0.9)
    hidden = (slice(5, 35), [5, 9, 13, 17])
    conf[1][hidden] = 0.2
    table = _table(cams, kp3, 1.0, seed=2, conf=conf)
    cam1 = (table["camera"] == "cam1").to_numpy()
    rng = np.random.default_rng(5)
    guessed = cam1 & table["frame"].between(5, 34).to_numpy() & table["joint"].isin([5, 9, 13, 17]).to_numpy()
    table.loc[guessed, ["u", "v"]] += rng.normal(0, 6.0, (guessed.sum(), 2))
    pts = tri.triangulate_demo(table, Rig("s", cams))
    status = pts["status"].to_numpy().reshape(F, 21)
    assert (status[hidden] == tri.STATUS_LOW_CONFIDENCE).all()
    assert (status[:5] == tri.STATUS_MEASURED).all()
    err = np.linalg.norm(tri.points_array(pts) - kp3, axis=-1)
    assert np.isfinite(err).all() and np.median(err[hidden]) < 0.02
    sigma = pts["sigma_m"].to_numpy().reshape(F, 21)
    assert np.isfinite(sigma).all() and np.median(sigma[hidden]) > 2 * np.median(sigma[:5])
    off = tri.triangulate_demo(table, Rig("s", cams), tri.TriangulationConfig(fallback_min_confidence=0.0))
    assert np.isnan(tri.points_array(off)[hidden]).all()  # the hard cut: no point at all
