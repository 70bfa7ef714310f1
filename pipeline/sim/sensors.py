"""Simulated sensors: HaMeR-style 2D keypoints with noise, occlusion and dropouts; calibration views."""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.sim.cameras import CameraSpec, project
from pipeline.sim.scene import SimWorld


@dataclass(frozen=True)
class KeypointNoise:
    pixel_sigma: float = 1.0  # visible joints
    occluded_sigma: float = 6.0
    visible_confidence: tuple[float, float] = (0.8, 0.99)
    occluded_confidence: tuple[float, float] = (0.05, 0.35)
    # A joint hidden only by what it touches (a fingertip on a handle) is still placed well by the
    # hand prior: somewhat noisier, lower but usable confidence.
    contact_distance: float = 0.04
    contact_sigma: float = 2.0
    contact_confidence: tuple[float, float] = (0.55, 0.8)
    dropout_probability: float = 0.02  # whole hand missed in one camera frame
    camera_clock_offset_s: tuple[float, ...] = (0.0, 0.004)  # per camera, constant
    clock_jitter_s: float = 0.0005


def keypoint_occlusion(world: SimWorld, camera: CameraSpec, points: np.ndarray,
                       contact_distance: float = 0.04) -> tuple[np.ndarray, np.ndarray]:
    """(visible, contact_only): nothing but the hand on the ray; or only something within
    `contact_distance` of the joint (what the finger touches)."""
    m, d = world.model, world.data
    origin = np.asarray(camera.position, dtype=float)
    hand_body = m.body("human_hand").id
    visible = np.ones(len(points), dtype=bool)
    contact = np.zeros(len(points), dtype=bool)
    geomid = np.zeros(1, dtype=np.int32)
    for i, p in enumerate(points):
        vec = p - origin
        dist = float(np.linalg.norm(vec))
        hit = mujoco.mj_ray(m, d, origin, vec / dist, None, 1, hand_body, geomid)
        visible[i] = hit < 0 or hit > dist - 0.012
        contact[i] = not visible[i] and hit > dist - contact_distance
    return visible, contact


def detect_keypoints(world: SimWorld, camera: CameraSpec, points: np.ndarray, rng: np.random.Generator,
                     noise: KeypointNoise, error=None) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(21,2) pixels, (21,) confidence, (21,) true visibility; None when the detector misses the hand.

    `error` None: v4's detector, i.i.d. `noise.pixel_sigma` on visible joints. Otherwise human v5's
    (docs/evaluation.md, "Bench v5"): the visible joints' error comes from `error` (a
    `pipeline.sim.human_v5.KeypointErrorV5`: per-joint bias, AR(1), outlier frames), contact-only and occluded
    joints add v4's i.i.d. noise on top; `error` steps on every frame, the missed ones too, so its correlation runs
    in time. The occlusion, confidences and dropouts are v4's either way (and v4 draws the same random numbers)."""
    err = error.step()[0] if error is not None else 0.0
    if rng.random() < noise.dropout_probability:
        return None
    uv, z = project(points, camera.intrinsics(), camera.T_cam_from_base())
    visible, contact = keypoint_occlusion(world, camera, points, noise.contact_distance)
    in_image = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= camera.width - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= camera.height - 1)
    visible_sigma = noise.pixel_sigma if error is None else 0.0
    sigma = np.where(visible, visible_sigma, np.where(contact, noise.contact_sigma, noise.occluded_sigma))
    uv_noisy = uv + err + rng.normal(0.0, 1.0, uv.shape) * sigma[:, None]
    n = len(points)
    conf = np.where(visible, rng.uniform(*noise.visible_confidence, n),
                    np.where(contact, rng.uniform(*noise.contact_confidence, n),
                             rng.uniform(*noise.occluded_confidence, n)))
    conf = np.where(in_image, conf, 0.0)
    uv_noisy[:, 0] = np.clip(uv_noisy[:, 0], 0, camera.width - 1)
    uv_noisy[:, 1] = np.clip(uv_noisy[:, 1], 0, camera.height - 1)
    if not in_image.any():
        return None
    return uv_noisy, conf, visible & in_image


def board_view_poses(camera: CameraSpec, board_center_offset: np.ndarray, count: int,
                     rng: np.random.Generator) -> list[np.ndarray]:
    """Free-hand board poses in front of a camera: 0.45-0.8 m away, tilted up to ~35 degrees."""
    r_cv = camera.rotation_cv_to_world()
    poses = []
    for _ in range(count):
        tilt = Rotation.from_euler("xyz", [rng.uniform(-35, 35), rng.uniform(-35, 35), rng.uniform(-20, 20)],
                                   degrees=True).as_matrix()
        # Board z (into the board) along the camera's forward axis, x right, y down: faces the camera.
        rot = r_cv @ tilt
        dist = rng.uniform(0.45, 0.8)
        lateral = np.array([rng.uniform(-0.08, 0.08), rng.uniform(-0.06, 0.06), dist])
        center = np.asarray(camera.position) + r_cv @ lateral
        pose = np.eye(4)
        pose[:3, :3] = rot
        pose[:3, 3] = center - rot @ board_center_offset
        poses.append(pose)
    return poses


def anchor_pose() -> np.ndarray:
    """The surveyed board pose on the table for the extrinsics capture (face up, seen by both cameras)."""
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_euler("xyz", [180, 0, 90], degrees=True).as_matrix()
    pose[:3, 3] = [0.42, -0.1, 0.0062]
    return pose


def shared_board_poses(cameras: tuple[CameraSpec, ...], board_center_offset: np.ndarray, count: int,
                       rng: np.random.Generator) -> list[np.ndarray]:
    """Board poses over the workspace that every camera sees at once (for the joint refinement)."""
    eye = np.mean([c.position for c in cameras], axis=0)
    poses = []
    for _ in range(count):
        center = np.array([rng.uniform(0.42, 0.62), rng.uniform(-0.1, 0.1), rng.uniform(0.08, 0.25)])
        forward = center - eye
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        tilt = Rotation.from_euler("xyz", [rng.uniform(-25, 25), rng.uniform(-25, 25), rng.uniform(-20, 20)],
                                   degrees=True).as_matrix()
        rot = np.stack([right, down, forward], axis=1) @ tilt
        pose = np.eye(4)
        pose[:3, :3] = rot
        pose[:3, 3] = center - rot @ board_center_offset
        poses.append(pose)
    return poses
