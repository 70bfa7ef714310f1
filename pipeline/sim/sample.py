"""The built-in sample data set: fixed seed, fixed size, two tasks (push_plate and close_drawer; pan_on_plate left
the set so that `make demo` fits 15 minutes on a 2-core AVX2 host: README "Time"). Regenerated only if missing.

Its truth tree has no per-frame object masks (`masks_<camera>.npz`): nothing reads them (`xdiff eval
segmentation` renders the true masks from the truth trajectory), and rendering them was about half of a
demo's generation time. `xdiff sim generate` still writes them."""

from __future__ import annotations

import argparse
import contextlib
import os
from pathlib import Path

import pandas as pd

from pipeline.io.layout import list_demos
from pipeline.sim.generate import GenerateConfig, generate, worker_pool

SAMPLE_SEED = 0
SAMPLE_TASKS = ("push_plate", "close_drawer")
SAMPLE_ROBOT_DEMOS = 5
SAMPLE_HUMAN_DEMOS = 12


def sample_counts(raw: Path, task: str) -> tuple[int, int]:
    return tuple(sum(d.startswith(f"{task}-") for d in list_demos(raw, kind)) for kind in ("robot", "human"))


def generate_sample(out: str | Path, *, seed: int = SAMPLE_SEED, tasks=SAMPLE_TASKS, robot_demos: int = SAMPLE_ROBOT_DEMOS,
                    human_demos: int = SAMPLE_HUMAN_DEMOS, workers: int = 0, progress: bool = True) -> pd.DataFrame:
    """Generate each task's sample demos into out/raw and out/truth unless they are already complete; one pool of
    simulation processes serves every task."""
    out = Path(out)
    todo = [task for task in tasks if sample_counts(out / "raw", task) != (robot_demos, human_demos)]
    if not todo:
        return pd.DataFrame()
    workers = workers or min(os.cpu_count() or 1, 4)
    with worker_pool(workers) if workers > 1 else contextlib.nullcontext() as pool:
        summaries = [generate(GenerateConfig(task=task, robot_demos=robot_demos, human_demos=human_demos, seed=seed,
                                             out=out, overwrite=True, workers=workers, truth_masks=False),
                              progress=progress, pool=pool).assign(task=task) for task in todo]
    return pd.concat(summaries, ignore_index=True)


def main(argv: list[str] | None = None) -> None:
    """`python -m pipeline.sim.sample --out data`: the sample set, in a process of its own. The main job runs it so,
    because spawned simulation workers import their parent's main module, and the main job's imports Dagster and
    the asset definitions (about 15 s per worker)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("data"))
    parser.add_argument("--workers", type=int, default=0, help="simulation processes (0: the CPU count, at most 4)")
    args = parser.parse_args(argv)
    generate_sample(args.out, workers=args.workers)


if __name__ == "__main__":
    main()
