"""Diagnostic: does the classifier's k* of a human demo depend on whether the classifier trained on that demo?

If the classifier memorised its own human training chunks, their k* would sit above that of the held-out human
demos (ClassifierConfig.val_fraction), and cross-fitting (k* from a classifier that never saw the demo) would be
the fix. Reads the bench cache's k* tables (data/bench/<task>/classifier/kstar-seed<s>-<fp>.parquet) and the
simulator's feasibility truth; prints the median per-demo mean k* for train / held-out x feasible / infeasible.

    .venv/bin/python bench/kstar_heldout.py [--cache data/bench] [--fingerprint 9f87a13dd2]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.learning.classifier import split_demos
from pipeline.learning.learning_config import ClassifierConfig


class _DemoNames:
    """The two demo lists split_demos reads, without loading the chunks."""

    def __init__(self, robot: list[str], human: list[str]):
        self._by_kind = {"robot": sorted(robot), "human": sorted(human)}

    def demos(self, kind: str) -> list[str]:
        return self._by_kind[kind]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", default="data/bench")
    parser.add_argument("--fingerprint", default="9f87a13dd2", help="the classifier fingerprint of the k* tables")
    args = parser.parse_args()
    print("task seed | median k* (per-demo mean): train feasible / held-out feasible | train infeasible / held-out "
          "infeasible | n held-out feasible")
    for task_dir in sorted(p for p in Path(args.cache).iterdir() if (p / "classifier").is_dir()):
        for table in sorted((task_dir / "classifier").glob(f"kstar-seed*-{args.fingerprint}.parquet")):
            seed = int(table.name.split("-")[1].removeprefix("seed"))
            kstar = pd.read_parquet(table, columns=["demo", "kstar"]).groupby("demo").kstar.mean()
            robots = sorted(p.name for p in (task_dir / "gen" / "truth" / "robot").iterdir())
            _, held_out = split_demos(_DemoNames(robots, list(kstar.index)), ClassifierConfig().val_fraction, seed)
            held_out = set(held_out)
            feasible = {d: json.loads((task_dir / "gen" / "truth" / "human" / d / "feasibility.json").read_text())
                        ["feasible"] for d in kstar.index}

            def median(train: bool, feas: bool) -> float:
                picked = [d for d in kstar.index if (d not in held_out) == train and feasible[d] == feas]
                return float(np.median(kstar[picked])) if picked else float("nan")

            n_feasible_held = sum(feasible[d] for d in held_out if d in feasible)
            print(f"{task_dir.name} {seed} | {median(True, True):.0f} / {median(False, True):.0f} | "
                  f"{median(True, False):.0f} / {median(False, False):.0f} | {n_feasible_held}")


if __name__ == "__main__":
    main()
