"""Occluded hands against the simulator's truth: the hard confidence cut (the baseline: views under
min_confidence skipped, equal-weight palm fill, no palm smoothing) against the low-confidence fallback
with the weighted, smoothed palm fit (the defaults), on one task's human demos.

    python -m pipeline.cli sim generate --task push_plate --robot-demos 1 --human-demos 12 --seed 0 \\
        --out /tmp/perc-push --workers 1 --no-video
    python bench/occluded_hand.py --data /tmp/perc-push [--strategy scoop_and_carry]

Occluded frames: a joint the pose is computed from (wrist, thumb tip, index MCP and tip, middle,
ring and pinky MCP) is seen by fewer than two cameras (truth keypoints3d visibility). Figures: demos
passing the trajectory check (<= 25 % frames without a pose, TCP speed <= 2 m/s), pose coverage and
TCP position / orientation error (median, p90) on those frames, on all frames with a pose, and on
the frames the baseline tracks, each as a ratio to the baseline.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from pipeline.geometry.keypoints import IngestConfig, ingest_demo
from pipeline.geometry.retarget import RetargetConfig, matrix_from_rot6d, retarget_hand
from pipeline.geometry.rig import load_rig, rotation_angle_deg
from pipeline.geometry.triangulation import TriangulationConfig, triangulate_demo
from pipeline.io.layout import list_demos, read_meta
from pipeline.schema import EE_POS, EE_QUAT, EE_ROT6D

POSE_JOINTS = [0, 4, 5, 8, 9, 13, 17]
MAX_NON_FINITE, MAX_SPEED = 0.25, 2.0


def _run(points: pd.DataFrame, demo: str, task: str, baseline: bool) -> pd.DataFrame:
    if baseline:  # the old retargeting: no per-point uncertainty, no palm smoothing
        return retarget_hand(points.drop(columns=["sigma_m", "status"]), demo=demo, task=task,
                             config=RetargetConfig(palm_smooth_window=0))
    return retarget_hand(points, demo=demo, task=task)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, help="sim generate output folder (raw/ and truth/)")
    ap.add_argument("--strategy", default=None, help="only human demos of this strategy (e.g. scoop_and_carry)")
    args = ap.parse_args()
    raw, truth = Path(args.data) / "raw", Path(args.data) / "truth"
    variants = {"hard cut (baseline)": (TriangulationConfig(fallback_min_confidence=0.0), True),
                "fallback + palm fit": (TriangulationConfig(), False)}
    acc = {name: {"pass": 0, "occ_pos": [], "occ_rot": [], "all_pos": [], "all_rot": [], "occ_cov": [],
                  "same_pos": [], "same_rot": []} for name in variants}
    task, n = None, 0
    for demo in list_demos(raw, "human"):
        meta = read_meta(raw, "human", demo)
        feas = json.loads((truth / "human" / demo / "feasibility.json").read_text())
        if args.strategy and feas.get("strategy") != args.strategy:
            continue
        task, n = meta.task, n + 1
        rig = load_rig(truth / "calibration" / meta.calibration / "rig.json")
        sizes = {c: (m.width, m.height) for c, m in rig.cameras.items()}
        keypoints = ingest_demo(raw, demo, sizes, IngestConfig(), meta=meta)
        true = pd.read_parquet(truth / "human" / demo / "trajectory.parquet").set_index("frame")
        k3 = pd.read_parquet(truth / "human" / demo / "keypoints3d.parquet")
        F = meta.num_frames
        views = sum(k3[c].to_numpy().reshape(F, 21).astype(int) for c in k3.columns if c.startswith("visible_"))
        occluded = (views[:, POSE_JOINTS] < 2).any(axis=1)
        R_true = Rotation.from_quat(true[EE_QUAT].to_numpy()[:, [1, 2, 3, 0]]).as_matrix()
        base_ok = None
        for name, (tri_cfg, baseline) in variants.items():
            points = triangulate_demo(keypoints, rig, tri_cfg, num_frames=F)
            traj = _run(points, demo, meta.task, baseline).set_index("frame").reindex(true.index)
            pos = traj[EE_POS].to_numpy()
            ok = np.isfinite(pos).all(axis=1)
            t = true["timestamp"].to_numpy()
            speed = np.linalg.norm(np.diff(pos[ok], axis=0), axis=1) / np.maximum(np.diff(t[ok]), 1e-6)
            a = acc[name]
            a["pass"] += int(1 - ok.mean() <= MAX_NON_FINITE and (speed.max() if len(speed) else 0) <= MAX_SPEED)
            err = np.linalg.norm(pos - true[EE_POS].to_numpy(), axis=1) * 100
            rot = np.full(F, np.nan)
            rot[ok] = rotation_angle_deg(matrix_from_rot6d(traj[EE_ROT6D].to_numpy()[ok]), R_true[ok])
            a["occ_cov"].append(ok[occluded])
            a["occ_pos"].append(err[occluded & ok])
            a["occ_rot"].append(rot[occluded & ok])
            a["all_pos"].append(err[ok])
            a["all_rot"].append(rot[ok])
            base_ok = ok if base_ok is None else base_ok  # the baseline runs first
            a["same_pos"].append(err[base_ok & ok])
            a["same_rot"].append(rot[base_ok & ok])
    if not n:
        raise SystemExit("no human demos matched")
    base = None
    print(f"{task}: {n} human demos{' (' + args.strategy + ')' if args.strategy else ''}")
    for name, a in acc.items():
        cat = {k: np.concatenate(v) for k, v in a.items() if k != "pass"}
        fig = {"coverage": cat["occ_cov"].mean(), "occ_pos_med": np.median(cat["occ_pos"]),
               "occ_pos_p90": np.percentile(cat["occ_pos"], 90), "occ_rot_med": np.median(cat["occ_rot"]),
               "occ_rot_p90": np.percentile(cat["occ_rot"], 90), "all_pos_med": np.median(cat["all_pos"]),
               "all_rot_med": np.median(cat["all_rot"]), "same_pos_med": np.median(cat["same_pos"]),
               "same_rot_med": np.median(cat["same_rot"])}
        base = base or fig
        ratio = lambda k: fig[k] / base[k] if base[k] else float("nan")
        print(f"  {name:<22} trajectory check passed {a['pass']}/{n}; occluded frames ({len(cat['occ_cov'])}): "
              f"pose coverage {fig['coverage']:.3f} ({ratio('coverage'):.2f}x), TCP error median "
              f"{fig['occ_pos_med']:.2f} cm p90 {fig['occ_pos_p90']:.2f} cm, orientation median "
              f"{fig['occ_rot_med']:.1f} deg p90 {fig['occ_rot_p90']:.1f} deg; all frames: TCP median "
              f"{fig['all_pos_med']:.2f} cm ({ratio('all_pos_med'):.2f}x), orientation median "
              f"{fig['all_rot_med']:.2f} deg ({ratio('all_rot_med'):.2f}x); frames the baseline tracks: TCP median "
              f"{fig['same_pos_med']:.3f} cm ({ratio('same_pos_med'):.2f}x), orientation median "
              f"{fig['same_rot_med']:.2f} deg ({ratio('same_rot_med'):.2f}x)")


if __name__ == "__main__":
    main()
