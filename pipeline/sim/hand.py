"""The simulated human hand: a 21-keypoint skeleton in HaMeR/OpenPose order, driven as a mocap body.

Hand-local frame L (origin at the wrist, keypoint 0):
  z_L  from the wrist toward the middle-finger MCP (9): along the palm, toward the fingers;
  y_L  from the pinky MCP (17) toward the index MCP (5): across the palm;
  x_L  = y_L x z_L: the palm normal, the side the palm faces.
The fingers hold a pinch posture: the index tip (8) and thumb tip (4) straddle the grasp point G
along y_L, separated by the aperture (thumb-index distance). The other three fingers are tucked.

Mapping to the Panda TCP frame E (z_E approach, y_E finger opening axis):
  z_E = x_L (approach where the palm faces), y_E = y_L, x_E = -z_L,
i.e. R_E = R_L @ HAND_TO_EE_ROTATION, and the TCP sits at G = mean(thumb tip, index tip).
This is the fixed offset the retargeting stage uses by default.
"""

from __future__ import annotations

import numpy as np

NUM_JOINTS = 21
HAND_TO_EE_ROTATION = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
GRASP_POINT_LOCAL = np.array([0.05, 0.0, 0.12])  # G in L
# The v4 hand never opens past 0.085 m; v5's wide grasps span up to 0.17 m (0.2 m once divided by a 0.85 scale).
MIN_APERTURE, MAX_APERTURE = 0.012, 0.22

_MCP_Y = {"index": 0.036, "middle": 0.0, "ring": -0.02, "pinky": -0.038}


def keypoints_local(aperture: float | np.ndarray) -> np.ndarray:
    """(..., 21, 3) keypoints in L for thumb-index aperture(s) in metres."""
    a = np.clip(np.asarray(aperture, dtype=float), MIN_APERTURE, MAX_APERTURE)
    g = GRASP_POINT_LOCAL

    def pt(x, y, z):
        return np.stack([np.broadcast_to(np.asarray(c, dtype=float), a.shape) for c in (x, y, z)], axis=-1)

    half = a / 2
    points = [pt(0.0, 0.0, 0.0)]  # 0 wrist
    # Thumb 1-4: CMC, MCP, IP, tip (tip at G - half*y).
    thumb_tip = (g[0], -half, g[2])
    points += [pt(0.012, -0.02, 0.025), pt(0.028, -0.03, 0.05), pt(0.04, -0.02 - 0.5 * half, 0.085), pt(*thumb_tip)]
    # Index 5-8: MCP, PIP, DIP, tip (tip at G + half*y).
    y0 = _MCP_Y["index"]
    points += [pt(0.0, y0, 0.09), pt(0.02, 0.5 * (y0 + half), 0.115), pt(0.038, 0.5 * (y0 + half) * 0.6 + 0.4 * half, 0.128),
               pt(g[0], half, g[2])]
    # Middle, ring, pinky: tucked into the palm.
    for name in ("middle", "ring", "pinky"):
        y = _MCP_Y[name]
        points += [pt(0.0, y, 0.09), pt(0.025, y, 0.11), pt(0.045, y, 0.1), pt(0.05, y, 0.08)]
    return np.stack(points, axis=-2)


def keypoints_world(hand_pose: np.ndarray, aperture: float | np.ndarray) -> np.ndarray:
    """(..., 21, 3) keypoints in the base frame for (..., 4, 4) wrist poses."""
    local = keypoints_local(aperture)
    rot = hand_pose[..., :3, :3]
    trans = hand_pose[..., :3, 3]
    return np.einsum("...ij,...kj->...ki", rot, local) + trans[..., None, :]


def keypoints_world_scaled(hand_pose: np.ndarray, aperture: float, scale: float) -> np.ndarray:
    """(21, 3) keypoints of a hand whose bone lengths are `scale` times the nominal ones (human v5), for the
    nominal wrist pose `hand_pose` (the mocap body's): the grasp point (mean of thumb and index tips) stays where
    the nominal hand has it, on the TCP, and the thumb-index distance stays `aperture`."""
    rot = hand_pose[:3, :3]
    grasp = hand_pose[:3, 3] + rot @ GRASP_POINT_LOCAL
    wrist = grasp - rot @ (scale * GRASP_POINT_LOCAL)
    local = scale * keypoints_local(aperture / scale)
    return local @ rot.T + wrist


def hand_pose_from_ee(ee_pose: np.ndarray) -> np.ndarray:
    """Wrist pose whose grasp point and mapped frame equal the given TCP pose(s)."""
    rot_l = ee_pose[..., :3, :3] @ HAND_TO_EE_ROTATION.T
    out = np.array(ee_pose, dtype=float, copy=True)
    out[..., :3, :3] = rot_l
    out[..., :3, 3] = ee_pose[..., :3, 3] - np.einsum("...ij,j->...i", rot_l, GRASP_POINT_LOCAL)
    return out


def ee_pose_from_hand(hand_pose: np.ndarray) -> np.ndarray:
    out = np.array(hand_pose, dtype=float, copy=True)
    out[..., :3, :3] = hand_pose[..., :3, :3] @ HAND_TO_EE_ROTATION
    out[..., :3, 3] = hand_pose[..., :3, 3] + np.einsum("...ij,j->...i", hand_pose[..., :3, :3], GRASP_POINT_LOCAL)
    return out


# Capsules (joint a, joint b, radius) drawn and collided for the hand body.
BONES = [(0, 1), (1, 2), (2, 3), (3, 4), (0, 5), (5, 6), (6, 7), (7, 8), (0, 9), (9, 10), (10, 11), (11, 12),
         (0, 13), (13, 14), (14, 15), (15, 16), (0, 17), (17, 18), (18, 19), (19, 20), (5, 9), (9, 13), (13, 17)]
