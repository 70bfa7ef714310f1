"""End-effector waypoints and their minimum-jerk time parametrization (shared by expert and human)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation, Slerp


@dataclass
class Waypoint:
    """Reach `pose` (4x4 TCP pose, base frame) in `duration` s, then hold for `hold` s.

    `gripper_closed` is the gripper (or hand pinch) state from the end of this segment on.
    `attach`/`release` name an object the human hand welds on arrival / lets go of (robot ignores them).
    """

    pose: np.ndarray
    duration: float
    gripper_closed: bool
    hold: float = 0.0
    attach: str | None = None
    release: str | None = None


@dataclass
class TimedPath:
    times: np.ndarray  # (T,)
    poses: np.ndarray  # (T, 4, 4)
    gripper_closed: np.ndarray  # (T,) bool
    events: list[tuple[int, str, str]] = field(default_factory=list)  # (step, "attach"|"release", object)
    # Human v5 (pipeline.sim.human_v5): control steps of the reach from rest, and the hand's open / pinch
    # apertures where they differ from the defaults (None: episodes.OPEN_APERTURE / PINCH_APERTURE).
    reach_steps: int = 0
    open_aperture: float | None = None
    pinch_aperture: float | None = None


def pose(position, rotation: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = rotation
    out[:3, 3] = position
    return out


def min_jerk(tau: np.ndarray) -> np.ndarray:
    tau = np.clip(tau, 0.0, 1.0)
    return tau**3 * (10 - 15 * tau + 6 * tau**2)


def parametrize(start: np.ndarray, start_closed: bool, waypoints: list[Waypoint], dt: float) -> TimedPath:
    """Sample the piecewise min-jerk path through `waypoints` every `dt` seconds."""
    poses, closed, events = [start[None]], [start_closed], []
    current, state = start, start_closed
    for wp in waypoints:
        n = max(1, int(round(wp.duration / dt)))
        s = min_jerk(np.arange(1, n + 1) / n)
        slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([current[:3, :3], wp.pose[:3, :3]])))
        seg = np.repeat(np.eye(4)[None], n, axis=0)
        seg[:, :3, :3] = slerp(s).as_matrix()
        seg[:, :3, 3] = current[:3, 3] + s[:, None] * (wp.pose[:3, 3] - current[:3, 3])
        poses.append(seg)
        closed += [state] * (n - 1) + [wp.gripper_closed]
        state = wp.gripper_closed
        arrive = sum(len(p) for p in poses) - 1
        if wp.attach:
            events.append((arrive, "attach", wp.attach))
        if wp.release:
            events.append((arrive, "release", wp.release))
        hold = int(round(wp.hold / dt))
        if hold:
            poses.append(np.repeat(wp.pose[None], hold, axis=0))
            closed += [state] * hold
        current = wp.pose
    all_poses = np.concatenate(poses)
    return TimedPath(np.arange(len(all_poses)) * dt, all_poses, np.array(closed, dtype=bool), events)


def yaw_rotation(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def top_down(yaw: float) -> np.ndarray:
    """Gripper pointing down (z_E = -z), finger opening axis y_E at angle yaw+90deg in the table plane."""
    base = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
    return yaw_rotation(yaw) @ base


def interpolate_poses(times: np.ndarray, poses: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Linear position / slerp rotation interpolation of a pose path at `query` times (clamped)."""
    query = np.clip(query, times[0], times[-1])
    out = np.repeat(np.eye(4)[None], len(query), axis=0)
    for k in range(3):
        out[:, k, 3] = np.interp(query, times, poses[:, k, 3])
    if len(times) == 1:
        out[:, :3, :3] = poses[0, :3, :3]
    else:
        out[:, :3, :3] = Slerp(times, Rotation.from_matrix(poses[:, :3, :3]))(query).as_matrix()
    return out


def hand_tremor(n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) position noise of a human hand: smooth (Hann-filtered, 21 steps), 1.5 mm RMS, 0.4 of it in z."""
    tremor = rng.normal(0.0, 1.0, size=(n + 40, 3))
    kernel = np.hanning(21)
    kernel /= kernel.sum()
    tremor = np.stack([np.convolve(tremor[:, k], kernel, mode="same") for k in range(3)], axis=1)[20:20 + n]
    tremor *= 0.0015 / max(tremor.std(), 1e-9)
    tremor[:, 2] *= 0.4
    return tremor
