"""Paired comparison of one method in two bench reports on the same starts (for example an ablation's report
against the main run's): per task the difference with its paired bootstrap 95 % CI and McNemar's p, and the
average over tasks (pipeline.eval.statistics). Uses the seeds both reports have for that method.

    .venv/bin/python bench/paired_reports.py docs/dev/state_conditioned/results.json docs/dev/results.json \
        --a xdiffusion --b xdiffusion
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from pipeline.eval import statistics as st


def outcome_matrix(report: dict, task: str, method: str, seeds: list[int]) -> np.ndarray:
    """(starts, seeds) success matrix of `method` on `task` from a results.json."""
    rows = [o for o in report["tasks"][task]["outcomes"] if o["method"] == method]
    cols = []
    for seed in seeds:
        by_start = {o["start"]: float(o["success"]) for o in rows if o["seed"] == seed}
        cols.append([by_start[s] for s in sorted(by_start)])
    return np.array(cols, dtype=float).T


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("report_a")
    parser.add_argument("report_b")
    parser.add_argument("--a", required=True, help="method in report A")
    parser.add_argument("--b", required=True, help="method in report B")
    args = parser.parse_args()
    a, b = (json.load(open(p)) for p in (args.report_a, args.report_b))
    pairs = {}
    print("task | A | B | A - B (points) [95 % CI] | McNemar p (first common seed)")
    for task in (t for t in a["tasks"] if t in b["tasks"]):
        seeds_a = {o["seed"] for o in a["tasks"][task]["outcomes"] if o["method"] == args.a}
        seeds_b = {o["seed"] for o in b["tasks"][task]["outcomes"] if o["method"] == args.b}
        seeds = sorted(seeds_a & seeds_b)
        if not seeds:
            continue
        xa, xb = outcome_matrix(a, task, args.a, seeds), outcome_matrix(b, task, args.b, seeds)
        diff, mc = st.paired_bootstrap_diff(xa, xb), st.mcnemar_exact(xa[:, 0], xb[:, 0])
        pairs[task] = (xa, xb)
        print(f"{task} | {int(xa.sum())}/{xa.size} | {int(xb.sum())}/{xb.size} | {100 * diff.estimate:+.0f} "
              f"[{100 * diff.lo:+.0f}, {100 * diff.hi:+.0f}] | {mc.p_value:.2f}")
    if pairs:
        m = st.average_margin(pairs).margin
        print(f"average over {len(pairs)} tasks: {100 * m.estimate:+.1f} [{100 * m.lo:+.1f}, {100 * m.hi:+.1f}]")


if __name__ == "__main__":
    main()
