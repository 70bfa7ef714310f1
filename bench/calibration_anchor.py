"""Anchor-view corner accuracy against truth, per camera: the project's detector against plain OpenCV.

    PYTHONPATH=$PWD .venv/bin/python bench/calibration_anchor.py [--seeds 0 1] [--rigs raycast warp mujoco]

The anchor capture (the board flat on the table, seen obliquely by every camera) is what fixes each camera's
base pose, so its corners matter most. For each rig, seed and camera this renders the anchor view, detects its
corners with
 - project: `pipeline.geometry.calibration.detect_board` (the calibration stage's detector);
 - project_subpix: the same without its grid-line stage (`grid_lines=False`: cornerSubPix with the per-corner
   window only, the detector before issue 35);
 - cv_subpix5: `findChessboardCorners` + `cornerSubPix` with a fixed 5x5-pixel window (the baseline of
   bench/calibration_extrinsics.py);
 - cv_subpix11: the same with OpenCV's tutorial 11x11 window;
 - cv_sb: `findChessboardCornersSB` with `CALIB_CB_ACCURACY` (OpenCV's own sub-pixel sector detector);
and prints, against the true corners (the board's corners projected by the true camera): the RMS and the
maximum corner error (px), and the error of the anchor PnP (IPPE + LM, as the calibration stage solves it)
with the TRUE intrinsics on each method's corners: camera centre (mm) and rotation (deg) in the base frame.

Rigs (all with the simulator's two cameras, pipeline/sim/cameras.py, its 8x5 board of 40 mm squares and its
anchor pose on the table, turned and shifted a little per seed for seeds > 0; seed 0 is the simulator's pose):
 - raycast: `synthetic_rig.render_board` (the project's ray-cast renderer: supersampled, blurred, noised);
 - warp: an independent OpenCV renderer (a board texture through `cv2.warpPerspective` at 4x, area-averaged
   down, blurred and noised): no code shared with the project's renderer or detector;
 - mujoco: the simulator's own render of the anchor capture (`xdiff sim generate`'s calibration session:
   no anti-aliasing, no noise; the seed only moves the anchor). `--rigs` without it skips MuJoCo.
Then, per rig, camera and method, the means over the seeds; the views where the project's corners are
the best; and the host.
"""

from __future__ import annotations

import argparse
import platform
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the test data builders

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from pipeline.geometry import calibration as cal  # noqa: E402
from builders import synthetic_rig as syn  # noqa: E402
from pipeline.geometry.rig import CameraModel, make_T, rotation_angle_deg  # noqa: E402
from pipeline.sim.cameras import DEFAULT_CAMERAS  # noqa: E402

BOARD = syn.BoardSpec(8, 5, 0.04, origin_black=True)  # the simulator's board (pipeline/sim/scene.py)
METHODS = ("project", "project_subpix", "cv_subpix5", "cv_subpix11", "cv_sb")
_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-4)


def sim_cameras() -> dict[str, CameraModel]:
    """The simulator's cameras with their true intrinsics (no distortion) and extrinsics."""
    return {c.name: CameraModel(c.name, c.width, c.height, c.intrinsics(), np.zeros(5), c.T_cam_from_base())
            for c in DEFAULT_CAMERAS}


def anchor_pose(seed: int) -> np.ndarray:
    """T_base_from_board of the anchor: the simulator's (pipeline/sim/sensors.anchor_pose) for seed 0, else
    turned by up to 15 degrees about the table normal and shifted by up to 4 cm."""
    R = Rotation.from_euler("xyz", [180, 0, 90], degrees=True).as_matrix()
    t = np.array([0.42, -0.1, 0.0062])
    if seed:
        rng = np.random.default_rng(1000 + seed)
        R = Rotation.from_euler("z", rng.uniform(-15, 15), degrees=True).as_matrix() @ R
        t = t + np.array([*rng.uniform(-0.04, 0.04, 2), 0.0])
    return make_T(R, t)


def true_corners(cam: CameraModel, T_base_from_board: np.ndarray) -> np.ndarray:
    model = CameraModel("c", cam.width, cam.height, cam.K, cam.dist, cam.T_cam_from_base @ T_base_from_board)
    return model.project(BOARD.object_points())


