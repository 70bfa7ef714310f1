"""Camera models and the camera-rig JSON (docs/data-format.md, "Camera rig JSON")."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pipeline.errors import DataError
from pipeline.io import atomic
from pipeline.io.layout import FORMAT_VERSION, read_rig
from pipeline.io.names import check_name


@dataclass(frozen=True)
class CameraModel:
    """Pinhole + OpenCV 5-parameter distortion; pose as x_cam = R x_base + t."""

    name: str
    width: int
    height: int
    K: np.ndarray  # (3, 3)
    dist: np.ndarray  # (5,) k1 k2 p1 p2 k3
    T_cam_from_base: np.ndarray  # (4, 4)
    rms_px: float | None = None
    num_boards: int | None = None

    @property
    def R(self) -> np.ndarray:
        return self.T_cam_from_base[:3, :3]

    @property
    def t(self) -> np.ndarray:
        return self.T_cam_from_base[:3, 3]

    @property
    def center_base(self) -> np.ndarray:
        """Camera centre in the base frame."""
        return -self.R.T @ self.t

    def project(self, points_base: np.ndarray) -> np.ndarray:
        """(..., 3) base-frame points -> (..., 2) distorted pixels."""
        pts = np.asarray(points_base, dtype=np.float64)
        flat = pts.reshape(-1, 3)
        rvec, _ = cv2.Rodrigues(self.R)
        uv, _ = cv2.projectPoints(flat, rvec, self.t.astype(np.float64), self.K, self.dist)
        return uv.reshape(*pts.shape[:-1], 2)

    def depth(self, points_base: np.ndarray) -> np.ndarray:
        pts = np.asarray(points_base, dtype=np.float64)
        return pts @ self.R[2] + self.t[2]

    def undistort_normalized(self, uv: np.ndarray) -> np.ndarray:
        """(..., 2) distorted pixels -> (..., 2) ideal normalized image coordinates (z = 1)."""
        uv = np.asarray(uv, dtype=np.float64)
        flat = uv.reshape(-1, 1, 2)
        if flat.shape[0] == 0:
            return uv.copy()
        xy = cv2.undistortPoints(flat, self.K, self.dist,
                                 criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10))
        return xy.reshape(uv.shape)

    def to_json(self) -> dict[str, Any]:
        return {
            "width": int(self.width), "height": int(self.height),
            "K": np.asarray(self.K, dtype=float).tolist(),
            "dist": np.asarray(self.dist, dtype=float).ravel().tolist(),
            "T_cam_from_base": np.asarray(self.T_cam_from_base, dtype=float).tolist(),
            "rms_px": None if self.rms_px is None else float(self.rms_px),
            "num_boards": None if self.num_boards is None else int(self.num_boards),
        }


@dataclass(frozen=True)
class Rig:
    session: str
    cameras: dict[str, CameraModel] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {"format_version": FORMAT_VERSION, "session": self.session,
                "cameras": {name: cam.to_json() for name, cam in self.cameras.items()}}


def _matrix(value: Any, shape: tuple[int, ...], path: Path, field_name: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise DataError(f"not a numeric array: {exc}", path=path, field=field_name) from exc
    if arr.shape != shape or not np.isfinite(arr).all():
        raise DataError(f"expected a finite array of shape {shape}, got {arr.shape}", path=path, field=field_name)
    return arr


def rig_from_json(obj: dict[str, Any], path: str | Path = "<rig>") -> Rig:
    path = Path(path)
    session = check_name(obj.get("session"), field="session", path=path)
    cams = {}
    for name, cam in obj["cameras"].items():
        check_name(name, field="cameras", path=path)
        dist = np.asarray(cam["dist"], dtype=np.float64).ravel()
        if dist.size not in (4, 5, 8):
            raise DataError(f"dist has {dist.size} coefficients", path=path, field=f"cameras.{name}.dist")
        dist = np.pad(dist, (0, max(0, 5 - dist.size)))
        cams[name] = CameraModel(
            name=name, width=int(cam["width"]), height=int(cam["height"]),
            K=_matrix(cam["K"], (3, 3), path, f"cameras.{name}.K"), dist=dist,
            T_cam_from_base=_matrix(cam["T_cam_from_base"], (4, 4), path, f"cameras.{name}.T_cam_from_base"),
            rms_px=cam.get("rms_px"), num_boards=cam.get("num_boards"))
    return Rig(session=session, cameras=cams)


def load_rig(path: str | Path) -> Rig:
    """Read and check a rig JSON file (calibration output or simulator truth)."""
    return rig_from_json(read_rig(path), path)


def write_rig(path: str | Path, rig: Rig) -> Path:
    """Atomic write of the rig JSON."""
    atomic.write_json(path, rig.to_json())
    return Path(path)


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.ravel(t)
    return T


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Geodesic angle between rotations (batched over leading axes), degrees."""
    rel = np.einsum("...ji,...jk->...ik", R_a, R_b)
    cos = (np.trace(rel, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
