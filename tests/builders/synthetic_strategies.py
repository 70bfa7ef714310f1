"""Synthetic two-strategy trajectories in the unified schema, for tests and benchmarks.

Strategy A ("top-down"): travel at height with a fixed orientation, descend onto the object, close,
lift. Strategy B ("side"): descend first while rolling the wrist 1.2 rad about y, slide in
sideways, close, lift. Robot demos are A with tiny noise and start in a narrow region; human demos
start in a wider region and are half A-like (jitter + speed changes) and half B.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from pipeline.schema import EE_POS, EE_QUAT, EE_ROT6D, EE_ROTVEC, GRIPPER, GRIPPER_WIDTH

SIDE_ROLL = 1.2  # rad about the y axis for strategy B
TRAVEL_Z, GRASP_DZ = 0.25, 0.02


@dataclass(frozen=True)
class SyntheticSpec:
    n_robot: int = 8
    n_human: int = 40
    frames: int = 48
    fps: float = 10.0
    human_b_fraction: float = 0.5
    robot_start_halfwidth: float = 0.05  # metres around the nominal start
    human_start_halfwidth: float = 0.15
    human_jitter: float = 0.004
    task: str = "synthetic_pick"


def _smooth(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3 - 2 * u)


def strategy_path(strategy: str, start: np.ndarray, goal: np.ndarray, frames: int,
                  speed: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Position (T,3), rotvec (T,3), gripper (T,) for one demo."""
    u = np.clip(np.arange(frames) / (frames - 1) * speed, 0.0, 1.0)  # phase, saturates if fast
    grasp = np.array([goal[0], goal[1], goal[2] + GRASP_DZ])
    pos = np.empty((frames, 3))
    rotvec = np.zeros((frames, 3))
    p1 = _smooth(u / 0.5)  # first half
    p2 = _smooth((u - 0.5) / 0.25)  # third quarter
    lift = _smooth((u - 0.8) / 0.2)
    if strategy == "A":
        above = np.array([grasp[0], grasp[1], TRAVEL_Z])
        pos[:] = start + p1[:, None] * (above - start)
        pos += p2[:, None] * (grasp - above)
    elif strategy == "B":
        low = np.array([start[0], start[1], grasp[2]])
        pos[:] = start + p1[:, None] * (low - start)
        pos += p2[:, None] * (grasp - low)
        rotvec[:, 1] = SIDE_ROLL * p1
    else:
        raise ValueError(f"unknown strategy {strategy!r}")
    pos[:, 2] += lift * 0.15
    gripper = (u >= 0.77).astype(np.float64)
    return pos, rotvec, gripper


def make_two_strategy_frame(spec: SyntheticSpec = SyntheticSpec(), seed: int = 0
                            ) -> tuple[pd.DataFrame, dict[str, str]]:
    """Unified-trajectory table (with obj_target_x/y/z) and {demo id: "A" | "A_like" | "B"}."""
    rng = np.random.default_rng(seed)
    rows, strategy_of = [], {}
    nominal_start, nominal_goal = np.array([0.45, 0.0, 0.30]), np.array([0.55, 0.10, 0.05])
    n_b = int(round(spec.human_b_fraction * spec.n_human))
    b_index = set(rng.permutation(spec.n_human)[:n_b].tolist())
    demos = [("robot", f"robot-{i:03d}", "A") for i in range(spec.n_robot)]
    demos += [("human", f"human-{i:03d}", "B" if i in b_index else "A_like") for i in range(spec.n_human)]
    for embodiment, demo, strategy in demos:
        half = spec.robot_start_halfwidth if embodiment == "robot" else spec.human_start_halfwidth
        start = nominal_start + np.array([rng.uniform(-half, half), rng.uniform(-half, half), 0.0])
        goal = nominal_goal + np.array([rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.03), 0.0])
        speed = 1.0 if embodiment == "robot" else rng.uniform(0.85, 1.15)
        pos, rotvec, gripper = strategy_path("B" if strategy == "B" else "A", start, goal, spec.frames, speed)
        jitter = 0.0005 if embodiment == "robot" else spec.human_jitter
        pos = pos + rng.normal(0.0, jitter, pos.shape)
        rotvec = rotvec + rng.normal(0.0, 5 * jitter, rotvec.shape)
        rot = Rotation.from_rotvec(rotvec)
        quat_xyzw = rot.as_quat()
        mats = rot.as_matrix()
        table = pd.DataFrame({"demo": demo, "embodiment": embodiment, "task": spec.task,
                              "frame": np.arange(spec.frames), "timestamp": np.arange(spec.frames) / spec.fps})
        table[EE_POS] = pos
        table[EE_ROTVEC] = rotvec
        table[EE_ROT6D] = np.concatenate([mats[:, :, 0], mats[:, :, 1]], axis=1)
        table[EE_QUAT] = quat_xyzw[:, [3, 0, 1, 2]]
        table[GRIPPER] = gripper
        table[GRIPPER_WIDTH] = 0.08 * (1 - gripper)
        table[["obj_target_x", "obj_target_y", "obj_target_z"]] = np.broadcast_to(goal, (spec.frames, 3))
        rows.append(table)
        strategy_of[demo] = strategy
    return pd.concat(rows, ignore_index=True), strategy_of
