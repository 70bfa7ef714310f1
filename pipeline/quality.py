"""Per-demo data-quality rules as data: each check returns a `Check`, and a demo's verdict row says
whether it may train (`usable`) and why not (`reason`, in words).

The per-demo assets report the same `Check`s as Dagster asset checks; the fan-in reads only the
verdict rows (pipeline.learning.dataset), never a run's history.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from typing import Iterable, Optional

import numpy as np
import pandas as pd

from pipeline.schema import EE_POS

ERROR, WARN = "error", "warn"  # an error check keeps the demo out of training; a warning does not


@dataclass(frozen=True)
class Check:
    name: str  # e.g. "trajectory_jumps"
    stage: str  # the per-demo stage whose output it judges, e.g. "human_trajectory"
    passed: bool
    reason: str  # in words, for a person: "44 % of frames without a hand pose (limit 25 %)"
    severity: str = ERROR
    figures: dict = field(default_factory=dict)

    @property
    def blocks(self) -> bool:
        return not self.passed and self.severity == ERROR


def keypoint_coverage(keypoints: pd.DataFrame, cameras, num_frames: int) -> dict[str, float]:
    """Per camera: share of the demo's frames that have at least one detected joint."""
    detected = keypoints[keypoints["confidence"] > 0]
    return {cam: float(detected.loc[detected["camera"] == cam, "frame"].nunique()) / max(num_frames, 1)
            for cam in cameras}


def keypoint_check(keypoints: pd.DataFrame, cameras, num_frames: int, min_coverage: float) -> Check:
    coverage = keypoint_coverage(keypoints, cameras, num_frames)
    worst_cam = min(coverage, key=coverage.get) if coverage else None
    worst = coverage.get(worst_cam, 0.0) if worst_cam else 0.0
    ok = worst >= min_coverage
    reason = (f"every camera sees the hand in >= {min_coverage:.0%} of frames" if ok else
              f"camera {worst_cam} sees the hand in {worst:.0%} of frames (limit {min_coverage:.0%})")
    return Check("keypoint_coverage", "keypoints_2d", ok, reason,
                 figures={"worst_camera_coverage": worst, "coverage": coverage, "threshold": min_coverage})


def trajectory_problems(trajectory: pd.DataFrame, fps: float | None = None) -> dict[str, float]:
    """Non-finite share and the largest frame-to-frame TCP speed of a unified trajectory."""
    ordered = trajectory.sort_values("frame")
    pos = ordered[EE_POS].to_numpy(float)
    t = ordered["timestamp"].to_numpy(float)
    finite = np.isfinite(pos).all(axis=1)
    speed = 0.0
    if finite.sum() >= 2:
        p, tt = pos[finite], t[finite]
        dt = np.diff(tt)
        if fps:
            dt = np.where(dt > 0, dt, 1.0 / fps)
        step = np.linalg.norm(np.diff(p, axis=0), axis=1)
        speed = float(np.max(step / np.maximum(dt, 1e-6))) if len(step) else 0.0
    return {"non_finite_fraction": float(1.0 - finite.mean()) if len(finite) else 1.0, "max_speed_m_s": speed}


def trajectory_check(trajectory: pd.DataFrame, stage: str, fps: float | None, max_non_finite: float,
                     max_speed_m_s: float, what: str = "pose") -> Check:
    problems = trajectory_problems(trajectory, fps)
    gaps, speed = problems["non_finite_fraction"], problems["max_speed_m_s"]
    words = []
    if gaps > max_non_finite:
        words.append(f"{gaps:.0%} of frames without a {what} (limit {max_non_finite:.0%})")
    if speed > max_speed_m_s:
        words.append(f"TCP speed reaches {speed:.2f} m/s (limit {max_speed_m_s} m/s)")
    ok = not words
    reason = "; ".join(words) if words else f"{gaps:.0%} of frames without a {what}, top speed {speed:.2f} m/s"
    return Check("trajectory_jumps", stage, ok, reason,
                 figures={**problems, "max_allowed_speed_m_s": max_speed_m_s, "max_non_finite": max_non_finite})


def object_check(object_state: Optional[pd.DataFrame], stage: str, min_visibility: float) -> Check:
    """Warn when an object is rarely triangulated; a demo without video has no object state (an error only for
    the tasks that need objects, which the fan-in decides)."""
    if object_state is None or object_state.empty:
        return Check("object_visibility", stage, False, "demo has no video: no object state", WARN,
                     figures={"has_video": False})
    visibility = {c[len("obj_"):-len("_valid")]: float(object_state[c].mean())
                  for c in object_state.columns if c.startswith("obj_") and c.endswith("_valid")}
    worst_obj = min(visibility, key=visibility.get) if visibility else None
    worst = visibility.get(worst_obj, 0.0) if worst_obj else 0.0
    ok = worst >= min_visibility
    reason = (f"every object triangulated in >= {min_visibility:.0%} of frames" if ok else
              f"{worst_obj} triangulated in {worst:.0%} of frames (limit {min_visibility:.0%})")
    return Check("object_visibility", stage, ok, reason, WARN,
                 figures={"has_video": True, "visibility": visibility, "worst_object_visibility": worst})


VERDICT_COLUMNS = ["demo", "embodiment", "task", "raw_hash", "usable", "reason", "feasible", "has_object_state",
                   "checks"]


def verdict_row(demo: str, embodiment: str, task: str, raw_hash: str, checks: Iterable[Check], *,
                feasible: Optional[bool] = None, has_object_state: bool = False) -> pd.DataFrame:
    """The one-row verdict table of a demo: usable unless an error check failed; `checks` as JSON."""
    checks = list(checks)
    blocking = [c for c in checks if c.blocks]
    reason = "; ".join(f"{c.stage}:{c.name}: {c.reason}" for c in blocking)
    return pd.DataFrame([{
        "demo": demo, "embodiment": embodiment, "task": task, "raw_hash": raw_hash, "usable": not blocking,
        "reason": reason, "feasible": feasible if feasible is not None else embodiment == "robot",
        "has_object_state": bool(has_object_state),
        "checks": json.dumps([asdict(c) for c in checks], sort_keys=True, default=float)}], columns=VERDICT_COLUMNS)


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
