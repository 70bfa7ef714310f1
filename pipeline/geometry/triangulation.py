"""Confidence-weighted multi-view triangulation of hand keypoints, gap filling and smoothing.

Linear (DLT) triangulation in undistorted normalized coordinates over any number of views, solved
for all frames x joints at once (batched 3x3 normal equations of the inhomogeneous DLT; hand points
are never at infinity). Each view contributes two rows
(x P3 - P1, y P3 - P2) scaled by its confidence; views under `min_confidence` get weight 0. A second
pass divides each view's rows by its depth (P3 . X) so the algebraic error approximates the image
error (the standard iteratively reweighted DLT).

Occluded joints: a HaMeR-style regressor still places a hidden joint from the hand prior, with low
confidence and several pixels of error. A joint with fewer than two views at `min_confidence` is
triangulated again from every view at or above `fallback_min_confidence`, weighted by confidence
(status "low_confidence"), so a hand hidden in one camera (fingers under a plate) keeps a 3D point.
Each point carries `sigma_m`, the expected 3D error from the view geometry and a confidence ->
pixel-noise model (sigma_px = `confidence_sigma_px` / confidence), which later stages read as the
point's uncertainty.

Temporal step: interior gaps of at most `max_fill_gap` frames between confident points are filled
by cubic interpolation (PCHIP); frames still empty take the low-confidence point where there is one;
the rest stay NaN with status "gap". Then a Savitzky-Golay filter runs over each contiguous run. Savitzky-Golay because the whole demo is available offline: it is zero-phase (no lag
in the grasp timing, unlike the causal one-euro filter, which is built for interactive latency), and
its local polynomial keeps velocity peaks while averaging white detection noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy.interpolate import PchipInterpolator
from scipy.signal import savgol_filter

from pipeline.errors import DataError
from pipeline.geometry.rig import CameraModel, Rig
from pipeline.schema import NUM_HAND_JOINTS

POINT_COLUMNS = ["demo", "frame", "timestamp", "joint", "x", "y", "z", "reproj_err_px", "num_views", "status",
                 "sigma_m"]
STATUS_MEASURED, STATUS_FILLED, STATUS_GAP = "measured", "filled", "gap"
STATUS_LOW_CONFIDENCE = "low_confidence"  # only low-confidence views (an occluded joint), weighted by confidence


@dataclass(frozen=True)
class TriangulationConfig:
    min_confidence: float = 0.3  # views below this are skipped
    max_reproj_px: float = 8.0  # a triangulated point worse than this is treated as missing
    # Joints without two views at min_confidence: triangulated from all views at or above this
    # (weighted by confidence) and accepted up to fallback_max_reproj_px; 0 disables the fallback.
    fallback_min_confidence: float = 0.05
    fallback_max_reproj_px: float = 25.0
    confidence_sigma_px: float = 0.9  # pixel noise model for sigma_m: sigma_px = this / confidence
    reweight_by_depth: bool = True
    max_fill_gap: int = 3  # frames; longer gaps are flagged, not filled
    smooth_window: int = 7  # Savitzky-Golay window (frames, odd); 0 or 1 disables smoothing
    smooth_order: int = 2


def triangulate_dlt(P: np.ndarray, xy: np.ndarray, weights: np.ndarray, *, reweight_by_depth: bool = True
                    ) -> np.ndarray:
    """Batched weighted DLT.

    P: (C, 3, 4) normalized projection matrices [R|t]; xy: (C, N, 2) undistorted normalized
    coordinates; weights: (C, N) >= 0. Returns (N, 3); NaN where fewer than two views have weight.
    """
    P = np.asarray(P, dtype=np.float64)
    xy = np.asarray(xy, dtype=np.float64)
    w = np.where(np.isfinite(xy).all(axis=-1), np.asarray(weights, dtype=np.float64), 0.0)
    xy = np.nan_to_num(xy)
    C, N = w.shape
    # Each view adds rows r_x = x p3 - p1 and r_y = y p3 - p2 (p_k: rows of P). Their normal matrix
    # r_x^T r_x + r_y^T r_y = (x^2+y^2) p3p3' - x (p3p1'+p1p3') - y (p3p2'+p2p3') + p1p1' + p2p2'
    # is a per-point combination of four constant 4x4 matrices per camera: one GEMM for all points.
    p1, p2, p3 = P[:, 0], P[:, 1], P[:, 2]
    outer = lambda a, b: np.einsum("ci,cj->cij", a, b)
    basis = np.stack([outer(p3, p3), outer(p3, p1) + outer(p1, p3), outer(p3, p2) + outer(p2, p3),
                      outer(p1, p1) + outer(p2, p2)], axis=1).reshape(C * 4, 16)  # (4C, 16)
    x, y = xy[..., 0], xy[..., 1]

    def solve(weight):
        w2 = weight ** 2
        coeffs = np.stack([w2 * (x * x + y * y), -w2 * x, -w2 * y, w2], axis=-1)  # (C, N, 4)
        M = (coeffs.transpose(1, 0, 2).reshape(N, 4 * C) @ basis).reshape(N, 4, 4)
        A, b = M[:, :3, :3], -M[:, :3, 3]
        few = (weight > 0).sum(axis=0) < 2  # singular systems: solved as identity, then discarded
        if few.any():
            A[few] = np.eye(3)
        X = np.linalg.solve(A, b[..., None])[..., 0]
        X[few] = np.nan
        return X

    X = solve(w)
    if reweight_by_depth:
        depth = np.einsum("ck,nk->cn", P[:, 2, :3], X) + P[:, 2, 3][:, None]
        ok = np.isfinite(depth) & (depth > 1e-6)
        X2 = solve(np.where(ok, w / np.where(ok, depth, 1.0), 0.0))
        X = np.where(np.isfinite(X2), X2, X)
    X[(w > 0).sum(axis=0) < 2] = np.nan
    return X


def triangulate_views(cameras: list[CameraModel], uv: np.ndarray, confidence: np.ndarray,
                      config: TriangulationConfig = TriangulationConfig()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(C, N, 2) distorted pixels + (C, N) confidences -> points (N, 3), reprojection RMS px (N,), views (N,)."""
    C, N = confidence.shape
    xy = np.stack([cam.undistort_normalized(uv[c]) for c, cam in enumerate(cameras)])
    P = np.stack([cam.T_cam_from_base[:3, :] for cam in cameras])
    weights = np.where(np.isfinite(confidence) & (confidence >= config.min_confidence), confidence, 0.0)
    X = triangulate_dlt(P, xy, weights, reweight_by_depth=config.reweight_by_depth)
    rms, d2 = _reprojection(cameras, X, uv, weights > 0)
    # With three or more views, a point that reprojects badly drops its worst view once.
    retry = (rms > config.max_reproj_px) & ((weights > 0).sum(axis=0) >= 3)
    if retry.any():
        worst = np.argmax(np.where(weights[:, retry] > 0, d2[:, retry], -1.0), axis=0)
        w2 = weights[:, retry].copy()
        w2[worst, np.arange(retry.sum())] = 0.0
        X[retry] = triangulate_dlt(P, xy[:, retry], w2, reweight_by_depth=config.reweight_by_depth)
        weights = weights.copy()
        weights[:, retry] = w2
        rms, _ = _reprojection(cameras, X, uv, weights > 0)
    return X, rms, (weights > 0).sum(axis=0)


