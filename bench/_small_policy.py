"""A small trained low-dim policy for the rollout benchmarks and tests (outcome irrelevant).

Trained for a few hundred steps on expert robot episodes run straight in the simulator (no
rendering): q_t from the true TCP pose, object columns from the true object positions.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.eval.observe import robot_q
from pipeline.learning import TrainConfig, UNetConfig, build_chunks, train_policy
from pipeline.learning.learning_config import DiffusionConfig, OptimConfig
from pipeline.schema import Q_COLUMNS
from pipeline.sim.episodes import run_robot_expert
from pipeline.sim.scene import SimWorld
from pipeline.sim.tasks import get_task


def expert_table(task_name: str, demos: int, seed: int = 1000) -> pd.DataFrame:
    task = get_task(task_name)
    world = SimWorld(task)
    rows = []
    for d in range(demos):
        rng = np.random.default_rng([seed, d])
        state = task.sample_state(rng, "wide")
        log = run_robot_expert(world, state, rng)
        for f in range(log.num_frames):
            q = robot_q(log.ee_poses[f], bool(log.gripper_closed[f]))
            row = {"demo": f"{task_name}-robot-{d:04d}", "embodiment": "robot", "task": task_name, "frame": f,
                   **dict(zip(Q_COLUMNS, (float(v) for v in q)))}
            for o, pose in log.object_poses[f].items():
                row.update({f"obj_{o}_{a}": float(pose[k, 3]) for k, a in enumerate("xyz")})
            rows.append(row)
    return pd.DataFrame(rows)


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
