"""Which strategy does a trained policy execute? The TCP tilt (angle of the tool z axis from straight down) of the
human demos by their simulated strategy, and of closed-loop rollouts of the bench's cached policies.

The infeasible human strategies of push_plate (palm-up scoop), pan_on_plate and mug_on_rack (side grasps low),
close_drawer (flat palm) and bottle_upright (palm cradle) hold the hand far from the robot's top-down tool pose,
so the tilt tells from the executed motion alone whether a policy copies them (the paper's claim 2).

    python bench/strategy_tilt.py --task push_plate --methods naive,xdiffusion --starts 20

Reads data/bench/<task> (made by `xdiff bench paper`); rolls out from the dev starts (bench seed 7).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import torch  # noqa: E402


def tilt_deg(rotations: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations -> (N,) angle in degrees between each tool z axis and straight down."""
    return np.degrees(np.arccos(np.clip(-rotations[:, 2, 2], -1.0, 1.0)))


def demo_tilts(cache: Path, task: str) -> pd.DataFrame:
    from scipy.spatial.transform import Rotation

    rows = []
    for path in sorted((cache / task / "outputs" / "human_trajectory").glob("*.parquet")):
        table = pd.read_parquet(path).dropna(subset=["ee_quat_w"])
        if table.empty:
            continue
        demo = str(table["demo"].iloc[0])
        truth = cache / task / "gen" / "truth" / "human" / demo / "feasibility.json"
        strategy = json.loads(truth.read_text()).get("strategy") if truth.is_file() else None
        quat = table[["ee_quat_x", "ee_quat_y", "ee_quat_z", "ee_quat_w"]].to_numpy()
        tilt = tilt_deg(Rotation.from_quat(quat).as_matrix())
        rows.append({"demo": demo, "strategy": strategy, "max_tilt": float(tilt.max()),
                     "share_over_60": float((tilt > 60).mean())})
    return pd.DataFrame(rows)


def rollout_tilts(policy_dir: Path, task: str, rig, starts: int) -> pd.DataFrame:
    from pipeline.eval.bench import BENCH_SEED
    from pipeline.eval.starts import initial_state
    from pipeline.runtime.config import RolloutConfig
    from pipeline.runtime.observer import make_renderer
    from pipeline.interop.rerun_view import record_rollout
    from pipeline.learning.policy import DiffusionPolicy
    from pipeline.sim.scene import SimWorld
    from pipeline.sim.tasks import get_task
    from scipy.spatial.transform import Rotation

    policy = DiffusionPolicy.load(policy_dir)
    world = SimWorld(get_task(task))
    cfg = RolloutConfig(timeout_factor=1.4, image_size=48)
    renderer = make_renderer(world, cfg)
    rows = []
    try:
        for r in range(starts):
            rec = record_rollout(policy, world, renderer, rig, initial_state(task, r, BENCH_SEED, world.task),
                                 rollout=r, seed=r, cfg=cfg, every_frame=False)
            quat_wxyz = np.array([s.tcp_quat_wxyz for s in rec.steps])
            tilt = tilt_deg(Rotation.from_quat(quat_wxyz[:, [1, 2, 3, 0]]).as_matrix())
            rows.append({"start": r, "success": bool(rec.result.success), "max_tilt": float(tilt.max()),
                         "share_over_60": float((tilt > 60).mean())})
    finally:
        renderer.close()
    return pd.DataFrame(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="push_plate")
    parser.add_argument("--methods", default="robot_only,naive,filtered,xdiffusion")
    parser.add_argument("--starts", type=int, default=20)
    parser.add_argument("--cache", default="data/bench")
    args = parser.parse_args()
    torch.set_num_threads(1)
    from pipeline.geometry.rig import rig_from_json

    cache = Path(args.cache)
    demos = demo_tilts(cache, args.task)
    print(f"{args.task}: human demos (retargeted TCP), by simulated strategy")
    for strategy, group in demos.groupby("strategy", dropna=False):
        print(f"  {strategy!s:20s} {len(group):3d} demos  max tilt median {group.max_tilt.median():6.1f} deg"
              f"  share of frames > 60 deg {group.share_over_60.mean():.2f}")
    rig_files = sorted((cache / args.task / "outputs" / "camera_rig").glob("*.json"))
    rig = rig_from_json(json.loads(rig_files[0].read_text()))
    print(f"closed-loop rollouts, {args.starts} dev starts")
    for method in args.methods.split(","):
        folders = sorted((cache / args.task / "policies").glob(f"{method}-seed0-*"))
        if not folders:
            print(f"  {method:12s} no cached policy")
            continue
        for folder in folders:
            t = rollout_tilts(folder, args.task, rig, args.starts)
            print(f"  {method:12s} {folder.name.split('-')[-1]}  success {int(t.success.sum())}/{len(t)}"
                  f"  max tilt median {t.max_tilt.median():6.1f} deg  rollouts with a frame > 60 deg "
                  f"{int((t.max_tilt > 60).sum())}/{len(t)}", flush=True)


if __name__ == "__main__":
    main()