def _reprojection(cameras: list[CameraModel], X: np.ndarray, uv: np.ndarray, used: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """RMS pixel error over used views (N,) and squared error per view (C, N)."""
    N = len(X)
    finite = np.isfinite(X).all(axis=1)
    d2 = np.full((len(cameras), N), np.nan)
    for c, cam in enumerate(cameras):  # one vectorized projection per camera
        if finite.any():
            d2[c, finite] = np.sum((cam.project(X[finite]) - uv[c, finite]) ** 2, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        rms = np.sqrt(np.where(used, np.nan_to_num(d2), 0.0).sum(axis=0) / used.sum(axis=0))
    rms[~finite] = np.nan
    return rms, d2


def point_sigma(cameras: list[CameraModel], X: np.ndarray, confidence: np.ndarray, used: np.ndarray,
                sigma_px_at_full: float) -> np.ndarray:
    """(N,) expected 3D error (m, sqrt of the covariance's trace) of points X (N, 3) triangulated from
    the `used` (C, N) views, each with pixel noise sigma_px_at_full / confidence (first-order
    propagation through the cameras' projections); NaN where fewer than two views are used."""
    N = len(X)
    info = np.zeros((N, 3, 3))
    finite = np.isfinite(X).all(axis=1)
    Xs = np.where(finite[:, None], X, 0.0)
    for c, cam in enumerate(cameras):
        Xc = Xs @ cam.T_cam_from_base[:3, :3].T + cam.T_cam_from_base[:3, 3]
        z = np.where(np.abs(Xc[:, 2]) > 1e-9, Xc[:, 2], 1e-9)
        R = cam.T_cam_from_base[:3, :3]
        # d(x, y)/dX of the pinhole projection, in pixels (fx, fy): rows (f/z) (R_k - (X_k/z) R_3).
        J = np.stack([cam.K[0, 0] * (R[0] - (Xc[:, 0] / z)[:, None] * R[2]),
                      cam.K[1, 1] * (R[1] - (Xc[:, 1] / z)[:, None] * R[2])], axis=1) / z[:, None, None]
        with np.errstate(divide="ignore"):
            w = np.where(used[c] & (confidence[c] > 0), (confidence[c] / sigma_px_at_full) ** 2, 0.0)
        info += w[:, None, None] * np.einsum("nki,nkj->nij", J, J)
    out = np.full(N, np.nan)
    ok = finite & (used.sum(axis=0) >= 2) & (np.linalg.det(info) > 0)
    if ok.any():
        out[ok] = np.sqrt(np.trace(np.linalg.inv(info[ok]), axis1=1, axis2=2))
    return out


def _fill_short_gaps(out: np.ndarray, status: np.ndarray, max_gap: int) -> None:
    """In place: interior NaN gaps of at most `max_gap` frames of out (F, 3) get cubic (PCHIP)
    interpolation from the finite frames and status "filled"."""
    idx = np.flatnonzero(np.isfinite(out).all(axis=1))
    if len(idx) < 2:
        return
    gap_len = np.diff(idx) - 1
    short = (gap_len > 0) & (gap_len <= max_gap)
    fill_mask = np.zeros(len(out), dtype=bool)
    for start, length in zip(idx[:-1][short], gap_len[short]):
        fill_mask[start + 1:start + 1 + length] = True
    if fill_mask.any():
        out[fill_mask] = PchipInterpolator(idx, out[idx], axis=0)(np.flatnonzero(fill_mask))
        status[fill_mask] = STATUS_FILLED


def _fill_and_smooth(series: np.ndarray, valid: np.ndarray, config: TriangulationConfig,
                     fallback: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """series (F, 3) with NaN where invalid -> (filled+smoothed (F, 3), status (F,) str).

    fallback (F, 3): low-confidence points (NaN where none), used where no confident point or short
    fill exists."""
    F = len(series)
    status = np.where(valid, STATUS_MEASURED, STATUS_GAP).astype(object)
    out = np.where(valid[:, None], series, np.nan)
    _fill_short_gaps(out, status, config.max_fill_gap)
    if fallback is not None and np.isfinite(fallback).any():
        low = ~np.isfinite(out).all(axis=1) & np.isfinite(fallback).all(axis=1)
        out[low] = fallback[low]
        status[low] = STATUS_LOW_CONFIDENCE
        _fill_short_gaps(out, status, config.max_fill_gap)  # e.g. a one-frame detector miss inside a hidden run
    window = config.smooth_window
    if window and window > 1:
        out = savgol_runs(out, np.isfinite(out).all(axis=1), window, config.smooth_order)
    return out, status


def savgol_runs(values: np.ndarray, mask: np.ndarray, window: int, order: int) -> np.ndarray:
    """Savitzky-Golay smoothing of (F, ...) values along frames, over each run of `mask` frames on its own, the
    window cut to the run's odd length; runs too short for `order` (and frames outside `mask`) stay as they are."""
    out = values.copy()
    for a, b in true_runs(mask):
        n = b - a
        win = min(window, n if n % 2 else n - 1)
        if win > order + 1:
            out[a:b] = savgol_filter(values[a:b], win, order, axis=0, mode="interp")
    return out


def true_runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) of every run of True in a 1-D mask."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], np.asarray(mask).astype(np.int8), [0]])))
    return list(zip(edges[::2], edges[1::2]))


def triangulate_demo(keypoints: pd.DataFrame, rig: Rig, config: TriangulationConfig = TriangulationConfig(),
                     *, num_frames: int | None = None, timestamps: np.ndarray | None = None) -> pd.DataFrame:
    """KEYPOINT_COLUMNS table of one demo -> POINT_COLUMNS table (one row per frame x joint, base frame).

    Frames are the synchronized reference frames; every frame 0..num_frames-1 gets rows (NaN + "gap"
    where nothing could be measured or filled).
    """
    if keypoints.empty:
        raise DataError("no keypoints to triangulate", field="keypoints")
    demo = str(keypoints["demo"].iloc[0])
    cams = sorted(keypoints["camera"].unique(), key=lambda c: list(rig.cameras).index(c) if c in rig.cameras else 1e9)
    missing = [c for c in cams if c not in rig.cameras]
    if missing:
        raise DataError(f"cameras {missing} are not in rig {rig.session}", demo=demo, field="camera")
    if len(cams) < 2:
        raise DataError("need keypoints from at least two cameras", demo=demo, field="camera")
    F = int(num_frames if num_frames is not None else keypoints["frame"].max() + 1)
    C, J = len(cams), NUM_HAND_JOINTS
    uv = np.full((C, F, J, 2), np.nan)
    conf = np.zeros((C, F, J))
    cam_index = keypoints["camera"].map({c: i for i, c in enumerate(cams)}).to_numpy()
    fr = keypoints["frame"].to_numpy(dtype=np.int64)
    jt = keypoints["joint"].to_numpy(dtype=np.int64)
    inside = (fr >= 0) & (fr < F)
    uv[cam_index[inside], fr[inside], jt[inside]] = keypoints[["u", "v"]].to_numpy(np.float64)[inside]
    conf[cam_index[inside], fr[inside], jt[inside]] = keypoints["confidence"].to_numpy(np.float64)[inside]
    models = [rig.cameras[c] for c in cams]
    uv_flat, conf_flat = uv.reshape(C, F * J, 2), conf.reshape(C, F * J)
    X, rms, views = triangulate_views(models, uv_flat, conf_flat, config)
    used = np.isfinite(conf_flat) & (conf_flat >= config.min_confidence)
    valid = np.isfinite(X).all(axis=-1) & (rms <= config.max_reproj_px)
    sigma = point_sigma(models, X, conf_flat, used, config.confidence_sigma_px)
    low_X = np.full_like(X, np.nan)
    if config.fallback_min_confidence > 0:
        # Joints without two confident views: every view down to the fallback threshold, weighted.
        retry = (used.sum(axis=0) < 2) & ((np.isfinite(conf_flat) & (conf_flat >= config.fallback_min_confidence)).sum(axis=0) >= 2)
        if retry.any():
            low_cfg = TriangulationConfig(min_confidence=config.fallback_min_confidence,
                                          max_reproj_px=config.fallback_max_reproj_px,
                                          reweight_by_depth=config.reweight_by_depth)
            Xl, rms_l, views_l = triangulate_views(models, uv_flat[:, retry], conf_flat[:, retry], low_cfg)
            good = np.isfinite(Xl).all(axis=1) & (rms_l <= config.fallback_max_reproj_px)
            idx = np.flatnonzero(retry)[good]
            low_X[idx], rms[idx], views[idx] = Xl[good], rms_l[good], views_l[good]
            low_used = conf_flat[:, idx] >= config.fallback_min_confidence
            sigma[idx] = point_sigma(models, Xl[good], conf_flat[:, idx], low_used, config.confidence_sigma_px)
    X, rms, views, sigma = X.reshape(F, J, 3), rms.reshape(F, J), views.reshape(F, J), sigma.reshape(F, J)
    valid, low_X = valid.reshape(F, J), low_X.reshape(F, J, 3)
    smoothed = np.empty_like(X)
    status = np.empty((F, J), dtype=object)
    for j in range(J):  # one time series per joint
        smoothed[:, j], status[:, j] = _fill_and_smooth(X[:, j], valid[:, j], config, low_X[:, j])
    measured = (status == STATUS_MEASURED) | (status == STATUS_LOW_CONFIDENCE)
    sigma = np.where(measured, sigma, np.nan)
    for j in range(J):  # filled frames: the uncertainty of the points they were interpolated between
        known = np.isfinite(sigma[:, j])
        fill = status[:, j] == STATUS_FILLED
        if fill.any() and known.any():
            sigma[fill, j] = np.interp(np.flatnonzero(fill), np.flatnonzero(known), sigma[known, j])
    reported = valid | (status == STATUS_LOW_CONFIDENCE)
    if timestamps is None:
        ref_ts = keypoints[keypoints["camera"] == cams[0]].groupby("frame")["timestamp"].first()
        timestamps = np.array(ref_ts.reindex(np.arange(F)).to_numpy(dtype=float))
        known = np.isfinite(timestamps)
        if (~known).any() and known.sum() >= 2:  # frames without detections: the clock's linear fit
            slope, offset = np.polyfit(np.flatnonzero(known), timestamps[known], 1)
            timestamps[~known] = slope * np.flatnonzero(~known) + offset
    return pd.DataFrame({
        "demo": demo, "frame": np.repeat(np.arange(F, dtype=np.int32), J),
        "timestamp": np.repeat(np.asarray(timestamps, dtype=float), J),
        "joint": np.tile(np.arange(J, dtype=np.int8), F),
        "x": smoothed[..., 0].ravel(), "y": smoothed[..., 1].ravel(), "z": smoothed[..., 2].ravel(),
        "reproj_err_px": np.where(reported, rms, np.nan).ravel(), "num_views": views.ravel().astype(np.int8),
        "status": status.ravel().astype(str), "sigma_m": sigma.ravel()})[POINT_COLUMNS]


def points_array(points: pd.DataFrame) -> np.ndarray:
    """POINT_COLUMNS table -> (F, 21, 3) array (NaN in gaps)."""
    F = int(points["frame"].max()) + 1
    out = np.full((F, NUM_HAND_JOINTS, 3), np.nan)
    out[points["frame"].to_numpy(), points["joint"].to_numpy()] = points[["x", "y", "z"]].to_numpy(float)
    return out
