"""Gripper keypoints, the Kabsch fit back to a TCP pose, and image-space tracks of the keypoints.

The point-based baselines (pointpolicy, motiontracks) describe the end effector by three points rigidly attached
to the TCP frame: the two fingertips at the open-finger positions (+-4 cm along the gripper's y axis) and a
wrist point 10 cm back along the approach axis. The geometry is fixed (the opening is a separate gripper
value), so the three points are never collinear and always determine the pose:

    pts = gripper_points(T)                   # (..., 3, 3) base-frame points of TCP poses T (..., 4, 4)
    T = pose_from_points(pts)                 # the rigid (Kabsch) fit of the model points to them
    uv = project_tracks(pts, rig)             # (..., cameras, 3, 2) pixels, cv2.projectPoints per camera
    pts = triangulate_tracks(uv, rig)         # back to base-frame points, cv2.triangulatePoints

Column names: keypoint actions/states `kp_<point>_<x|y|z>`; tracks `trk_<camera>_<point>_<u|v>` (cameras in
sorted order); the gripper column stays `gripper`.
"""

from __future__ import annotations

from itertools import combinations
from typing import Sequence

import cv2
import numpy as np
from scipy.signal import savgol_filter
from scipy.spatial.transform import Rotation

from pipeline.errors import DataError
from pipeline.geometry.retarget import matrix_from_rot6d
from pipeline.schema import EE_POS, EE_ROT6D, EE_ROTVEC, GRIPPER

POINT_NAMES = ("tip_a", "tip_b", "wrist")
FINGER_HALF_SPAN = 0.04  # m: each fingertip point, half the Panda's 8 cm opening
WRIST_BACK = 0.10  # m along -z (the approach axis points along +z)
# (3 points, xyz) in the TCP frame.
GRIPPER_POINTS_LOCAL = np.array([[0.0, FINGER_HALF_SPAN, 0.0], [0.0, -FINGER_HALF_SPAN, 0.0], [0.0, 0.0, -WRIST_BACK]])
KEYPOINT_COLUMNS = [f"kp_{p}_{a}" for p in POINT_NAMES for a in "xyz"]


def action_kind(columns: Sequence[str]) -> str:
    """What a policy's action columns hold: "keypoints" (kp_*), "tracks" (trk_*) or "pose" (anything else)."""
    first = columns[0] if len(columns) else ""
    if first.startswith("kp_"):
        return "keypoints"
    if first.startswith("trk_"):
        return "tracks"
    return "pose"


def track_columns(cameras: Sequence[str]) -> list[str]:
    return [f"trk_{c}_{p}_{a}" for c in sorted(cameras) for p in POINT_NAMES for a in "uv"]


def track_cameras(columns: Sequence[str]) -> list[str]:
    """The cameras named by `trk_<camera>_<point>_<u|v>` columns, in column order."""
    out: list[str] = []
    for col in columns:
        if col.startswith("trk_"):
            for p in POINT_NAMES:
                suffix = f"_{p}_u"
                if col.endswith(suffix):
                    out.append(col[len("trk_"):-len(suffix)])
    return out


# --- points <-> poses -------------------------------------------------------------------------------------------

def gripper_points(T: np.ndarray) -> np.ndarray:
    """(..., 4, 4) TCP poses -> (..., 3, 3) base-frame gripper points (POINT_NAMES order)."""
    T = np.asarray(T, dtype=np.float64)
    return np.einsum("...ij,pj->...pi", T[..., :3, :3], GRIPPER_POINTS_LOCAL) + T[..., None, :3, 3]


