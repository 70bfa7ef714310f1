"""A few-step robot-only policy trained on straight-line synthetic robot frames, for tests and latency benchmarks
where a policy's outputs matter only in shape, columns and determinism, never in quality (bench/_small_policy.py
trains one that can act), and scripted-expert frames to train such policies on."""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np
import pandas as pd

from pipeline.learning import DiffusionConfig, TrainConfig, UNetConfig, build_chunks, train_policy
from pipeline.learning.learning_config import OptimConfig
from pipeline.runtime.observer import robot_q
from pipeline.schema import Q_COLUMNS
from pipeline.sim.episodes import run_robot_expert
from pipeline.sim.robot_model import HOME_Q
from pipeline.sim.scene import SimWorld
from pipeline.sim.tasks import get_task


def straight_line_frames(task_name: str = "push_plate", *, demos: int = 2, frames: int = 20,
                         moving_objects: bool = True, close_gripper_after: Optional[int] = None) -> pd.DataFrame:
    """Robot frames in the unified schema: the TCP moves in a straight line from its home pose (demo d offset
    2 mm in y per d), every object of the task sits at x = 0.5 m (moving 1 cm per frame when moving_objects), and
    the gripper closes after frame `close_gripper_after` (never when None)."""
    world = SimWorld(get_task(task_name))
    world.reset(HOME_Q, 0.08)
    q0 = robot_q(world.tcp_pose(), False)
    rows = []
    for d in range(demos):
        for f in range(frames):
            closed = float(close_gripper_after is not None and f > close_gripper_after)
            row = {"demo": f"{task_name}-robot-{d:04d}", "embodiment": "robot", "task": task_name, "frame": f,
                   **dict(zip(Q_COLUMNS, q0 + np.array([0.005 * f, 0.002 * d, -0.002 * f, 0, 0, 0, closed])))}
            for o in world.task.objects:
                row.update({f"obj_{o}_x": 0.5 + (0.01 * f if moving_objects else 0.0), f"obj_{o}_y": 0.0,
                            f"obj_{o}_z": 0.02})
            rows.append(row)
    return pd.DataFrame(rows)


def expert_frames(task_name: str, demos: int, seed: int = 1000) -> tuple[pd.DataFrame, np.ndarray]:
    """Scripted-expert robot episodes run straight in the simulator (no rendering), as unified robot frames (q_t from
    the true TCP pose, object columns from the true object positions), and every frame's true TCP pose (N, 4, 4).
    Episode d starts from the wide distribution with rng [seed, d]."""
    task = get_task(task_name)
    world = SimWorld(task)
    rows, poses = [], []
    for d in range(demos):
        rng = np.random.default_rng([seed, d])
        log = run_robot_expert(world, task.sample_state(rng, "wide"), rng)
        for f in range(log.num_frames):
            row = {"demo": f"{task_name}-robot-{d:04d}", "embodiment": "robot", "task": task_name, "frame": f,
                   **dict(zip(Q_COLUMNS, (float(v) for v in robot_q(log.ee_poses[f], bool(log.gripper_closed[f])))))}
            for o, pose in log.object_poses[f].items():
                row.update({f"obj_{o}_{a}": float(pose[k, 3]) for k, a in enumerate("xyz")})
            rows.append(row)
            poses.append(log.ee_poses[f])
    return pd.DataFrame(rows), np.stack(poses)


def few_step_policy(task_name: str = "push_plate", *, steps: int = 2, down_dims: Sequence[int] = (16, 32),
                    inference_steps: Optional[int] = None, **frames_kwargs):
    """A robot_only DiffusionPolicy trained for `steps` steps (batch 8) on straight_line_frames(**frames_kwargs)."""
    diffusion = DiffusionConfig() if inference_steps is None else DiffusionConfig(num_inference_steps=int(inference_steps))
    cfg = TrainConfig(method="robot_only", num_steps=int(steps), batch_size=8, progress=False,
                      unet=UNetConfig(down_dims=list(down_dims)), optim=OptimConfig(warmup_steps=1),
                      diffusion=diffusion)
    return train_policy(build_chunks(straight_line_frames(task_name, **frames_kwargs)), cfg).policy
