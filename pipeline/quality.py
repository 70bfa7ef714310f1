"""Per-demo data-quality rules as data: each check returns a `Check`, and a demo's verdict row says
whether it may train (`usable`) and why not (`reason`, in words).

The per-demo assets report the same `Check`s as Dagster asset checks; the fan-in reads only the
verdict rows (pipeline.learning.dataset), never a run's history, and decides nothing of its own: every reason a
demo stays out of training is in its verdict row, as a failed `error` check --

* the per-demo checks of its stages (keypoint coverage, pose gaps and jumps);
* `trainable` (`trainable_check`): at least one chunk's worth of gap-free frames, a demo with video has every task
  object triangulated at least once, and a demo without object state (no video) is not in a task whose other
  registered demos have video (`object_state_problem`: the task then trains on its objects' state);

-- or is added to the row where the fan-in reads it (`current_verdict`): the demo's raw folder is refused by
registration now (an id clash, say), changed since the verdict was made, or gone; and `current_object_state`
judges the object-state rule again against the task's raw tree as it stands now (a demo with video registered
after the verdict was made). Every reason names demo, file and field through pipeline.errors.refusal.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterable, Optional, Sequence

import numpy as np
import pandas as pd

from pipeline.errors import refusal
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
    demo: Optional[str] = None  # where the problem is, when the check knows it (pipeline.errors.refusal)
    file: Optional[str] = None
    field: Optional[str] = None

    @property
    def blocks(self) -> bool:
        return not self.passed and self.severity == ERROR

    @property
    def message(self) -> str:
        """The reason with the demo, file and field it names (the formatter every refusal shares)."""
        return refusal(self.reason, demo=self.demo, file=self.file, field=self.field)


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
    """Warn when an object is rarely triangulated; a demo without video has no object state (it is left out of
    training where other demos of its task have video: the `trainable` check, object_state_problem)."""
    if object_state is None or object_state.empty:
        return Check("object_visibility", stage, False, "demo has no video: no object state (left out of training "
                     "where other demos of its task have video: see trainable)", WARN, figures={"has_video": False},
                     field="video")
    visibility = {c[len("obj_"):-len("_valid")]: float(object_state[c].mean())
                  for c in object_state.columns if c.startswith("obj_") and c.endswith("_valid")}
    worst_obj = min(visibility, key=visibility.get) if visibility else None
    worst = visibility.get(worst_obj, 0.0) if worst_obj else 0.0
    ok = worst >= min_visibility
    reason = (f"every object triangulated in >= {min_visibility:.0%} of frames" if ok else
              f"{worst_obj} triangulated in {worst:.0%} of frames (limit {min_visibility:.0%})")
    return Check("object_visibility", stage, ok, reason, WARN,
                 figures={"has_video": True, "visibility": visibility, "worst_object_visibility": worst})


TRAINABLE = "trainable"  # the check that says whether the fan-in can cut chunks from the demo


def object_state_problem(demo: str, task: str, *, has_object_state: bool, video_demos: Iterable[str],
                         missing_video: Sequence[str] = ()) -> Optional[tuple[str, Optional[str], str]]:
    """The one object-state rule, (reason, file, field) or None: a demo without object state is not usable where
    other registered demos of its task have video.

    A demo's object state comes only from its video (pipeline.process.perceive_objects segments every camera's
    frames and triangulates the task objects with the rig), and registration lets a demo have video in every camera
    or in none. A task whose demos have video trains on its objects' state, so a demo of it without video (its
    `video.mp4` missing: `missing_video`, one path per camera) has no state to train on. A task none of whose
    registered demos has video (a keypoints-only tree: `xdiff sim generate --no-video`, the sample trees) trains
    without object state, and its demos are usable. `video_demos` are the task's registered demos with video; the
    verdict's `trainable` check and the fan-in's `current_object_state` both call this with the raw tree's."""
    others = sorted(set(video_demos) - {demo})
    if has_object_state or not others:
        return None
    named = ", ".join(others[:3]) + (", ..." if len(others) > 3 else "")
    reason = f"no object state (no video) while other demos of task {task} have video ({len(others)}: {named})"
    if missing_video:
        cameras = ", ".join(Path(p).parent.name for p in missing_video)
        reason += f": no video.mp4 or frames/ in camera {cameras}, so none of the task's objects is seen"
    return reason, (str(missing_video[0]) if missing_video else None), "video"


