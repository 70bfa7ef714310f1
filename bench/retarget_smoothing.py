"""Smoothing the retargeted TCP pose (RetargetConfig.position_smooth_window, rotation_smooth_window), against
the simulator's truth: TCP position and orientation error, and frame-to-frame jitter next to the robot demos'
and the true hand motion's.

A robot's logged TCP moves smoothly; a pose retargeted from triangulated keypoints jitters. The embodiment
classifier can then tell a feasible human chunk from a robot one at low noise by the jitter alone, which puts
its k* up and leaves X-Diffusion the human data only at high noise.

    MUJOCO_GL=egl python bench/retarget_smoothing.py --cache data/bench/bottle_upright --demos 30

`--cache` is a bench task folder made by `xdiff bench paper` (gen/raw, gen/truth, outputs/).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402


def jitter(table: pd.DataFrame) -> tuple[float, float]:
    """Mean |second difference| of the TCP position (mm) and of the 6D rotation (x1000), over tracked frames."""
    from pipeline.schema import EE_POS, EE_ROT6D

    pos, rot = table[EE_POS].to_numpy(float), table[EE_ROT6D].to_numpy(float)
    dp, dr = np.abs(np.diff(pos, 2, axis=0)), np.abs(np.diff(rot, 2, axis=0))
    ok_p, ok_r = np.isfinite(dp).all(axis=1), np.isfinite(dr).all(axis=1)
    return float(1000 * dp[ok_p].mean()), float(1000 * dr[ok_r].mean())


def main() -> None:
    from pipeline.eval.bench_data import CALIBRATION_SESSION
    from pipeline.geometry.keypoints import IngestConfig, ingest_demo
    from pipeline.geometry.retarget import RetargetConfig, matrix_from_rot6d, retarget_hand
    from pipeline.geometry.rig import rig_from_json, rotation_angle_deg
    from pipeline.geometry.triangulation import TriangulationConfig, triangulate_demo
    from pipeline.io.layout import list_demos, read_meta
    from pipeline.io.store import OutputStore
    from pipeline.schema import EE_POS, EE_QUAT, EE_ROT6D
    from scipy.spatial.transform import Rotation

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cache", required=True, help="bench task folder, e.g. data/bench/bottle_upright")
    ap.add_argument("--demos", type=int, default=30)
    ap.add_argument("--windows", default="0/0,9/9,9/15,9/21",
                    help="position/rotation smoothing windows (RetargetConfig.position_smooth_window, "
                         "rotation_smooth_window); 0/0 is the baseline (off)")
    args = ap.parse_args()
    folder = Path(args.cache)
    raw, truth = folder / "gen" / "raw", folder / "gen" / "truth"
    store = OutputStore(folder / "outputs")
    rig = rig_from_json(store.read_json("camera_rig", CALIBRATION_SESSION))
    sizes = {n: (c.width, c.height) for n, c in rig.cameras.items()}
    windows = [tuple(int(v) for v in w.split("/")) for w in args.windows.split(",")]
    rows, true_jitter = [], []
    for demo in list_demos(raw, "human")[:args.demos]:
        meta = read_meta(raw, "human", demo)
        points = triangulate_demo(ingest_demo(raw, demo, sizes, IngestConfig(), meta=meta), rig,
                                  TriangulationConfig(), num_frames=meta.num_frames)
        true = pd.read_parquet(truth / "human" / demo / "trajectory.parquet").set_index("frame")
        true_rot6d = Rotation.from_quat(true[EE_QUAT].to_numpy()[:, [1, 2, 3, 0]]).as_matrix()
        true_jitter.append(jitter(pd.DataFrame(
            np.concatenate([true[EE_POS].to_numpy(), true_rot6d[:, :, 0], true_rot6d[:, :, 1]], axis=1),
            columns=[*EE_POS, *EE_ROT6D])))
        for window in windows:
            tic = time.perf_counter()
            traj = retarget_hand(points, demo=demo, task=meta.task,
                                 config=RetargetConfig(position_smooth_window=window[0],
                                                       rotation_smooth_window=window[1])).set_index("frame")
            seconds = time.perf_counter() - tic
            est = traj.reindex(true.index)
            ok = est[EE_POS].notna().all(axis=1).to_numpy()
            pos_err = 1000 * np.linalg.norm(est[EE_POS].to_numpy()[ok] - true[EE_POS].to_numpy()[ok], axis=1)
            rot_err = rotation_angle_deg(matrix_from_rot6d(est[EE_ROT6D].to_numpy()[ok]), true_rot6d[ok])
            jp, jr = jitter(traj)
            rows.append({"demo": demo, "window": f"{window[0]}/{window[1]}", "pos_err_mm": pos_err,
                         "rot_err_deg": rot_err,
                         "jitter_pos_mm": jp, "jitter_rot6d_x1000": jr, "seconds": seconds})
    robot = [jitter(store.read_table("robot_trajectory", demo).to_pandas())
             for demo in list_demos(raw, "robot") if store.exists("robot_trajectory", demo)]
    table = pd.DataFrame(rows)
    print(f"{folder.name}: {table['demo'].nunique()} human demos, {len(robot)} robot demos")
    print(f"{'pos/rot':>7} {'pos err mm (median/p90)':>24} {'rot err deg (median/p90)':>25} "
          f"{'jitter pos mm':>14} {'jitter rot6d':>13} {'ms/demo':>8}")
    for window, group in table.groupby("window"):
        pe, re = np.concatenate(group["pos_err_mm"].to_list()), np.concatenate(group["rot_err_deg"].to_list())
        print(f"{window:>7} {np.median(pe):>12.1f} / {np.percentile(pe, 90):<9.1f} {np.median(re):>12.2f} / "
              f"{np.percentile(re, 90):<10.2f} {group['jitter_pos_mm'].mean():>14.3f} "
              f"{group['jitter_rot6d_x1000'].mean():>13.2f} {1000 * group['seconds'].mean():>8.1f}")
    print(f"{'truth':>7} {'':>24} {'':>25} {np.mean([j[0] for j in true_jitter]):>14.3f} "
          f"{np.mean([j[1] for j in true_jitter]):>13.2f}   (the simulated hand's true TCP)")
    if robot:
        print(f"{'robot':>7} {'':>24} {'':>25} {np.mean([j[0] for j in robot]):>14.3f} "
              f"{np.mean([j[1] for j in robot]):>13.2f}   (the robot demos' logged TCP)")


if __name__ == "__main__":
    main()
