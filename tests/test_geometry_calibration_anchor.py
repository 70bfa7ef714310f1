"""The anchor view's corners against truth, per camera: the project's detector at least as good as OpenCV's.

The anchor (the board flat on the table, seen obliquely) fixes every camera's base pose. Rendered with the
simulator's cameras, board and anchor pose by the project's ray caster and by an independent OpenCV warp
(bench/calibration_anchor.py), on two seeds, the project's corners must be within a small tolerance of the best
plain-OpenCV detector on every camera, and not far from the truth.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

import calibration_anchor as bench  # noqa: E402

from pipeline.geometry import calibration as cal  # noqa: E402

TOLERANCE_PX = 0.005  # corner RMS the project may lose to the best OpenCV method (rendering noise)


@pytest.fixture(scope="module")
def rows():
    return bench.measure(rigs=("raycast", "warp"), seeds=(0, 1))


def _views(rows):
    return sorted({(r.rig, r.seed, r.camera) for r in rows})


def test_every_method_finds_the_anchor_on_every_camera(rows):
    assert {r.camera for r in rows} == {"cam0", "cam1"}
    assert len(_views(rows)) == 8
    assert all(np.isfinite(r.rms_px) for r in rows), [r for r in rows if not np.isfinite(r.rms_px)]


def test_anchor_corners_at_least_as_good_as_opencv_on_every_camera(rows):
    for view in _views(rows):
        mine = {r.method: r for r in rows if (r.rig, r.seed, r.camera) == view}
        best_cv = min(mine[m].rms_px for m in ("cv_subpix5", "cv_subpix11", "cv_sb"))
        assert mine["project"].rms_px <= best_cv + TOLERANCE_PX, (view, {m: r.rms_px for m, r in mine.items()})
        assert mine["project"].rms_px < 0.05 and mine["project"].max_px < 0.15, (view, mine["project"])


def test_anchor_pnp_with_true_intrinsics_is_millimetre_accurate(rows):
    project = [r for r in rows if r.method == "project"]
    assert max(r.pnp_mm for r in project) < 2.0, project
    assert max(r.pnp_deg for r in project) < 0.08, project
    # On average over the views, no worse than the plain OpenCV baseline (cornerSubPix, 5x5 window).
    baseline = [r for r in rows if r.method == "cv_subpix5"]
    assert np.mean([r.pnp_mm for r in project]) <= np.mean([r.pnp_mm for r in baseline])


def test_grid_line_refinement_is_what_beats_cornersubpix(rows):
    """The same views with the line stage switched off (cornerSubPix alone) are clearly worse on every camera."""
    for view in _views(rows):
        mine = {r.method: r for r in rows if (r.rig, r.seed, r.camera) == view}
        assert mine["project"].rms_px < 0.7 * mine["project_subpix"].rms_px, (view, mine)


def test_a_corner_the_lines_cannot_explain_keeps_its_cornersubpix_position():
    """A flat image has no edges: the line stage leaves the input corners where they are."""
    board = bench.BOARD
    cam = bench.sim_cameras()["cam0"]
    corners = bench.true_corners(cam, bench.anchor_pose(0))
    flat = np.full((cam.height, cam.width), 128, np.uint8)
    np.testing.assert_array_equal(cal.refine_by_grid_lines(flat, corners, board), corners)


def test_line_samples_of_a_large_board_are_taken_in_blocks():
    """A board close to the camera gives more profile samples than one cv2.remap map may hold (32767 rows)."""
    rng = np.random.default_rng(0)
    image = rng.uniform(0, 255, (480, 640)).astype(np.float32)
    pts = rng.uniform([0, 0], [638, 478], (70007, 2))
    x0, y0 = np.floor(pts[:, 0]).astype(int), np.floor(pts[:, 1]).astype(int)
    fx, fy = pts[:, 0] - x0, pts[:, 1] - y0
    expected = (image[y0, x0] * (1 - fx) * (1 - fy) + image[y0, x0 + 1] * fx * (1 - fy)
                + image[y0 + 1, x0] * (1 - fx) * fy + image[y0 + 1, x0 + 1] * fx * fy)
    got = cal._sample_at(image, pts.reshape(7, 10001, 2))
    assert got.shape == (7, 10001)
    np.testing.assert_allclose(got.ravel(), expected, atol=0.05)
