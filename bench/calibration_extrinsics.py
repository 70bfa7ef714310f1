"""Camera-centre error of the calibration against a plain cv2.solvePnP baseline on the same images.

    PYTHONPATH=$PWD .venv/bin/python bench/calibration_extrinsics.py --raw DATA/raw --truth DATA/truth [--session S]
    PYTHONPATH=$PWD .venv/bin/python bench/calibration_extrinsics.py --generate raycast|mujoco --seed N --out DIR
    PYTHONPATH=$PWD .venv/bin/python bench/calibration_extrinsics.py --raw DIR/raw --truth DIR/truth --decompose [--no-grid-lines]

For each camera of each session (default: all): the base-frame camera-centre error (mm) of
 - baseline: findChessboardCorners + cornerSubPix with a fixed 5x5-pixel window (half-window 2,
   `--baseline-half-window` to change it) on anchor.png, then
   cv2.solvePnP (iterative) with the intrinsics of a per-camera cv2.calibrateCamera on the board views
   (same corners, same window);
 - calibrate_session without the joint (stereo) refinement;
 - calibrate_session (the pipeline's result);
and the ratio pipeline / baseline (< 1: the pipeline is better). Truth: DATA/truth/calibration/<s>/rig.json.

`--generate` writes one session with its truth: `raycast` is `synthetic_rig.workspace_rig()` with 12 simultaneous
views of an 8x5 board of 45 mm squares (`write_calibration_session`, the project's ray caster), `mujoco` the
simulator's `generate_calibration` (18 views per camera and 9 shared ones, MuJoCo render; its anchor pose is the
same for every seed). `--decompose` splits each camera's centre error into its sources, against truth:
 - anchor_rms_px: the anchor corners (the calibration stage's detector) against the true corners;
 - pnp_true_K_mm: the anchor PnP (IPPE + LM) on those corners with the TRUE intrinsics (the corners' share);
 - true_corners_est_K_mm: the anchor PnP on the TRUE corners with the estimated intrinsics (the intrinsics' share);
 - focal_pct and focal_std_pct: the focal error and cv2.calibrateCameraExtended's standard deviation of the focal
   length from the camera's own free-hand views (how well its view set fixes the focal length);
 - independent_mm / pipeline_mm: calibrate_session without / with the joint refinement.
`--no-grid-lines` runs all of it with the detector before the grid-line stage (cornerSubPix only).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the test data builders

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from pipeline.geometry import calibration as cal  # noqa: E402
from builders import synthetic_rig as syn  # noqa: E402
from pipeline.geometry.rig import CameraModel, Rig, load_rig, make_T, rotation_angle_deg, write_rig  # noqa: E402
from pipeline.sim.generate import generate_calibration  # noqa: E402


def _plain_corners(gray: np.ndarray, board, half: int) -> np.ndarray | None:
    found, corners = cv2.findChessboardCorners(gray, (board.cols, board.rows),
                                               flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not found:
        return None
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
    corners = cv2.cornerSubPix(gray, corners, (half, half), (-1, -1), criteria)
    return cal.orient_corners(gray, corners.reshape(-1, 2).astype(np.float64), board)


def baseline_centres(raw: Path, session: str, half: int) -> dict[str, np.ndarray]:
    spec = cal.read_session(raw, session)
    obj = spec.board.object_points()
    out = {}
    for cam, size in spec.cameras.items():
        folder = spec.path / cam
        views = []
        for path in sorted(folder.glob("board_*.png")):
            c = _plain_corners(cv2.imread(str(path), cv2.IMREAD_GRAYSCALE), spec.board, half)
            if c is not None:
                views.append(c.astype(np.float32))
        _, K, dist, _, _ = cv2.calibrateCamera([obj.astype(np.float32)] * len(views), views, size, None, None,
                                               flags=cv2.CALIB_FIX_K3)
        anchor = _plain_corners(cv2.imread(str(folder / spec.anchor_image), cv2.IMREAD_GRAYSCALE), spec.board, half)
        _, r, t = cv2.solvePnP(obj, anchor, K, dist)
        T = make_T(cv2.Rodrigues(r)[0], t) @ np.linalg.inv(spec.T_base_from_board)
        out[cam] = -T[:3, :3].T @ T[:3, 3]
    return out


def generate(kind: str, seed: int, out: Path) -> None:
    """One calibration session under out/raw and its true rig under out/truth (see the module docstring)."""
    if kind == "raycast":
        cams = syn.workspace_rig()
        syn.write_calibration_session(out / "raw", "calib_000", cams, syn.BoardSpec(8, 5, 0.045, origin_black=True),
                                      num_views=12, seed=seed)
        write_rig(out / "truth" / "calibration" / "calib_000" / "rig.json", Rig("calib_000", cams))
    else:
        generate_calibration(out / "raw", out / "truth", seed, 18)


def _pnp(obj, corners, K, dist, T_base_from_board) -> np.ndarray:
    _, r, t = cv2.solvePnP(obj, corners, K, dist, flags=cv2.SOLVEPNP_IPPE)
    r, t = cv2.solvePnPRefineLM(obj, corners, K, dist, r, t)
    return make_T(cv2.Rodrigues(r)[0], t) @ np.linalg.inv(T_base_from_board)


def _centre_mm(T_cam_from_base: np.ndarray, true: CameraModel) -> float:
    return 1000 * float(np.linalg.norm(-T_cam_from_base[:3, :3].T @ T_cam_from_base[:3, 3] - true.center_base))


def decompose(raw: Path, truth_root: Path, session: str) -> list[dict]:
    """Per camera: the sources of its centre error (see the module docstring)."""
    truth = load_rig(truth_root / "calibration" / session / "rig.json")
    spec = cal.read_session(raw, session)
    obj = spec.board.object_points()
    alone = cal.calibrate_session(raw, session, cal.CalibrationConfig(refine_jointly=False)).rig
    full = cal.calibrate_session(raw, session).rig
    rows = []
    for cam, true in truth.cameras.items():
        views, _, anchor = cal.detect_camera_views(spec, cam)
        seen = CameraModel(cam, true.width, true.height, true.K, true.dist, true.T_cam_from_base @ spec.T_base_from_board)
        true_corners = seen.project(obj)
        est = alone.cameras[cam]
        pts = [views[n].astype(np.float32) for n in sorted(views)]
        fit = cv2.calibrateCameraExtended([obj.astype(np.float32)] * len(pts), pts, (true.width, true.height), None,
                                          None, flags=cv2.CALIB_FIX_K3)
        fin = full.cameras[cam]
        rows.append({
            "camera": cam,
            "anchor_rms_px": float(np.sqrt(np.mean(np.sum((anchor - true_corners) ** 2, axis=1)))),
            "pnp_true_K_mm": _centre_mm(_pnp(obj, anchor, true.K, true.dist, spec.T_base_from_board), true),
            "true_corners_est_K_mm": _centre_mm(_pnp(obj, true_corners, est.K, est.dist, spec.T_base_from_board), true),
            "focal_pct": 100 * float(fin.K[0, 0] / true.K[0, 0] - 1),
            "focal_std_pct": 100 * float(fit[5].ravel()[0] / fit[1][0, 0]),
            "independent_mm": 1000 * float(np.linalg.norm(est.center_base - true.center_base)),
            "pipeline_mm": 1000 * float(np.linalg.norm(fin.center_base - true.center_base)),
            "pipeline_deg": float(rotation_angle_deg(fin.R, true.R)),
            "free_hand_rms_px": float(fin.rms_px),
        })
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--raw", type=Path)
    parser.add_argument("--truth", type=Path)
    parser.add_argument("--session", action="append")
    parser.add_argument("--baseline-half-window", type=int, default=2)
    parser.add_argument("--generate", choices=["raycast", "mujoco"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path)
    parser.add_argument("--decompose", action="store_true")
    parser.add_argument("--no-grid-lines", action="store_true")
    args = parser.parse_args()
    if args.generate:
        if args.out is None:
            parser.error("--generate needs --out")
        generate(args.generate, args.seed, args.out)
        return
    if args.raw is None or args.truth is None:
        parser.error("--raw and --truth are required")
    if args.no_grid_lines:  # the detector before the grid-line stage, everywhere the calibration detects
        detect = cal.detect_board
        cal.detect_board = lambda gray, board, grid_lines=True: detect(gray, board, grid_lines=False)
    sessions = args.session or sorted(p.name for p in (args.raw / "calibration").iterdir() if p.is_dir())
    if args.decompose:
        keys = ("anchor_rms_px", "pnp_true_K_mm", "true_corners_est_K_mm", "focal_pct", "focal_std_pct",
                "independent_mm", "pipeline_mm", "pipeline_deg", "free_hand_rms_px")
        print("| session | camera | " + " | ".join(keys) + " |")
        print("|---" * (len(keys) + 2) + "|")
        for session in sessions:
            for row in decompose(args.raw, args.truth, session):
                print(f"| {session} | {row['camera']} | " + " | ".join(
                    f"{row[k]:+.3f}" if k == "focal_pct" else f"{row[k]:.3f}" for k in keys) + " |")
        return
    worst = {"baseline": 0.0, "independent": 0.0, "pipeline": 0.0}
    for session in sessions:
        truth = load_rig(args.truth / "calibration" / session / "rig.json")
        base = baseline_centres(args.raw, session, args.baseline_half_window)
        alone = cal.calibrate_session(args.raw, session, cal.CalibrationConfig(refine_jointly=False)).rig
        full = cal.calibrate_session(args.raw, session).rig
        for cam, true in truth.cameras.items():
            err = {"baseline": base[cam], "independent": alone.cameras[cam].center_base,
                   "pipeline": full.cameras[cam].center_base}
            mm = {k: 1000 * float(np.linalg.norm(v - true.center_base)) for k, v in err.items()}
            for k, v in mm.items():
                worst[k] = max(worst[k], v)
            print(f"{session}/{cam}: baseline_mm={mm['baseline']:.2f} independent_mm={mm['independent']:.2f} "
                  f"pipeline_mm={mm['pipeline']:.2f} ratio={mm['pipeline'] / mm['baseline']:.2f}")
    print(f"worst camera: baseline_mm={worst['baseline']:.2f} independent_mm={worst['independent']:.2f} "
          f"pipeline_mm={worst['pipeline']:.2f} ratio={worst['pipeline'] / worst['baseline']:.2f}")


if __name__ == "__main__":
    main()