def kabsch(model: np.ndarray, observed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rotation R and translation t minimising sum |R model_i + t - observed_i|^2 (proper: det R = +1).

    model, observed: (P, 3) with P >= 3 non-collinear points. The rotation is scipy's `Rotation.align_vectors` of
    the centred sets (the Kabsch solution, always a rotation); t then maps the model's centroid onto the observed."""
    model, observed = np.asarray(model, np.float64), np.asarray(observed, np.float64)
    mc, oc = model.mean(axis=0), observed.mean(axis=0)
    rotation, _ = Rotation.align_vectors(observed - oc, model - mc)
    R = rotation.as_matrix()
    return R, oc - R @ mc


def pose_from_points(points: np.ndarray) -> np.ndarray:
    """(3, 3) predicted gripper points -> the 4x4 TCP pose whose gripper points fit them best (Kabsch)."""
    R, t = kabsch(GRIPPER_POINTS_LOCAL, points)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def poses_from_columns(values: np.ndarray, columns: Sequence[str]) -> np.ndarray:
    """(N, D) rows named by `columns` holding a TCP pose (position + 6D rotation, or axis-angle) -> (N, 4, 4)."""
    values = np.asarray(values, dtype=np.float64)
    idx = {c: i for i, c in enumerate(columns)}
    T = np.tile(np.eye(4), (len(values), 1, 1))
    T[:, :3, 3] = values[:, [idx[c] for c in EE_POS]]
    if all(c in idx for c in EE_ROT6D):
        T[:, :3, :3] = matrix_from_rot6d(values[:, [idx[c] for c in EE_ROT6D]])
    else:
        T[:, :3, :3] = Rotation.from_rotvec(np.array(values[:, [idx[c] for c in EE_ROTVEC]])).as_matrix()
    return T


# --- points <-> image tracks -------------------------------------------------------------------------------------

def project_tracks(points: np.ndarray, rig) -> np.ndarray:
    """(..., P, 3) base-frame points -> (..., cameras, P, 2) distorted pixels in each calibrated camera (sorted
    names), through cv2.projectPoints with the camera's intrinsics, distortion and extrinsics."""
    pts = np.asarray(points, dtype=np.float64)
    out = []
    for name in sorted(rig.cameras):
        cam = rig.cameras[name]
        rvec, _ = cv2.Rodrigues(np.asarray(cam.R, np.float64))
        uv, _ = cv2.projectPoints(pts.reshape(-1, 3), rvec, np.asarray(cam.t, np.float64),
                                  np.asarray(cam.K, np.float64), np.asarray(cam.dist, np.float64))
        out.append(uv.reshape(*pts.shape[:-1], 2))
    return np.stack(out, axis=-3)


def triangulate_tracks(tracks: np.ndarray, rig, cameras: Sequence[str] | None = None) -> np.ndarray:
    """(..., cameras, P, 2) pixels -> (..., P, 3) base-frame points: each camera's pixels undistorted to ideal
    normalized coordinates, then cv2.triangulatePoints with the normalized projections [R | t]; with more than
    two cameras the mean over every camera pair."""
    cameras = list(sorted(rig.cameras) if cameras is None else cameras)
    tracks = np.asarray(tracks, dtype=np.float64)
    if tracks.shape[-3] != len(cameras) or len(cameras) < 2:
        raise ValueError(f"tracks of {tracks.shape[-3]} cameras for cameras {cameras} (need >= 2)")
    lead = tracks.shape[:-3]
    n_points = tracks.shape[-2]
    flat = tracks.reshape(-1, len(cameras), n_points, 2)
    normalized = [rig.cameras[c].undistort_normalized(flat[:, i].reshape(-1, 2)) for i, c in enumerate(cameras)]
    projections = [np.hstack([rig.cameras[c].R, rig.cameras[c].t.reshape(3, 1)]).astype(np.float64) for c in cameras]
    estimates = []
    for i, j in combinations(range(len(cameras)), 2):
        X = cv2.triangulatePoints(projections[i], projections[j], normalized[i].T.copy(), normalized[j].T.copy())
        estimates.append((X[:3] / X[3]).T)
    return np.mean(estimates, axis=0).reshape(*lead, n_points, 3)


def normalized_pixels(tracks: np.ndarray, rig) -> np.ndarray:
    """(..., cameras, P, 2) pixels -> the same in [-1, 1] of each camera's image (u / width, v / height)."""
    sizes = np.array([[rig.cameras[c].width, rig.cameras[c].height] for c in sorted(rig.cameras)], np.float64)
    return 2.0 * (np.asarray(tracks, np.float64) + 0.5) / sizes[:, None, :] - 1.0


def keypoint_rows(T: np.ndarray, gripper: np.ndarray) -> np.ndarray:
    """(N, 4, 4) poses + (N,) gripper -> (N, 10) rows [kp_tip_a_xyz, kp_tip_b_xyz, kp_wrist_xyz, gripper]."""
    pts = gripper_points(T).reshape(len(T), -1)
    return np.concatenate([pts, np.asarray(gripper, np.float64).reshape(-1, 1)], axis=1)


def track_rows(T: np.ndarray, gripper: np.ndarray, rig) -> np.ndarray:
    """(N, 4, 4) poses + (N,) gripper -> (N, 6 * cameras + 1) rows in track_columns(rig.cameras) + [gripper] order."""
    uv = project_tracks(gripper_points(T), rig)  # (N, cams, 3, 2)
    return np.concatenate([uv.reshape(len(T), -1), np.asarray(gripper, np.float64).reshape(-1, 1)], axis=1)


def pose_from_keypoint_action(action: np.ndarray, columns: Sequence[str]) -> tuple[np.ndarray, bool]:
    idx = {c: i for i, c in enumerate(columns)}
    pts = np.asarray(action, np.float64)[[idx[c] for c in KEYPOINT_COLUMNS]].reshape(3, 3)
    return pose_from_points(pts), bool(action[idx[GRIPPER]] > 0.5)


def pose_from_track_action(action: np.ndarray, columns: Sequence[str], rig) -> tuple[np.ndarray, bool]:
    """A track action (pixels of the gripper points in each camera + gripper) -> (TCP target, closed): the points
    triangulated with the rig, then the Kabsch fit."""
    return poses_from_track_plan(np.asarray(action, np.float64)[None], columns, rig)[0]


def poses_from_track_plan(actions: np.ndarray, columns: Sequence[str], rig,
                          smooth_window: int = 1) -> list[tuple[np.ndarray, bool]]:
    """A plan of track actions (N, D) -> (TCP target, closed) per action. Every action's gripper points are
    triangulated; with smooth_window > 1 (odd) each point's path over the plan is then smoothed by a local
    straight-line fit over that many actions (scipy's Savitzky-Golay filter, order 1: a centred moving average
    inside the plan, a line fit at its ends, so a motion at constant velocity passes unchanged); then the Kabsch
    fit per action. The smoothing damps the step-to-step jitter that a few pixels of error give the lifted pose,
    its rotation most (bench/diagnose_motiontracks.py)."""
    if rig is None:
        raise DataError("track actions need the calibrated rig to be lifted to 3D", field="rig")
    actions = np.asarray(actions, np.float64)
    idx = {c: i for i, c in enumerate(columns)}
    cameras = list(dict.fromkeys(track_cameras(columns)))
    uv = actions[:, [idx[c] for c in track_columns(cameras)]].reshape(len(actions), len(cameras), 3, 2)
    points = triangulate_tracks(uv, rig, sorted(cameras))  # (N, 3 points, xyz)
    window = min(int(smooth_window) | 1, len(actions) if len(actions) % 2 else len(actions) - 1)  # odd, <= plan
    if window >= 3:
        points = savgol_filter(points, window, polyorder=1, axis=0, mode="interp")
    return [(pose_from_points(p), bool(a[idx[GRIPPER]] > 0.5)) for p, a in zip(points, actions)]
