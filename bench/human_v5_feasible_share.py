"""Share of replay-feasible human demos per task and strategy for a generator version (docs/evaluation.md,
"Bench v5"): generates `--demos` human demos per task without video and reads their replay labels.

    PYTHONPATH=$PWD MUJOCO_GL=egl OMP_NUM_THREADS=1 .venv/bin/python bench/human_v5_feasible_share.py \
        --demos 20 --out /tmp/v5gen [--human-version 5] [--tasks a,b]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import pandas as pd

from pipeline.sim.generate import GenerateConfig, generate
from pipeline.sim.tasks import TASK_NAMES


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demos", type=int, default=20)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--human-version", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tasks", default=",".join(TASK_NAMES))
    args = ap.parse_args()
    rows = []
    for task in args.tasks.split(","):
        t0 = time.time()
        summary = generate(GenerateConfig(task=task, robot_demos=0, human_demos=args.demos, seed=args.seed, out=args.out,
                                          render_video=False, truth_masks=False, workers=1,
                                          human_version=args.human_version, overwrite=True), progress=False)
        summary["task"] = task
        rows.append(summary)
        print(f"{task}: feasible share {summary.feasible.mean():.3f} of {len(summary)} ({time.time() - t0:.0f} s)")
        print(summary.groupby("strategy").feasible.agg(["mean", "count"]).to_string())
    table = pd.concat(rows, ignore_index=True)
    table.to_csv(args.out / "feasible_share.csv", index=False)
    print(f"all: feasible share {table.feasible.mean():.3f} of {len(table)}")


if __name__ == "__main__":
    main()
