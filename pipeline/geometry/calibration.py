"""Camera calibration from checkerboard captures: intrinsics, base-frame extrinsics, joint refinement.

Steps (per session, see docs/geometry.md):
1. detect the board in every `<camera>/board_*.png` (findChessboardCorners + cornerSubPix, the sub-pixel
   window of each corner half its observed spacing to its grid neighbours; then every corner moved to the
   intersection of its row's and column's edge lines, each fitted along the whole board: refine_by_grid_lines)
   and fix the 180-degree corner-order ambiguity with `board.origin_square`;
2. `cv2.calibrateCamera` per camera (views with outlying error dropped once), then once more with the
   anchor view added, so the intrinsics and the anchor pose are fitted together;
3. `cv2.solvePnP` + `cv2.solvePnPRefineLM` on `<camera>/anchor.png` -> T_cam_from_base via
   `anchor.T_base_from_board` (which must be rigid, see `check_rigid`);
4. joint refinement with `cv2.stereoCalibrate` of every camera against the reference camera on the
   views both saw at the same time (same file name, anchor included), accepted only when the shared
   views really were simultaneous (stereo RMS under a threshold); then the reference camera's base
   pose is re-solved from all cameras' anchor corners at once. When the refinement is dropped, the
   result says so (`stereo_refined`, `warnings`) and why, and a warning is logged.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
from scipy.optimize import least_squares
from threadpoolctl import threadpool_limits
from tqdm import tqdm

from pipeline.errors import DataError
from pipeline.geometry.rig import CameraModel, Rig, make_T, write_rig
from pipeline.io.names import child
# The session's raw description lives in pipeline.io (the raw-tree scan reads it too); its names stay importable here.
from pipeline.io.session import RIGID_TOLERANCE, BoardSpec, SessionSpec, check_rigid, read_session  # noqa: F401

log = logging.getLogger(__name__)
# OpenCV's stereoCalibrate solves through the OpenBLAS bundled with cv2, whose result depends in the last bits on
# its thread count (OMP_NUM_THREADS / OPENBLAS_NUM_THREADS, or the core count); the LM refinement after it turns
# that into ~1e-10 of the extrinsics. Calibration runs with every BLAS pool at one thread, so the same images
# give a bit-identical rig whatever the environment's thread settings (tests/test_geometry_calibration_determinism.py).
CALIBRATION_BLAS_THREADS = 1

@dataclass(frozen=True)
class CalibrationConfig:
    min_boards: int = 6  # fewer detected free-hand views than this is an error
    fix_k3: bool = True  # k3 is poorly constrained at low resolution; k1, k2, p1, p2 are fitted
    outlier_factor: float = 3.0  # drop views whose RMS exceeds this multiple of the median ...
    outlier_floor_px: float = 0.5  # ... and this absolute level, then refit
    refine_jointly: bool = True
    max_joint_rms_px: float = 1.0  # stereo refinement is kept only below this RMS (simultaneous views)
    min_shared_views: int = 3
    # Even x even boards only (origin colour can't fix the 180-degree order): when uprightness ties,
    # keep the camera on the +x (front) side of the robot base.
    symmetric_board_front_prior: bool = True
    show_progress: bool = False


@dataclass(frozen=True)
class CameraCalibration:
    camera: CameraModel
    board_views: list[str]
    rejected_views: list[str]
    undetected_views: list[str]
    anchor_rms_px: float
    anchor_ambiguous: bool = False  # 180-degree symmetric board seen so that uprightness can't decide


@dataclass(frozen=True)
class CalibrationResult:
    rig: Rig
    per_camera: dict[str, CameraCalibration]
    joint_refinement: dict[str, float | None] = field(default_factory=dict)  # camera -> stereo RMS, None if not used
    stereo_refined: bool = False  # True when at least one camera pair was refined jointly
    stereo_reason: str | None = None  # why the joint refinement was dropped (for some or all cameras)
    warnings: list[str] = field(default_factory=list)

    def metadata(self) -> dict:
        """JSON-friendly summary for asset metadata and checks."""
        return {"stereo_refined": self.stereo_refined, "stereo_reason": self.stereo_reason,
                "joint_refinement_rms_px": dict(self.joint_refinement), "warnings": list(self.warnings)}


# --- Detection ---------------------------------------------------------------------------------

def _sample(gray: np.ndarray, uv: np.ndarray) -> np.ndarray:
    maps = uv.astype(np.float32).reshape(-1, 1, 2)
    return cv2.remap(gray.astype(np.float32), maps, None, cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE).ravel()


def board_is_symmetric(board: BoardSpec) -> bool:
    """True when a 180-degree turn maps the board onto itself (even x even squares): colour can't tell."""
    return (board.cols + board.rows) % 2 == 0


