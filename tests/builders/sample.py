"""Tiny raw trees for tests and the benchmark, in docs/data-format.md v1.

Built from the geometry stage's synthetic helpers (rendered checkerboard captures, projected
hand keypoints with noise) plus smooth robot episodes with logged TCP poses: a few seconds to
write, every hand fully visible, so every stage has work to do. The simulator
(`xdiff sim generate`) is the realistic source; `bench/incremental.py --source sim` uses it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from builders import synthetic_rig as syn
from pipeline.io import atomic, layout
from pipeline.io.layout import write_meta

SESSION = "calib_000"
TASK = "push_plate"
SCENE = {"plate_xy": [0.5, 0.0]}  # initial object layout the feasibility replay starts from


def write_calibration(raw_root: Path, session: str = SESSION, num_views: int = 8, seed: int = 0) -> dict:
    cams = syn.two_camera_rig()
    board = syn.BoardSpec(8, 5, 0.03, origin_black=True)
    syn.write_calibration_session(raw_root, session, cams, board, num_views=num_views, seed=seed, noise_std=1.0)
    return cams


def write_human(raw_root: Path, demo_id: str, cams: dict, seed: int, num_frames: int = 40,
                session: str = SESSION) -> None:
    rng = np.random.default_rng(seed)
    R, wrist, aperture = syn.hand_track(num_frames, rng)
    records = syn.observe_keypoints(cams, syn.hand_keypoints(R, wrist, aperture), noise_px=0.5, rng=rng)
    syn.write_human_demo(raw_root, demo_id, records, task=TASK, calibration=session)
    meta = layout.read_meta(raw_root, "human", demo_id).raw
    write_meta(raw_root, {**{k: v for k, v in meta.items() if k != "format_version"}, "scene": SCENE})


def write_robot(raw_root: Path, demo_id: str, seed: int, num_frames: int = 40, fps: float = 10.0,
                session: str = SESSION, task: str = TASK) -> None:
    rng = np.random.default_rng(seed)
    s = np.linspace(0.0, 1.0, num_frames)
    start = np.array([0.35, -0.15, 0.25]) + rng.uniform(-0.03, 0.03, 3)
    goal = np.array([0.6, 0.15, 0.12]) + rng.uniform(-0.03, 0.03, 3)
    ease = 3 * s ** 2 - 2 * s ** 3
    pos = start + (goal - start) * ease[:, None]
    closed = ((s > 0.35) & (s < 0.8)).astype(np.int8)
    frame = pd.DataFrame({"frame": np.arange(num_frames, dtype=np.int32), "timestamp": np.arange(num_frames) / fps})
    home = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.785])
    for j in range(7):
        frame[f"joint_pos_{j}"] = home[j] + 0.2 * ease * (1 if j % 2 else -1)
    frame["gripper_width"] = np.where(closed == 1, 0.02, 0.08)
    frame["gripper_command"] = closed
    for k, axis in enumerate("xyz"):
        frame[f"ee_pos_{axis}"] = pos[:, k]
    for k, (axis, value) in enumerate(zip("wxyz", (0.0, 1.0, 0.0, 0.0))):  # TCP pointing down
        frame[f"ee_quat_{axis}"] = value
    write_meta(raw_root, {"demo_id": demo_id, "embodiment": "robot", "task": task, "calibration": session,
                          "cameras": ["cam0", "cam1"], "fps": fps, "num_frames": num_frames, "scene": SCENE,
                          "robot": {"urdf": "example-robot-data:panda", "ee_frame": "panda_hand_tcp"}})
    atomic.write_parquet(Path(raw_root) / "robot" / demo_id / "episode.parquet", frame)


def human_id(i: int) -> str:
    return f"{TASK}-human-{i:04d}"


def robot_id(i: int) -> str:
    return f"{TASK}-robot-{i:04d}"


def write_tiny_raw(raw_root: str | Path, human: int = 2, robot: int = 2, seed: int = 0,
                   num_frames: int = 40) -> Path:
    """Calibration session + `human` human demos + `robot` robot demos under raw_root."""
    raw_root = Path(raw_root)
    cams = write_calibration(raw_root, seed=seed)
    for i in range(human):
        write_human(raw_root, human_id(i), cams, seed=seed * 1000 + i, num_frames=num_frames)
    for i in range(robot):
        write_robot(raw_root, robot_id(i), seed=seed * 1000 + 500 + i, num_frames=num_frames)
    return raw_root
