"""Demos generated per minute, per task: full generation (videos + masks) against keypoints only
(no rendering) and against one worker process, as ratios.

    MUJOCO_GL=egl .venv/bin/python bench/sim_generate.py --demos 6
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

from pipeline.sim.generate import GenerateConfig, generate, generate_calibration


def rate(task: str, demos: int, workers: int, video: bool, seed: int) -> float:
    out = Path(tempfile.mkdtemp(prefix="bench_sim_"))
    try:
        # Calibration is generated once per folder; exclude it from the timing.
        generate_calibration(out / "raw", out / "truth", seed, views=2)
        start = time.perf_counter()
        generate(GenerateConfig(task=task, robot_demos=demos // 3, human_demos=demos - demos // 3, seed=seed,
                                out=out, workers=workers, render_video=video), progress=False)
        return demos / ((time.perf_counter() - start) / 60.0)
    finally:
        shutil.rmtree(out, ignore_errors=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--tasks", default="push_plate,pan_on_plate,close_drawer")
    parser.add_argument("--demos", type=int, default=6)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    print(f"{'task':<14} {'full/min':>9} {'1 worker':>9} {'no video':>9} {'workers x':>10} {'video cost':>10}")
    for task in args.tasks.split(","):
        full = rate(task, args.demos, args.workers, True, args.seed)
        single = rate(task, args.demos, 1, True, args.seed)
        keypoints_only = rate(task, args.demos, args.workers, False, args.seed)
        print(f"{task:<14} {full:9.1f} {single:9.1f} {keypoints_only:9.1f} {full / single:10.2f} "
              f"{keypoints_only / full:10.2f}")


if __name__ == "__main__":
    main()