def orient_corners(gray: np.ndarray, corners: np.ndarray, board: BoardSpec) -> np.ndarray:
    """Reverse the corner order when the square outside corner (0,0) has the wrong colour."""
    s = board.square_m
    H, _ = cv2.findHomography(board.object_points()[:, :2], corners, 0)
    offsets = np.array([[dx, dy] for dx in (-0.2, 0.0, 0.2) for dy in (-0.2, 0.0, 0.2)]) * s

    def mean_at(center):
        pts = cv2.perspectiveTransform((center + offsets).reshape(-1, 1, 2), H).reshape(-1, 2)
        return _sample(gray, pts).mean()

    origin = mean_at(np.array([-s / 2, -s / 2]))
    neighbours = (mean_at(np.array([s / 2, -s / 2])) + mean_at(np.array([-s / 2, s / 2]))) / 2
    origin_is_black = origin < neighbours
    return corners if origin_is_black == board.origin_black else corners[::-1].copy()


SUBPIX_WINDOW_FRACTION = 0.5  # cornerSubPix half-window = this x the corner's spacing (corner_spacing)
CLEARANCE_FACTOR = 1.25  # spacing cap: this x the height of the corner's grid cells
SUBPIX_WINDOW_RANGE = (2, 11)  # clipped to this many pixels


def corner_spacing(corners: np.ndarray, board: BoardSpec) -> np.ndarray:
    """(cols*rows,) pixel spacing of each corner: the distance to its nearest grid neighbour, capped by
    CLEARANCE_FACTOR x the smallest height of the grid cells it belongs to (|a x b| / max(|a|, |b|) for the
    cell's sides a, b), so that a strongly foreshortened or sheared cell does not get a window that
    reaches the edges of the next corners."""
    grid = np.asarray(corners, dtype=np.float64).reshape(board.rows, board.cols, 2)
    along_row = np.linalg.norm(np.diff(grid, axis=1), axis=-1)  # (rows, cols-1)
    along_col = np.linalg.norm(np.diff(grid, axis=0), axis=-1)  # (rows-1, cols)
    out = np.full((board.rows, board.cols), np.inf)
    out[:, :-1] = np.minimum(out[:, :-1], along_row)
    out[:, 1:] = np.minimum(out[:, 1:], along_row)
    out[:-1] = np.minimum(out[:-1], along_col)
    out[1:] = np.minimum(out[1:], along_col)
    a = grid[:-1, 1:] - grid[:-1, :-1]  # (rows-1, cols-1) cell side along a row
    b = grid[1:, :-1] - grid[:-1, :-1]  # cell side along a column
    area = np.abs(a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0])
    height = CLEARANCE_FACTOR * area / np.maximum(np.maximum(np.linalg.norm(a, axis=-1),
                                                             np.linalg.norm(b, axis=-1)), 1e-9)
    for dr in (0, 1):
        for dc in (0, 1):
            view = out[dr:board.rows - 1 + dr, dc:board.cols - 1 + dc]
            np.minimum(view, height, out=view)
    return out.ravel()


