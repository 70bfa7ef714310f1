"""Camera-centre error of the calibration against a plain cv2.solvePnP baseline on the same images.

    PYTHONPATH=$PWD .venv/bin/python bench/calibration_extrinsics.py --raw DATA/raw --truth DATA/truth [--session S]

For each camera of each session (default: all): the base-frame camera-centre error (mm) of
 - baseline: findChessboardCorners + cornerSubPix with a fixed 5x5-pixel window (half-window 2,
   `--baseline-half-window` to change it) on anchor.png, then
   cv2.solvePnP (iterative) with the intrinsics of a per-camera cv2.calibrateCamera on the board views
   (same corners, same window);
 - calibrate_session without the joint (stereo) refinement;
 - calibrate_session (the pipeline's result);
and the ratio pipeline / baseline (< 1: the pipeline is better). Truth: DATA/truth/calibration/<s>/rig.json.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from pipeline.geometry import calibration as cal  # noqa: E402
from pipeline.geometry.rig import load_rig, make_T  # noqa: E402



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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--raw", type=Path, required=True)
    parser.add_argument("--truth", type=Path, required=True)
    parser.add_argument("--session", action="append")
    parser.add_argument("--baseline-half-window", type=int, default=2)
    args = parser.parse_args()
    sessions = args.session or sorted(p.name for p in (args.raw / "calibration").iterdir() if p.is_dir())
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