def render_warp(cam: CameraModel, T_cam_from_board: np.ndarray, board: syn.BoardSpec, *,
                rng: np.random.Generator, ss: int = 4,
                ppm: float = 2000.0, blur_sigma: float = 0.7, noise_std: float = 2.0) -> np.ndarray:
    """Independent renderer: a board texture (`ppm` texels per metre) warped by the plane homography into a
    `ss`x image, area-averaged down to the camera size, blurred and noised (no lens distortion)."""
    s, margin = board.square_m, 0.7 * board.square_m
    x0, y0 = -s - margin, -s - margin  # paper's top-left corner in board coordinates
    tw = int(round(((board.cols + 1) * s + 2 * margin) * ppm))
    th = int(round(((board.rows + 1) * s + 2 * margin) * ppm))
    xs = x0 + (np.arange(tw) + 0.5) / ppm
    ys = y0 + (np.arange(th) + 0.5) / ppm
    a = np.floor(xs / s)[None, :] + 1
    b = np.floor(ys / s)[:, None] + 1
    inside = (a >= 0) & (a <= board.cols) & (b >= 0) & (b <= board.rows)
    texture = np.where(inside & (((a + b) % 2) == 0), 25.0, 235.0).astype(np.float32)
    # texel (i, j) centre -> board (x0 + (i + 0.5) / ppm, ...): board = A @ texel
    A = np.array([[1 / ppm, 0, x0 + 0.5 / ppm], [0, 1 / ppm, y0 + 0.5 / ppm], [0, 0, 1]])
    H_img = cam.K @ T_cam_from_board[:3, [0, 1, 3]]  # board plane (x, y, 1) -> image pixels
    S = np.array([[ss, 0, (ss - 1) / 2], [0, ss, (ss - 1) / 2], [0, 0, 1]])  # pixel -> supersampled pixel
    H = S @ H_img @ A
    big = cv2.warpPerspective(texture, H, (cam.width * ss, cam.height * ss), flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=110.0)
    img = cv2.resize(big, (cam.width, cam.height), interpolation=cv2.INTER_AREA).astype(np.float64)
    img = cv2.GaussianBlur(img, (0, 0), blur_sigma) + rng.normal(0.0, noise_std, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def render_mujoco(T_base_from_board: np.ndarray) -> dict[str, np.ndarray]:
    """The simulator's grey anchor images (MuJoCo, imported here: heavy and optional for this bench)."""
    from pipeline.sim.render import CameraRenderer
    from pipeline.sim.scene import ROBOT_PARK_Q, SimWorld

    world = SimWorld(None)
    world.reset(ROBOT_PARK_Q, 0.08)
    renderer = CameraRenderer(world)
    world.set_board(T_base_from_board)
    out = {c.name: cv2.cvtColor(renderer.rgb(c.name), cv2.COLOR_RGB2GRAY) for c in world.cameras}
    renderer.close()
    return out


def opencv_corners(gray: np.ndarray, method: str) -> np.ndarray | None:
    pattern = (BOARD.cols, BOARD.rows)
    if method == "cv_sb":
        found, c = cv2.findChessboardCornersSB(gray, pattern, flags=cv2.CALIB_CB_NORMALIZE_IMAGE
                                               | cv2.CALIB_CB_ACCURACY)
    else:
        half = {"cv_subpix5": 2, "cv_subpix11": 5}[method]
        found, c = cv2.findChessboardCorners(gray, pattern, flags=cv2.CALIB_CB_ADAPTIVE_THRESH
                                             | cv2.CALIB_CB_NORMALIZE_IMAGE)
        if found:
            c = cv2.cornerSubPix(gray, c, (half, half), (-1, -1), _CRITERIA)
    if not found:
        return None
    return cal.orient_corners(gray, c.reshape(-1, 2).astype(np.float64), BOARD)


def detect(gray: np.ndarray, method: str) -> np.ndarray | None:
    if method.startswith("project"):
        return cal.detect_board(gray, BOARD, grid_lines=method == "project")
    return opencv_corners(gray, method)


@dataclass(frozen=True)
class Row:
    rig: str
    seed: int
    camera: str
    method: str
    rms_px: float
    max_px: float
    pnp_mm: float
    pnp_deg: float


def score(cam: CameraModel, T_base_from_board: np.ndarray, corners: np.ndarray) -> tuple[float, float, float, float]:
    """Corner RMS / max error (px) and the anchor PnP error with the true intrinsics (mm, deg)."""
    truth = true_corners(cam, T_base_from_board)
    err = np.linalg.norm(corners - truth, axis=1)
    obj = BOARD.object_points()
    _, r, t = cv2.solvePnP(obj, corners, cam.K, cam.dist, flags=cv2.SOLVEPNP_IPPE)
    r, t = cv2.solvePnPRefineLM(obj, corners, cam.K, cam.dist, r, t)
    T = make_T(cv2.Rodrigues(r)[0], t) @ np.linalg.inv(T_base_from_board)
    centre = -T[:3, :3].T @ T[:3, 3]
    return (float(np.sqrt(np.mean(err ** 2))), float(err.max()),
            1000 * float(np.linalg.norm(centre - cam.center_base)), float(rotation_angle_deg(T[:3, :3], cam.R)))


def anchor_images(rig: str, seed: int, cams: dict[str, CameraModel], T_base_from_board: np.ndarray
                  ) -> dict[str, np.ndarray]:
    if rig == "mujoco":
        return render_mujoco(T_base_from_board)
    rng = np.random.default_rng(seed)
    render = syn.render_board if rig == "raycast" else render_warp
    return {n: render(c, c.T_cam_from_base @ T_base_from_board, BOARD, rng=rng) for n, c in cams.items()}


def measure(rigs=("raycast", "warp"), seeds=(0, 1), methods=METHODS) -> list[Row]:
    cams = sim_cameras()
    rows = []
    for rig in rigs:
        for seed in seeds:
            T = anchor_pose(seed)
            for name, gray in anchor_images(rig, seed, cams, T).items():
                for method in methods:
                    corners = detect(gray, method)
                    values = (np.nan,) * 4 if corners is None else score(cams[name], T, corners)
                    rows.append(Row(rig, seed, name, method, *values))
    return rows


def host() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=False).stdout
        name = next((ln.split(":", 1)[1].strip() for ln in out.splitlines() if ln.startswith("Model name")), None)
    except OSError:
        name = None
    return name or platform.processor() or platform.machine()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--rigs", nargs="+", default=["raycast", "warp", "mujoco"],
                        choices=["raycast", "warp", "mujoco"])
    args = parser.parse_args()
    rows = measure(tuple(args.rigs), tuple(args.seeds))
    print("| rig | seed | camera | method | corner RMS px | corner max px | anchor PnP (true K) mm | deg |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r.rig} | {r.seed} | {r.camera} | {r.method} | {r.rms_px:.3f} | {r.max_px:.3f} | "
              f"{r.pnp_mm:.2f} | {r.pnp_deg:.3f} |")
    print("| rig | camera | method | corner RMS px mean (max) | anchor PnP mm mean (median) | deg mean |")
    print("|---|---|---|---|---|---|")
    for rig in args.rigs:
        for cam in sorted({r.camera for r in rows}):
            for method in METHODS:
                mine = [r for r in rows if (r.rig, r.camera, r.method) == (rig, cam, method)]
                print(f"| {rig} | {cam} | {method} | {np.mean([r.rms_px for r in mine]):.3f} "
                      f"({np.max([r.rms_px for r in mine]):.3f}) | {np.mean([r.pnp_mm for r in mine]):.2f} "
                      f"({np.median([r.pnp_mm for r in mine]):.2f}) | {np.mean([r.pnp_deg for r in mine]):.3f} |")
    views = sorted({(r.rig, r.seed, r.camera) for r in rows})
    wins = sum(next(r.rms_px for r in rows if (r.rig, r.seed, r.camera, r.method) == (*v, "project"))
               <= min(r.rms_px for r in rows if (r.rig, r.seed, r.camera) == v and r.method.startswith("cv_"))
               for v in views)
    print(f"project's corner RMS <= every OpenCV method's on {wins}/{len(views)} views")
    print(f"host: {host()}")


if __name__ == "__main__":
    main()