def subpix_windows(corners: np.ndarray, board: BoardSpec) -> np.ndarray:
    """Per-corner cornerSubPix half-window: half the corner's own spacing (corner_spacing), so that a board
    seen small or obliquely (the anchor on the table) gets small windows on its far side, larger ones elsewhere."""
    lo, hi = SUBPIX_WINDOW_RANGE
    return np.clip(np.round(SUBPIX_WINDOW_FRACTION * corner_spacing(corners, board)), lo, hi).astype(int)


def refine_corners(gray: np.ndarray, corners: np.ndarray, board: BoardSpec) -> np.ndarray:
    """cornerSubPix with a window sized from each corner's observed spacing (subpix_windows)."""
    corners = np.asarray(corners, dtype=np.float32).reshape(-1, 2)
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
    windows = subpix_windows(corners, board)
    out = corners.copy()
    for half in np.unique(windows):
        idx = np.flatnonzero(windows == half)
        out[idx] = cv2.cornerSubPix(gray, corners[idx].reshape(-1, 1, 2).copy(), (int(half), int(half)), (-1, -1),
                                    criteria).reshape(-1, 2)
    return out


# Grid-line refinement (after cornerSubPix): every corner is the intersection of its row's and its column's edge
# line, each fitted to the edge profiles of the whole line (the board's outer squares included), so that a corner
# is located from some ten squares' edges rather than the pixels of one small window.
LINE_PROFILE_HALF_FRACTION = 0.25  # edge profile half-length = this x the spacing to the neighbouring lines
LINE_SEGMENT_RANGE = (0.3, 0.7)  # the part of each square's side that is sampled (clear of the corners' X)
LINE_STEP_PX = 0.5  # sampling step along and across the edge
LINE_DEGREE = 2  # each grid line is a polynomial of this degree (2: the bend of mild lens distortion)
LINE_PASSES = 3  # profiles are re-centred on the refined grid this many times
LINE_MAX_SHIFT_PX = 1.0  # a corner the lines move further than this from cornerSubPix keeps cornerSubPix's