def trainable_check(stage: str, demo: str, task: str, *, run_frames: int, horizon: int, num_frames: int,
                    meta_file: Optional[str], has_video: bool, untriangulated: Iterable[str],
                    video_demos: Iterable[str] = (), missing_video: Sequence[str] = ()) -> Check:
    """The fan-in's needs of one demo, as an error check of its verdict: `run_frames` (the longest run of frames
    whose training columns are all finite) holds at least one chunk (`horizon` frames), a demo with video
    (`has_video`: it has object state) triangulates every task object at least once, and a demo without it is not
    in a task whose other registered demos have video (`video_demos`; `object_state_problem`)."""
    missing = sorted(untriangulated)
    video_demos = sorted(set(video_demos) - {demo})
    problems: list[tuple[str, Optional[str], str]] = []  # (reason, file, field)
    if run_frames < horizon and num_frames < horizon:
        problems.append((f"too few frames for one chunk: {num_frames} frame{'s' if num_frames != 1 else ''} in the "
                         f"demo (a chunk needs {horizon})", meta_file, "num_frames"))
    elif run_frames < horizon:
        problems.append((f"too few frames for one chunk: its longest gap-free run is {run_frames} frames (a chunk "
                         f"needs {horizon})", None, "frames"))
    if has_video and missing:
        problems.append((f"objects of task {task} never triangulated: {', '.join(missing)}", None, "object_state"))
    no_state = object_state_problem(demo, task, has_object_state=has_video, video_demos=video_demos,
                                    missing_video=missing_video)
    if no_state is not None:
        problems.append(no_state)
    figures = {"run_frames": int(run_frames), "horizon": int(horizon), "has_video": bool(has_video),
               "untriangulated_objects": missing, "task_video_demos": len(video_demos),
               "object_state_needed": no_state is not None, "problems": len(problems)}
    if not problems:
        return Check(TRAINABLE, stage, True, f"{run_frames} gap-free frames (a chunk needs {horizon})"
                     + ("" if has_video else "; no video, and no other demo of the task has video"),
                     figures=figures, demo=demo)
    first_file, first_field = problems[0][1], problems[0][2]
    return Check(TRAINABLE, stage, False, "; ".join(p[0] for p in problems), figures=figures, demo=demo,
                 file=first_file, field=first_field)


VERDICT_COLUMNS = ["demo", "embodiment", "task", "raw_hash", "usable", "reason", "feasible", "has_object_state",
                   "checks"]


def verdict_row(demo: str, embodiment: str, task: str, raw_hash: str, checks: Iterable[Check], *,
                feasible: Optional[bool] = None, has_object_state: bool = False) -> pd.DataFrame:
    """The one-row verdict table of a demo: usable unless an error check failed; `checks` as JSON."""
    checks = list(checks)
    blocking = [c for c in checks if c.blocks]
    reason = "; ".join(f"{c.stage}:{c.name}: {refusal(c.reason, demo=c.demo or demo, file=c.file, field=c.field)}"
                       for c in blocking)
    return pd.DataFrame([{
        "demo": demo, "embodiment": embodiment, "task": task, "raw_hash": raw_hash, "usable": not blocking,
        "reason": reason, "feasible": feasible if feasible is not None else embodiment == "robot",
        "has_object_state": bool(has_object_state),
        "checks": json.dumps([asdict(c) for c in checks], sort_keys=True, default=float)}], columns=VERDICT_COLUMNS)


def _refused(row: dict, reason: str) -> dict:
    """`row` as usable=False, `reason` first (a stored verdict that was usable gets this one reason)."""
    earlier = str(row.get("reason") or "") if not bool(row.get("usable")) else ""
    return {**row, "usable": False, "reason": "; ".join(r for r in (reason, earlier) if r)}


def current_verdict(row: dict, *, current_hash: Optional[str], refused: Optional[str] = None) -> dict:
    """A stored verdict row as it stands now: refused by registration (`refused`, the registry's message), made from
    raw bytes other than the folder's `current_hash`, or for a folder that is gone (None) is usable=False and says
    why, whatever it said when it was made."""
    demo = str(row.get("demo"))
    if refused is not None:
        return _refused(row, f"registration: the raw folder is refused now: {refused}")
    if current_hash is None:
        return _refused(row, refusal("registration: the raw folder is gone", demo=demo))
    if current_hash != row.get("raw_hash"):
        return _refused(row, refusal("stale: the raw folder changed since the demo was last processed successfully",
                                     demo=demo, field="raw_hash"))
    return row


def _stored_checks(row: dict) -> list[dict]:
    try:
        checks = json.loads(row.get("checks") or "[]")
    except (TypeError, json.JSONDecodeError):
        return []
    return checks if isinstance(checks, list) else []


def current_object_state(row: dict, video_demos: Iterable[str], *, missing_video: Sequence[str] = (),
                         lift: bool = False) -> dict:
    """A verdict row under the object-state rule (`object_state_problem`) with the task's registered demos with
    video as they stand now: a demo without object state becomes usable=False when a demo with video joined its
    task after the verdict was made. With `lift` (the raw tree was read, not guessed from rows), a verdict that
    the rule alone refused is usable again once no other demo of its task has video."""
    demo, task = str(row.get("demo")), str(row.get("task"))
    problem = object_state_problem(demo, task, has_object_state=bool(row.get("has_object_state")),
                                   video_demos=video_demos, missing_video=missing_video)
    checks = _stored_checks(row)
    trainable = next((c for c in checks if c.get("name") == TRAINABLE), None)
    figures = (trainable or {}).get("figures") or {}
    judged = bool(figures.get("object_state_needed"))
    if problem is not None and not judged:
        reason, file, field_ = problem
        return _refused(row, refusal(reason, demo=demo, file=file, field=field_))
    if problem is None and judged and lift and not bool(row.get("usable")):
        blocking = [c for c in checks if not c.get("passed", True) and c.get("severity", ERROR) == ERROR]
        if blocking == [trainable] and figures.get("problems") == 1:
            return {**row, "usable": True, "reason": ""}
    return row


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
