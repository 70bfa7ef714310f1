"""Occlusion fill in retargeting, against the simulator's truth: TCP coverage, TCP error, gripper
agreement and retargeting time, with the fill off (the baseline) and on, on one task's human demos.

    MUJOCO_GL=egl python bench/retarget_occlusion.py --cache data/bench/mug_on_rack --demos 12

`--cache` is a bench task folder (`xdiff bench paper` writes them: gen/raw, gen/truth, rig.json).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.geometry.keypoints import IngestConfig, ingest_demo
from pipeline.geometry.retarget import RetargetConfig, retarget_hand
from pipeline.geometry.rig import load_rig
from pipeline.geometry.triangulation import TriangulationConfig, triangulate_demo
from pipeline.io.layout import list_demos, read_meta
from pipeline.schema import EE_POS


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cache", required=True, help="bench task folder, e.g. data/bench/mug_on_rack")
    ap.add_argument("--demos", type=int, default=12)
    ap.add_argument("--fill-gap-s", type=float, default=RetargetConfig().fingertip_fill_max_gap_s)
    args = ap.parse_args()
    folder = Path(args.cache)
    raw, truth = folder / "gen" / "raw", folder / "gen" / "truth"
    rig = load_rig(folder / "rig.json")
    task = read_meta(raw, "human", list_demos(raw, "human")[0]).task
    sizes = {n: (c.width, c.height) for n, c in rig.cameras.items()}
    rows = {0.0: [], args.fill_gap_s: []}
    for demo in list_demos(raw, "human")[:args.demos]:
        meta = read_meta(raw, "human", demo)
        points = triangulate_demo(ingest_demo(raw, demo, sizes, IngestConfig(), meta=meta), rig, TriangulationConfig(),
                                  num_frames=meta.num_frames)
        true = pd.read_parquet(truth / "human" / demo / "trajectory.parquet").set_index("frame")
        for gap in rows:
            tic = time.perf_counter()
            traj = retarget_hand(points, demo=demo, task=task,
                                 config=RetargetConfig(fingertip_fill_max_gap_s=gap)).set_index("frame")
            seconds = time.perf_counter() - tic
            pos = traj[EE_POS].to_numpy()
            ok = np.isfinite(pos).all(axis=1)
            err = 1000 * np.linalg.norm(pos[ok] - true.loc[traj.index[ok], EE_POS].to_numpy(), axis=1)
            grip = (true.loc[traj.index[ok], "gripper"].to_numpy() > 0.5) == (traj["gripper"].to_numpy()[ok] > 0.5)
            rows[gap].append((ok.mean(), err, grip.mean(), seconds))
    base = None
    for gap, r in rows.items():
        err = np.concatenate([e for _, e, _, _ in r])
        secs = sum(s for *_, s in r)
        base = base or secs
        print(f"{task} fill_max_gap_s={gap:g}: coverage {np.mean([c for c, *_ in r]):.3f}, TCP error median "
              f"{np.median(err):.1f} mm p90 {np.percentile(err, 90):.1f} mm, gripper agreement "
              f"{np.mean([g for _, _, g, _ in r]):.3f}, retarget {1000 * secs / len(r):.1f} ms/demo "
              f"({secs / base:.2f}x the fill-off baseline), {len(r)} demos")


if __name__ == "__main__":
    main()