def _sample_at(image: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Bilinear samples of `image` at pts (..., 2), in blocks (cv2.remap takes maps of under 32767 rows)."""
    flat = pts.reshape(-1, 2).astype(np.float32)
    width = 256
    padded = np.concatenate([flat, np.zeros(((-len(flat)) % width, 2), np.float32)]).reshape(-1, width, 2)
    out = [cv2.remap(image, padded[i:i + 16384], None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
           for i in range(0, len(padded), 16384)]
    return np.concatenate(out).reshape(-1)[:len(flat)].reshape(pts.shape[:-1])


def _edge_points(gx: np.ndarray, gy: np.ndarray, points: np.ndarray, half: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Edge points along L polylines `points` (L, K, 2): on each segment, profiles across it (half-length
    `half[l, k]`, symmetric about the segment) give the centroid of |gradient . normal|. Returns the points
    (N, 2), their weights (the profiles' summed gradient, per unit length of the segment) and their line (N,)."""
    lo, hi = LINE_SEGMENT_RANGE
    L = points.shape[0]
    d = np.diff(points, axis=1).reshape(-1, 2)
    a = points[:, :-1].reshape(-1, 2)
    line = np.repeat(np.arange(L), points.shape[1] - 1)
    half = half.reshape(-1)
    length = np.linalg.norm(d, axis=1)
    use = (length >= 4 * LINE_STEP_PX) & (half >= LINE_STEP_PX)
    if not use.any():
        return np.zeros((0, 2)), np.zeros(0), np.zeros(0, int)
    a, d, length, half, line = a[use], d[use] / length[use, None], length[use], half[use], line[use]
    normal = np.stack([-d[:, 1], d[:, 0]], axis=1)
    n_along = int(np.ceil((hi - lo) * length.max() / LINE_STEP_PX))
    n_across = 2 * int(np.ceil(half.max() / LINE_STEP_PX)) + 1  # odd: symmetric about the segment
    along = (lo + (hi - lo) * (np.arange(n_along) + 0.5) / n_along)[None, :] * length[:, None]  # (K, A)
    across = np.linspace(-1.0, 1.0, n_across)[None, :] * half[:, None]  # (K, M)
    base = a[:, None, :] + along[..., None] * d[:, None, :]  # (K, A, 2)
    pts = base[:, :, None, :] + across[:, None, :, None] * normal[:, None, None, :]  # (K, A, M, 2)
    sx, sy = _sample_at(gx, pts), _sample_at(gy, pts)
    w = np.abs(sx * normal[:, None, None, 0] + sy * normal[:, None, None, 1])
    total = w.sum(axis=2)  # (K, A)
    ok = total > 1e-6
    centre = np.einsum("kam,km->ka", w, across) / np.where(ok, total, 1.0)
    edge = base + centre[..., None] * normal[:, None, :]
    weight = total * (length[:, None] / length.max())  # profiles are denser on shorter segments
    return edge[ok], weight[ok], np.broadcast_to(line[:, None], ok.shape)[ok]


def _fit_line(points: np.ndarray, weights: np.ndarray, start: np.ndarray, end: np.ndarray) -> np.ndarray | None:
    """Weighted polynomial v(u) of degree LINE_DEGREE in the frame of the chord start -> end, as one row
    [start (2), d (2), scale, coefficients (highest power first)], or None with too few edge points."""
    d = (end - start) / max(float(np.linalg.norm(end - start)), 1e-9)
    n = np.array([-d[1], d[0]])
    u, v = (points - start) @ d, (points - start) @ n
    if len(u) <= 2 * (LINE_DEGREE + 1):
        return None
    scale = max(float(np.abs(u).max()), 1.0)
    sw = np.sqrt(weights)
    coef = np.linalg.lstsq(np.vander(u / scale, LINE_DEGREE + 1) * sw[:, None], v * sw, rcond=None)[0]
    return np.concatenate([start, d, [scale], coef])


def _point_and_tangent(lines: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For rows of `lines` (..., 5 + degree + 1) and points x (..., 2): the curve point at x's abscissa and
    the unit tangent there."""
    start, d, scale, coef = lines[..., 0:2], lines[..., 2:4], lines[..., 4], lines[..., 5:]
    n = np.stack([-d[..., 1], d[..., 0]], axis=-1)
    u = np.sum((x - start) * d, axis=-1)
    z = u / scale
    v, dv = np.zeros_like(z), np.zeros_like(z)
    for i in range(coef.shape[-1]):  # Horner for v(z) and v'(z)
        dv = dv * z + v
        v = v * z + coef[..., i]
    tangent = d + (dv / scale)[..., None] * n
    tangent /= np.linalg.norm(tangent, axis=-1, keepdims=True)
    return start + u[..., None] * d + v[..., None] * n, tangent


def _intersections(row_lines: np.ndarray, col_lines: np.ndarray, x: np.ndarray, iterations: int = 4) -> np.ndarray:
    """(R, C, 2) intersections of row line r and column line c, from x (R, C, 2) (NaN where parallel)."""
    R, C = x.shape[:2]
    rows = np.broadcast_to(row_lines[:, None, :], (R, C, row_lines.shape[-1]))
    cols = np.broadcast_to(col_lines[None, :, :], (R, C, col_lines.shape[-1]))
    for _ in range(iterations):
        p1, t1 = _point_and_tangent(rows, x)
        p2, t2 = _point_and_tangent(cols, x)
        det = t1[..., 1] * t2[..., 0] - t1[..., 0] * t2[..., 1]  # det [t1, -t2]
        b = p2 - p1
        s = (b[..., 1] * t2[..., 0] - b[..., 0] * t2[..., 1]) / np.where(np.abs(det) < 1e-6, np.nan, det)
        x = p1 + s[..., None] * t1
    return x


def _grid_lines(gx, gy, grid: np.ndarray) -> np.ndarray:
    """One fitted line per row of `grid` (R, C, 2), extended by one square at both ends (the outer squares);
    a row of NaN where a line has too few edge points."""
    R = len(grid)
    ext = np.concatenate([2 * grid[:, :1] - grid[:, 1:2], grid, 2 * grid[:, -1:] - grid[:, -2:-1]], axis=1)
    gap = np.full(ext.shape[:2], np.inf)  # distance of each point to the neighbouring lines
    step = np.linalg.norm(np.diff(ext, axis=0), axis=-1)  # (R-1, C+2)
    gap[:-1] = np.minimum(gap[:-1], step)
    gap[1:] = np.minimum(gap[1:], step)
    half = LINE_PROFILE_HALF_FRACTION * np.minimum(gap[:, :-1], gap[:, 1:])
    edge, weight, owner = _edge_points(gx, gy, ext, half)
    lines = np.full((R, 6 + LINE_DEGREE), np.nan)
    for r in range(R):
        mine = owner == r
        line = _fit_line(edge[mine], weight[mine], grid[r, 0], grid[r, -1])
        if line is not None:
            lines[r] = line
    return lines


def refine_by_grid_lines(gray: np.ndarray, corners: np.ndarray, board: BoardSpec) -> np.ndarray:
    """Corners (cols*rows, 2) moved to the intersections of their row and column edge lines (see above); a
    corner whose lines are missing or would move it over LINE_MAX_SHIFT_PX keeps its input position."""
    start = np.asarray(corners, dtype=np.float64).reshape(board.rows, board.cols, 2)
    g = gray.astype(np.float32)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
    grid = start.copy()
    for _ in range(LINE_PASSES):
        rows = _grid_lines(gx, gy, grid)
        cols = _grid_lines(gx, gy, grid.transpose(1, 0, 2))
        with np.errstate(invalid="ignore"):
            x = _intersections(rows, cols, grid)
            ok = np.isfinite(x).all(axis=-1) & (np.linalg.norm(x - start, axis=-1) <= LINE_MAX_SHIFT_PX)
        grid = np.where(ok[..., None], x, start)
    return grid.reshape(-1, 2)


def detect_board(gray: np.ndarray, board: BoardSpec, *, grid_lines: bool = True) -> np.ndarray | None:
    """(cols*rows, 2) sub-pixel corners in the board's object-point order, or None. `grid_lines=False` stops
    after cornerSubPix (without refine_by_grid_lines; for comparisons)."""
    pattern = (board.cols, board.rows)
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, corners = cv2.findChessboardCorners(gray, pattern, flags=flags)
    if not found:  # small boards at low resolution: retry on a 2x upscaled image
        big = cv2.resize(gray, None, fx=2, fy=2, interpolation=cv2.INTER_CUBIC)
        found, corners = cv2.findChessboardCorners(big, pattern, flags=flags)
        if found:
            corners = (corners + 0.5) / 2 - 0.5
        else:  # last resort: the sector-based detector (then refined like the others)
            found, corners = cv2.findChessboardCornersSB(gray, pattern, flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
            if not found:
                return None
    corners = refine_corners(gray, corners.reshape(-1, 2).astype(np.float32), board)
    if grid_lines:
        corners = refine_by_grid_lines(gray, corners, board)
    return orient_corners(gray, corners.astype(np.float64), board)


def _read_gray(path: Path, size: tuple[int, int], session: str, camera: str) -> np.ndarray:
    if not path.is_file():
        raise DataError(f"image is missing (session {session}, camera {camera})", path=path,
                        field=f"cameras.{camera}")
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise DataError(f"unreadable image (session {session}, camera {camera})", path=path,
                        field=f"cameras.{camera}")
    if (img.shape[1], img.shape[0]) != size:
        raise DataError(f"image is {img.shape[1]}x{img.shape[0]}, session says {size[0]}x{size[1]}",
                        path=path, field=f"cameras.{camera}.width")
    return img


def detect_camera_views(spec: SessionSpec, camera: str, *, show_progress: bool = False
                        ) -> tuple[dict[str, np.ndarray], list[str], np.ndarray]:
    """Detected free-hand views {file name: corners}, undetected names, and the anchor corners."""
    folder = child(spec.path, camera, field="cameras")
    if not folder.is_dir():
        raise DataError(f"camera folder is missing (session {spec.session}, camera {camera})", path=folder,
                        field=f"cameras.{camera}")
    size = spec.cameras[camera]
    names = sorted(p.name for p in folder.glob("board_*.png"))
    detected, undetected = {}, []
    for name in tqdm(names, desc=f"{spec.session}/{camera} boards", disable=not show_progress):
        corners = detect_board(_read_gray(folder / name, size, spec.session, camera), spec.board)
        if corners is None:
            undetected.append(name)
        else:
            detected[name] = corners
    anchor_path = child(folder, spec.anchor_image, field="anchor.image")
    anchor = detect_board(_read_gray(anchor_path, size, spec.session, camera), spec.board)
    if anchor is None:
        raise DataError(f"board not found in the anchor image (session {spec.session}, camera {camera})",
                        path=anchor_path, field=f"cameras.{camera}")
    return detected, undetected, anchor


# --- Calibration -------------------------------------------------------------------------------

def _calibrate(obj: np.ndarray, views: dict[str, np.ndarray], size: tuple[int, int], flags: int):
    names = list(views)
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(
        [obj.astype(np.float32)] * len(names), [views[n].astype(np.float32) for n in names], size, None, None,
        flags=flags, criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12))
    errors = {}
    for n, r, t in zip(names, rvecs, tvecs):
        proj, _ = cv2.projectPoints(obj, r, t, K, dist)
        errors[n] = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - views[n]) ** 2, axis=1))))
    return float(rms), K, dist.ravel()[:5], errors


def _rms_with(K, dist, obj, views: dict[str, np.ndarray]) -> float:
    """Reprojection RMS of all views with fixed intrinsics and per-view PnP poses."""
    sq, count = 0.0, 0
    for corners in views.values():
        ok, r, t = cv2.solvePnP(obj, corners, K, dist, flags=cv2.SOLVEPNP_ITERATIVE)
        proj, _ = cv2.projectPoints(obj, r, t, K, dist)
        sq += float(np.sum((proj.reshape(-1, 2) - corners) ** 2))
        count += len(corners)
    return float(np.sqrt(sq / max(count, 1)))


def _anchor_pose(obj, corners, K, dist, T_base_from_board) -> tuple[np.ndarray, float]:
    ok, r, t = cv2.solvePnP(obj, corners, K, dist, flags=cv2.SOLVEPNP_IPPE)
    r, t = cv2.solvePnPRefineLM(obj, corners, K, dist, r, t)
    proj, _ = cv2.projectPoints(obj, r, t, K, dist)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - corners) ** 2, axis=1))))
    T_cam_from_board = make_T(cv2.Rodrigues(r)[0], t)
    return T_cam_from_board @ np.linalg.inv(T_base_from_board), rms


def calibrate_session(raw_root: str | Path, session: str, config: CalibrationConfig = CalibrationConfig()
                      ) -> CalibrationResult:
    """Calibrate every camera of `data/raw/calibration/<session>/` into a base-frame rig (BLAS pinned to
    CALIBRATION_BLAS_THREADS threads: the result does not depend on the thread settings)."""
    with threadpool_limits(limits=CALIBRATION_BLAS_THREADS):
        return _calibrate_session(raw_root, session, config)


def _calibrate_session(raw_root: str | Path, session: str, config: CalibrationConfig) -> CalibrationResult:
    spec = read_session(raw_root, session)
    obj = spec.board.object_points()
    flags = cv2.CALIB_FIX_K3 if config.fix_k3 else 0
    per_camera: dict[str, CameraCalibration] = {}
    detections: dict[str, dict[str, np.ndarray]] = {}
    anchors: dict[str, np.ndarray] = {}
    for cam in spec.cameras:
        views, undetected, anchor = detect_camera_views(spec, cam, show_progress=config.show_progress)
        if len(views) < config.min_boards:
            raise DataError(f"too few board detections in session {spec.session}, camera {cam}: "
                            f"{len(views)} of {len(views) + len(undetected)} images (need {config.min_boards})",
                            path=child(spec.path, cam, field="cameras"), field=f"cameras.{cam}")
        size = spec.cameras[cam]
        _, K, dist, errors = _calibrate(obj, views, size, flags)
        median = float(np.median(list(errors.values())))
        rejected = [n for n, e in errors.items() if e > max(config.outlier_factor * median, config.outlier_floor_px)]
        if rejected and len(views) - len(rejected) >= config.min_boards:
            views = {n: c for n, c in views.items() if n not in rejected}
            _, K, dist, errors = _calibrate(obj, views, size, flags)
        else:
            rejected = []
        # The anchor view joins the intrinsics fit: one more (oblique, table-level) view of the board.
        _, K, dist, _ = _calibrate(obj, {**views, spec.anchor_image: anchor}, size, flags)
        T, anchor_rms = _anchor_pose(obj, anchor, K, dist, spec.T_base_from_board)
        ambiguous = False
        if board_is_symmetric(spec.board):
            # Colour cannot tell a 180-degree turn of an even x even board: keep the upright camera
            # (image "down" closest to the base frame's -z); flagged when both are equally upright.
            T2, rms2 = _anchor_pose(obj, anchor[::-1].copy(), K, dist, spec.T_base_from_board)
            down = lambda T_: float(T_[:3, :3].T[:, 1] @ np.array([0.0, 0.0, -1.0]))
            ambiguous = abs(down(T) - down(T2)) < 0.2
            if ambiguous and config.symmetric_board_front_prior:
                # Tie (board flat on the table): the robot faces +x, cameras watch it from the front.
                centre_x = lambda T_: float((-T_[:3, :3].T @ T_[:3, 3])[0])
                take_second = centre_x(T2) > centre_x(T)
            else:
                take_second = down(T2) > down(T)
            if take_second:
                T, anchor_rms, anchor = T2, rms2, anchor[::-1].copy()
        model = CameraModel(cam, size[0], size[1], K, dist, T, rms_px=_rms_with(K, dist, obj, views),
                            num_boards=len(views))
        per_camera[cam] = CameraCalibration(model, sorted(views), rejected, undetected, anchor_rms, ambiguous)
        detections[cam], anchors[cam] = views, anchor
    joint: dict[str, float | None] = {cam: None for cam in spec.cameras}
    dropped: list[str] = []
    if not config.refine_jointly:
        reason = "joint refinement disabled (CalibrationConfig.refine_jointly=False)"
    elif len(spec.cameras) < 2:
        reason = "only one camera: no stereo refinement"
    else:
        per_camera, joint, dropped = _refine_jointly(spec, per_camera, detections, anchors, config)
        reason = "; ".join(dropped) or None
    refined = any(v is not None for v in joint.values())
    warnings = []
    if dropped or (config.refine_jointly and not refined):
        warnings.append(f"session {spec.session}: stereo refinement dropped: {reason}")
        for text in warnings:
            log.warning(text)
    rig = Rig(session=spec.session, cameras={c: per_camera[c].camera for c in spec.cameras})
    return CalibrationResult(rig=rig, per_camera=per_camera, joint_refinement=joint, stereo_refined=refined,
                             stereo_reason=reason, warnings=warnings)


def _refine_jointly(spec, per_camera, detections, anchors, config):
    obj = spec.board.object_points().astype(np.float32)
    cams = list(spec.cameras)
    ref = cams[0]
    ref_model = per_camera[ref].camera
    joint: dict[str, float | None] = {c: None for c in cams}
    relative = {ref: np.eye(4)}  # T_cam_from_ref
    models = {c: per_camera[c].camera for c in cams}
    # Intrinsics come from the many single-camera views; the stereo step estimates only R, t.
    stereo_flags = cv2.CALIB_FIX_INTRINSIC
    dropped: list[str] = []  # why a camera pair was left out, in words
    for cam in cams[1:]:
        shared = sorted(set(detections[ref]) & set(detections[cam]))
        if len(shared) < config.min_shared_views:
            dropped.append(f"{ref}-{cam}: {len(shared)} board views with the same file name in both cameras "
                           f"(need {config.min_shared_views})")
            continue
        pts_ref = [detections[ref][n].astype(np.float32) for n in shared] + [anchors[ref].astype(np.float32)]
        pts_cam = [detections[cam][n].astype(np.float32) for n in shared] + [anchors[cam].astype(np.float32)]
        m = models[cam]
        rms, K1, d1, K2, d2, R, t, _, _ = cv2.stereoCalibrate(
            [obj] * len(pts_ref), pts_ref, pts_cam, ref_model.K.copy(), ref_model.dist.copy(), m.K.copy(),
            m.dist.copy(), (m.width, m.height), flags=stereo_flags,
            criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12))
        if rms > config.max_joint_rms_px:  # the shared file names were not simultaneous captures
            dropped.append(f"{ref}-{cam}: stereo RMS {rms:.2f} px over {len(shared)} shared views exceeds "
                           f"{config.max_joint_rms_px:g} px: views with the same file name were probably not "
                           f"taken at the same instant")
            continue
        joint[cam] = float(rms)
        relative[cam] = make_T(R, t)
        models[cam] = replace(m, K=K2, dist=d2.ravel()[:5])
        if joint.get(ref) is None:  # the reference intrinsics from its first accepted pair
            models[ref] = replace(models[ref], K=K1, dist=d1.ravel()[:5])
            joint[ref] = float(rms)
    linked = [c for c in cams if c in relative]
    if len(linked) < 2:
        return per_camera, joint, dropped
    # Base pose of the reference camera from every linked camera's anchor corners at once.
    start = models[ref].T_cam_from_base

    def residuals(x):
        T_ref = make_T(cv2.Rodrigues(x[:3])[0], x[3:])
        out = []
        for c in linked:
            T = relative[c] @ T_ref @ spec.T_base_from_board
            proj, _ = cv2.projectPoints(obj.astype(np.float64), cv2.Rodrigues(T[:3, :3])[0], T[:3, 3],
                                        models[c].K, models[c].dist)
            out.append((proj.reshape(-1, 2) - anchors[c]).ravel())
        return np.concatenate(out)

    x0 = np.concatenate([cv2.Rodrigues(start[:3, :3])[0].ravel(), start[:3, 3]])
    sol = least_squares(residuals, x0, method="lm", xtol=1e-12, ftol=1e-12)
    T_ref = make_T(cv2.Rodrigues(sol.x[:3])[0], sol.x[3:])
    out = dict(per_camera)
    for c in linked:
        m = models[c]
        m = replace(m, T_cam_from_base=relative[c] @ T_ref,
                    rms_px=_rms_with(m.K, m.dist, spec.board.object_points(), detections[c]))
        out[c] = replace(per_camera[c], camera=m)
    return out, joint, dropped


def calibrate_and_write(raw_root: str | Path, session: str, out_path: str | Path,
                        config: CalibrationConfig = CalibrationConfig()) -> CalibrationResult:
    """Calibrate and atomically write the rig JSON."""
    result = calibrate_session(raw_root, session, config)
    write_rig(out_path, result.rig)
    return result
