"""Data-quality measures behind the asset checks (pure functions, also used by the fan-in)."""

from __future__ import annotations

import numpy as np
import pandas as pd

from pipeline.schema import EE_POS

MAX_EE_SPEED_M_S = 2.0  # faster than a Panda's TCP can move: a tracking or retargeting glitch
MIN_KEYPOINT_COVERAGE = 0.5  # share of frames with a detected hand, in the worst camera
MAX_NON_FINITE = 0.25  # frames without a pose (long keypoint gaps); the feasibility replay's own limit


def keypoint_coverage(keypoints: pd.DataFrame, cameras, num_frames: int) -> dict[str, float]:
    """Per camera: share of the demo's frames that have at least one detected joint."""
    detected = keypoints[keypoints["confidence"] > 0]
    return {cam: float(detected.loc[detected["camera"] == cam, "frame"].nunique()) / num_frames
            for cam in cameras}


def trajectory_problems(trajectory: pd.DataFrame, fps: float | None = None) -> dict[str, float]:
    """Non-finite share and the largest frame-to-frame TCP speed of a unified trajectory."""
    pos = trajectory.sort_values("frame")[EE_POS].to_numpy(float)
    t = trajectory.sort_values("frame")["timestamp"].to_numpy(float)
    finite = np.isfinite(pos).all(axis=1)
    speed = 0.0
    if finite.sum() >= 2:
        p, tt = pos[finite], t[finite]
        dt = np.diff(tt)
        if fps:
            dt = np.where(dt > 0, dt, 1.0 / fps)
        step = np.linalg.norm(np.diff(p, axis=0), axis=1)
        speed = float(np.max(step / np.maximum(dt, 1e-6))) if len(step) else 0.0
    return {"non_finite_fraction": float(1.0 - finite.mean()) if len(finite) else 1.0,
            "max_speed_m_s": speed}


def trajectory_ok(problems: dict[str, float]) -> bool:
    return problems["non_finite_fraction"] <= MAX_NON_FINITE and problems["max_speed_m_s"] <= MAX_EE_SPEED_M_S


def longest_finite_run(trajectory: pd.DataFrame, columns) -> pd.DataFrame:
    """The longest run of consecutive frames whose `columns` are all finite (chunks must not span gaps)."""
    ordered = trajectory.sort_values("frame")
    finite = np.isfinite(ordered[list(columns)].to_numpy(float)).all(axis=1)
    best, best_len, start = (0, 0), 0, None
    for i, ok in enumerate([*finite, False]):
        if ok and start is None:
            start = i
        elif not ok and start is not None:
            if i - start > best_len:
                best, best_len = (start, i), i - start
            start = None
    return ordered.iloc[best[0]:best[1]]
