"""A small trained low-dim policy for the rollout benchmarks and tests (outcome irrelevant).

Trained for a few hundred steps on expert robot episodes run straight in the simulator (no
rendering): q_t from the true TCP pose, object columns from the true object positions.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the test data builders

from builders.synthetic_policy import expert_frames  # noqa: E402
from pipeline.learning import TrainConfig, UNetConfig, build_chunks, train_policy  # noqa: E402
from pipeline.learning.learning_config import DiffusionConfig, OptimConfig  # noqa: E402


def expert_table(task_name: str, demos: int, seed: int = 1000) -> pd.DataFrame:
    return expert_frames(task_name, demos, seed)[0]


def small_policy(task_name: str = "push_plate", *, demos: int = 8, steps: int = 300, down_dims=(32, 64, 128),
                 inference_steps: int = 10, seed: int = 0, cache: str | Path | None = None):
    """Train (or load from `cache`, a checkpoint path, when it exists) the small policy."""
    from pipeline.learning.training import load_policy

    if cache is not None and Path(cache).is_file():
        return load_policy(cache)
    chunks = build_chunks(expert_table(task_name, demos))
    cfg = TrainConfig(method="robot_only", num_steps=int(steps), batch_size=64, seed=seed, progress=False,
                      unet=UNetConfig(down_dims=list(down_dims)), optim=OptimConfig(warmup_steps=20, lr=1e-3),
                      diffusion=DiffusionConfig(num_inference_steps=int(inference_steps)))
    return train_policy(chunks, cfg, checkpoint_path=cache).policy
