"""The built-in sample data set: fixed seed, fixed size, two tasks (push_plate and close_drawer; pan_on_plate left
the set so that `make demo` fits 15 minutes on a 2-core AVX2 host: README "Time"). Regenerated only if missing.

Its truth tree has no per-frame object masks (`masks_<camera>.npz`): nothing reads them (`xdiff eval
segmentation` renders the true masks from the truth trajectory), and rendering them was about a third of a
demo's generation time. `xdiff sim generate` still writes them."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from pipeline.io.layout import list_demos
from pipeline.sim.generate import GenerateConfig, generate

SAMPLE_SEED = 0
SAMPLE_TASKS = ("push_plate", "close_drawer")
SAMPLE_ROBOT_DEMOS = 5
SAMPLE_HUMAN_DEMOS = 12


def sample_counts(raw: Path, task: str) -> tuple[int, int]:
    return tuple(sum(d.startswith(f"{task}-") for d in list_demos(raw, kind)) for kind in ("robot", "human"))


def generate_sample(out: str | Path, *, seed: int = SAMPLE_SEED, tasks=SAMPLE_TASKS, robot_demos: int = SAMPLE_ROBOT_DEMOS,
                    human_demos: int = SAMPLE_HUMAN_DEMOS, workers: int = 0, progress: bool = True) -> pd.DataFrame:
    """Generate each task's sample demos into out/raw and out/truth unless they are already complete."""
    out = Path(out)
    summaries = []
    for task in tasks:
        if sample_counts(out / "raw", task) == (robot_demos, human_demos):
            continue
        summary = generate(GenerateConfig(task=task, robot_demos=robot_demos, human_demos=human_demos, seed=seed,
                                          out=out, overwrite=True, workers=workers, truth_masks=False),
                           progress=progress)
        summaries.append(summary.assign(task=task))
    return pd.concat(summaries, ignore_index=True) if summaries else pd.DataFrame()
