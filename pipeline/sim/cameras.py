"""The two fixed RGB cameras: placement, true intrinsics, and OpenCV-convention extrinsics."""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

WIDTH, HEIGHT = 640, 480


@dataclass(frozen=True)
class CameraSpec:
    name: str
    position: tuple[float, float, float]
    lookat: tuple[float, float, float]
    fovy_deg: float
    width: int = WIDTH
    height: int = HEIGHT

    def rotation_cv_to_world(self) -> np.ndarray:
        """Columns: the camera's OpenCV x (right), y (down), z (forward) axes in the base frame."""
        forward = np.asarray(self.lookat, float) - np.asarray(self.position, float)
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        return np.stack([right, down, forward], axis=1)

    def mujoco_quat(self) -> np.ndarray:
        """MuJoCo camera frame: x right, y up, looking along -z."""
        r_cv = self.rotation_cv_to_world()
        r_mj = np.stack([r_cv[:, 0], -r_cv[:, 1], -r_cv[:, 2]], axis=1)
        return _mat_to_quat(r_mj)

    def intrinsics(self) -> np.ndarray:
        fy = (self.height / 2.0) / np.tan(np.deg2rad(self.fovy_deg) / 2.0)
        # MuJoCo's image centre lies between pixels; OpenCV puts pixel centres at integers.
        return np.array([[fy, 0.0, self.width / 2.0 - 0.5], [0.0, fy, self.height / 2.0 - 0.5], [0.0, 0.0, 1.0]])

    def T_cam_from_base(self) -> np.ndarray:
        r = self.rotation_cv_to_world()
        out = np.eye(4)
        out[:3, :3] = r.T
        out[:3, 3] = -r.T @ np.asarray(self.position, float)
        return out


def project(points: np.ndarray, K: np.ndarray, T_cam_from_base: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole projection of (..., 3) base-frame points: (..., 2) pixels and (...,) depth."""
    cam = points @ T_cam_from_base[:3, :3].T + T_cam_from_base[:3, 3]
    z = cam[..., 2]
    uv = (cam[..., :2] / z[..., None]) @ K[:2, :2].T + K[:2, 2]
    return uv, z


def _mat_to_quat(r: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, r.reshape(-1))
    return q


# cam0 looks from the front-left, cam1 from the front-right; different fields of view on purpose.
DEFAULT_CAMERAS = (
    CameraSpec("cam0", position=(1.45, -0.6, 0.95), lookat=(0.5, 0.0, 0.1), fovy_deg=50.0),
    CameraSpec("cam1", position=(1.35, 0.7, 1.0), lookat=(0.52, 0.02, 0.1), fovy_deg=54.0),
)
