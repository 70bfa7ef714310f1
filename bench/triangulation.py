"""Points per second: batched confidence-weighted DLT vs a per-frame cv2.triangulatePoints loop.

    .venv/bin/python bench/triangulation.py [--frames 2000] [--seed 0]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the test data builders

from builders import synthetic_rig as syn  # noqa: E402
from pipeline.geometry.triangulation import triangulate_dlt  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--frames", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    cams = list(syn.workspace_rig().values())
    R, wrist, aperture = syn.hand_track(args.frames, rng)
    kp3 = syn.hand_keypoints(R, wrist, aperture)  # (F, 21, 3)
    F = len(kp3)
    uv = np.stack([c.project(kp3) + rng.normal(0, 1.0, (F, 21, 2)) for c in cams])  # (2, F, 21, 2)
    xy = np.stack([c.undistort_normalized(uv[i]) for i, c in enumerate(cams)])  # same input for both
    P = np.stack([c.T_cam_from_base[:3] for c in cams])
    n_points = F * 21

    def ours():
        return triangulate_dlt(P, xy.reshape(2, n_points, 2), np.ones((2, n_points)), reweight_by_depth=False)

    def per_frame_loop():
        out = np.empty((F, 21, 3))
        for f in range(F):
            h = cv2.triangulatePoints(P[0], P[1], xy[0, f].T, xy[1, f].T)
            out[f] = (h[:3] / h[3]).T
        return out

    def rate(fn):
        best = np.inf
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            result = fn()
            best = min(best, time.perf_counter() - t0)
        return n_points / best, result

    ours_rate, X = rate(ours)
    loop_rate, X_cv = rate(per_frame_loop)
    err = np.linalg.norm(X.reshape(F, 21, 3) - kp3, axis=-1)
    print(f"points={n_points} frames={F} views=2")
    print(f"batched_dlt_points_per_s={ours_rate:,.0f}")
    print(f"cv2_triangulatePoints_loop_points_per_s={loop_rate:,.0f}")
    print(f"ratio={ours_rate / loop_rate:.2f}")
    print(f"max_abs_diff_m={np.abs(X.reshape(F, 21, 3) - X_cv).max():.2e} median_err_mm={1000 * np.median(err):.2f}")


if __name__ == "__main__":
    main()
