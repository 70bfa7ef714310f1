"""Synthetic cameras, checkerboard images and hand tracks with known truth (tests and benchmarks).

Board images are ray-cast per pixel (through the camera's distortion), supersampled, blurred and
noised, so detections carry the same kind of error as a real or MuJoCo-rendered capture.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from pipeline.geometry.rig import CameraModel, make_T
from pipeline.io import atomic
from pipeline.io.layout import write_meta
from pipeline.io.session import BoardSpec


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """T_cam_from_base for an OpenCV camera at `eye` looking at `target` (y down in the image)."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera axes in base coordinates
    return make_T(R, -R @ eye)


def default_camera(name: str, eye, target, *, width: int = 320, height: int = 240, fx: float = 300.0,
                   dist=(0.0, 0.0, 0.0, 0.0, 0.0)) -> CameraModel:
    K = np.array([[fx, 0.0, (width - 1) / 2 + 1.3], [0.0, fx * 1.002, (height - 1) / 2 - 0.8], [0.0, 0.0, 1.0]])
    return CameraModel(name=name, width=width, height=height, K=K, dist=np.asarray(dist, float),
                       T_cam_from_base=look_at(np.asarray(eye), np.asarray(target)))


def two_camera_rig(dist=(-0.05, 0.02, 0.0, 0.0, 0.0)) -> dict[str, CameraModel]:
    """Two 320x240 cameras looking at the workspace in front of the Panda (base frame)."""
    target = np.array([0.5, 0.0, 0.15])
    return {
        "cam0": default_camera("cam0", [0.5, -0.75, 0.65], target, dist=dist),
        "cam1": default_camera("cam1", [1.15, 0.35, 0.6], target, dist=dist),
    }


def render_board(camera: CameraModel, T_cam_from_board: np.ndarray, board: BoardSpec, *,
                 rng: np.random.Generator, supersample: int = 3, blur_sigma: float = 0.6,
                 noise_std: float = 2.0, background: int = 110) -> np.ndarray:
    """Grey uint8 image of the board seen by `camera` (distortion included)."""
    w, h, ss = camera.width, camera.height, supersample
    xs = (np.arange(w * ss) + 0.5) / ss - 0.5
    ys = (np.arange(h * ss) + 0.5) / ss - 0.5
    uu, vv = np.meshgrid(xs, ys)
    rays = camera.undistort_normalized(np.stack([uu, vv], axis=-1))
    d = np.concatenate([rays, np.ones((*rays.shape[:2], 1))], axis=-1)
    R, t = T_cam_from_board[:3, :3], T_cam_from_board[:3, 3]
    n = R[:, 2]
    denom = d @ n
    lam = np.divide(n @ t, denom, out=np.full_like(denom, -1.0), where=np.abs(denom) > 1e-12)
    p = (lam[..., None] * d - t) @ R  # board coordinates
    s = board.square_m
    a = np.floor(p[..., 0] / s) + 1
    b = np.floor(p[..., 1] / s) + 1
    on_squares = (a >= 0) & (a <= board.cols) & (b >= 0) & (b <= board.rows) & (lam > 0)
    margin = s * 0.7
    on_paper = ((p[..., 0] > -s - margin) & (p[..., 0] < board.cols * s + margin) & (p[..., 1] > -s - margin)
                & (p[..., 1] < board.rows * s + margin) & (lam > 0))
    same_as_origin = ((a + b) % 2) == 0
    black = same_as_origin if board.origin_black else ~same_as_origin
    img = np.full(lam.shape, float(background))
    img[on_paper] = 235.0
    img[on_squares & black] = 25.0
    img = img.reshape(h, ss, w, ss).mean(axis=(1, 3))
    if blur_sigma > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_sigma)
    img = img + rng.normal(0.0, noise_std, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def random_board_pose(camera: CameraModel, board: BoardSpec, rng: np.random.Generator, *,
                      distance=(0.35, 0.6), max_tilt_deg: float = 40.0, margin_px: float = 12.0,
                      tries: int = 200) -> np.ndarray:
    """A T_cam_from_board whose corners (and the outer square row) are all inside the image."""
    K = camera.K
    for _ in range(tries):
        tilt = np.radians(rng.uniform(-max_tilt_deg, max_tilt_deg, 2))
        spin = rng.uniform(-np.pi, np.pi) if rng.random() < 0.3 else rng.uniform(-0.5, 0.5)
        R = (cv2.Rodrigues(np.array([tilt[0], 0, 0]))[0] @ cv2.Rodrigues(np.array([0, tilt[1], 0]))[0]
             @ cv2.Rodrigues(np.array([0, 0, spin]))[0])
        z = rng.uniform(*distance)
        ray = np.array([rng.uniform(-0.25, 0.25), rng.uniform(-0.2, 0.2), 1.0])
        center_cam = ray * z
        t = center_cam - R @ board.center()
        T = make_T(R, t)
        s = board.square_m
        outline = np.array([[-s, -s, 0], [board.cols * s, -s, 0], [-s, board.rows * s, 0],
                            [board.cols * s, board.rows * s, 0]])
        cam = CameraModel("tmp", camera.width, camera.height, K, camera.dist, T)
        uv = cam.project(outline)
        if (uv[:, 0].min() > margin_px and uv[:, 0].max() < camera.width - 1 - margin_px
                and uv[:, 1].min() > margin_px and uv[:, 1].max() < camera.height - 1 - margin_px):
            return T
    raise RuntimeError("no board pose fits in the image")


# --- Hand tracks -------------------------------------------------------------------------------

# Canonical right hand drawn with a = wrist->middle MCP, b = towards the index/thumb side,
# c = palm normal; stored below in the simulator's hand frame L (pipeline/sim/hand.py:
# z_L = a, y_L = b, x_L = y_L x z_L = -c).
_HAND_ABC = np.array([
    [0.000, 0.000, 0.0],  # 0 wrist
    [0.025, 0.025, -0.01], [0.045, 0.040, -0.015], [0.065, 0.050, -0.02], [0.085, 0.055, -0.025],  # thumb
    [0.090, 0.025, 0.0], [0.125, 0.027, 0.0], [0.147, 0.028, 0.0], [0.165, 0.029, 0.0],  # index
    [0.095, 0.000, 0.0], [0.135, 0.000, 0.0], [0.160, 0.000, 0.0], [0.180, 0.000, 0.0],  # middle
    [0.090, -0.020, 0.0], [0.125, -0.022, 0.0], [0.147, -0.023, 0.0], [0.163, -0.024, 0.0],  # ring
    [0.080, -0.038, 0.0], [0.105, -0.042, 0.0], [0.122, -0.044, 0.0], [0.137, -0.045, 0.0],  # pinky
])
_CANONICAL_HAND = np.stack([-_HAND_ABC[:, 2], _HAND_ABC[:, 1], _HAND_ABC[:, 0]], axis=1)
_CANONICAL_HAND[17, 1] = -0.038  # pinky MCP
_CANONICAL_HAND[[5, 17], 2] = _CANONICAL_HAND[9, 2]  # MCP line across the palm, orthogonal to z_L


def hand_keypoints(R_base_from_hand: np.ndarray, wrist_base: np.ndarray, aperture: np.ndarray) -> np.ndarray:
    """(F, 21, 3) keypoints for wrist poses in frame L. `aperture` in [0, 1] pinches thumb onto index at 0."""
    F = len(wrist_base)
    local = np.broadcast_to(_CANONICAL_HAND, (F, 21, 3)).copy()
    pinch = (local[:, 8] + local[:, 4]) / 2 + np.array([0.01, 0.0, 0.0])
    for joint, weight in ((4, 1.0), (3, 0.6), (8, 1.0), (7, 0.6)):
        local[:, joint] = pinch + (local[:, joint] - pinch) * (weight * aperture[:, None] + (1 - weight))
    return np.einsum("fij,fkj->fki", R_base_from_hand, local) + wrist_base[:, None, :]


def hand_track(num_frames: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A smooth reach-grasp-move track: (R_base_from_hand (F,3,3), wrist (F,3), aperture (F,))."""
    s = np.linspace(0, 1, num_frames)
    start = np.array([0.35, -0.15, 0.25]) + rng.uniform(-0.03, 0.03, 3)
    goal = np.array([0.6, 0.15, 0.12]) + rng.uniform(-0.03, 0.03, 3)
    ease = 3 * s ** 2 - 2 * s ** 3
    wrist = start + (goal - start) * ease[:, None] + np.array([0, 0, 0.06]) * np.sin(np.pi * s)[:, None]
    # Fingers point forward-down, palm facing down-ish; yaw and roll drift over the demo.
    base = Rotation.from_euler("xyz", [np.pi, 0.5, 0.0])
    drift = Rotation.from_euler("zx", np.stack([0.6 * ease - 0.3, 0.3 * np.sin(2 * np.pi * s)], axis=1))
    R = (drift * base).as_matrix()
    aperture = np.where((s > 0.35) & (s < 0.8), 0.05, 1.0)
    aperture = np.convolve(np.pad(aperture, 2, mode="edge"), np.ones(5) / 5, mode="valid")
    return R, wrist, aperture


def _base_board_pose(cameras: dict[str, CameraModel], board: BoardSpec, rng: np.random.Generator,
                     tries: int = 500) -> np.ndarray:
    """A T_base_from_board seen whole by every camera (for simultaneous captures)."""
    centers = np.array([c.center_base for c in cameras.values()])
    for _ in range(tries):
        pos = np.array([0.5, 0.0, 0.15]) + rng.uniform([-0.12, -0.12, -0.08], [0.12, 0.12, 0.12])
        # Board normal (its -z, facing the viewer) points towards the mean camera centre, then tilt.
        facing = centers.mean(axis=0) - pos
        facing /= np.linalg.norm(facing)
        z = -facing
        x = np.cross([0.0, 0.0, 1.0], z)
        x /= np.linalg.norm(x)
        R0 = np.stack([x, np.cross(z, x), z], axis=1)
        R = Rotation.from_rotvec(rng.uniform(-0.45, 0.45, 3)).as_matrix() @ R0
        T = make_T(R, pos - R @ board.center())
        if all(_board_fits(c, c.T_cam_from_base @ T, board) for c in cameras.values()):
            return T
    raise RuntimeError("no board pose visible in all cameras")


def _board_fits(camera: CameraModel, T_cam_from_board: np.ndarray, board: BoardSpec, margin_px: float = 8) -> bool:
    s = board.square_m
    outline = np.array([[-s, -s, 0], [board.cols * s, -s, 0], [-s, board.rows * s, 0],
                        [board.cols * s, board.rows * s, 0]])
    cam_pts = outline @ T_cam_from_board[:3, :3].T + T_cam_from_board[:3, 3]
    if (cam_pts[:, 2] < 0.1).any():
        return False
    # Facing the camera and not too oblique.
    normal = T_cam_from_board[:3, 2]
    view = cam_pts.mean(axis=0) / np.linalg.norm(cam_pts.mean(axis=0))
    if normal @ view < 0.45:
        return False
    uv = CameraModel("tmp", camera.width, camera.height, camera.K, camera.dist, T_cam_from_board).project(outline)
    return bool(uv[:, 0].min() > margin_px and uv[:, 0].max() < camera.width - 1 - margin_px
                and uv[:, 1].min() > margin_px and uv[:, 1].max() < camera.height - 1 - margin_px)


def write_calibration_session(raw_root, session: str, cameras: dict[str, CameraModel], board: BoardSpec, *,
                              num_views: int, seed: int, noise_std: float = 2.0,
                              T_base_from_anchor: np.ndarray | None = None) -> np.ndarray:
    """Write data/raw/calibration/<session>/ with simultaneous views; returns T_base_from_board (anchor)."""
    rng = np.random.default_rng(seed)
    folder = Path(raw_root) / "calibration" / session
    if T_base_from_anchor is None:
        T_base_from_anchor = make_T(np.diag([1.0, -1.0, -1.0]), [0.4, 0.05, 0.001])  # flat, printed side up
    poses = [_base_board_pose(cameras, board, rng) for _ in range(num_views)]
    for name, cam in cameras.items():
        for k, T in enumerate(poses):
            img = render_board(cam, cam.T_cam_from_base @ T, board, rng=rng, noise_std=noise_std)
            atomic.write_bytes(folder / name / f"board_{k:04d}.png", cv2.imencode(".png", img)[1].tobytes())
        img = render_board(cam, cam.T_cam_from_base @ T_base_from_anchor, board, rng=rng, noise_std=noise_std)
        atomic.write_bytes(folder / name / "anchor.png", cv2.imencode(".png", img)[1].tobytes())
    atomic.write_json(folder / "session.json", {
        "format_version": 1, "session": session,
        "cameras": {n: {"width": c.width, "height": c.height} for n, c in cameras.items()},
        "board": {"type": "checkerboard", "inner_corners": [board.cols, board.rows],
                  "square_size_m": board.square_m, "origin_square": "black" if board.origin_black else "white"},
        "anchor": {"image": "anchor.png", "T_base_from_board": T_base_from_anchor.tolist()},
    })
    return T_base_from_anchor


def workspace_rig(width: int = 640, height: int = 480) -> dict[str, CameraModel]:
    """Two cameras in front of the robot at about 1.2 m, like the simulator's (no distortion)."""
    f0 = (height / 2) / np.tan(np.radians(25.0))
    f1 = (height / 2) / np.tan(np.radians(27.0))
    return {
        "cam0": default_camera("cam0", [1.45, -0.6, 0.95], [0.5, 0.0, 0.1], width=width, height=height, fx=f0),
        "cam1": default_camera("cam1", [1.35, 0.7, 1.0], [0.52, 0.02, 0.1], width=width, height=height, fx=f1),
    }


def observe_keypoints(cameras: dict[str, CameraModel], keypoints3d: np.ndarray, *, noise_px: float,
                      rng: np.random.Generator, fps: float = 10.0, clock_offsets: dict[str, float] | None = None
                      ) -> dict[str, list[dict]]:
    """Per camera, JSONL-form records of noisy projections of (F, 21, 3) keypoints."""
    out = {}
    F = len(keypoints3d)
    for name, cam in cameras.items():
        uv = cam.project(keypoints3d) + rng.normal(0.0, noise_px, (F, 21, 2))
        uv[..., 0] = np.clip(uv[..., 0], -0.5, cam.width - 0.5)
        uv[..., 1] = np.clip(uv[..., 1], -0.5, cam.height - 0.5)
        conf = rng.uniform(0.7, 1.0, (F, 21))
        offset = (clock_offsets or {}).get(name, 0.0)
        out[name] = [{"frame": f, "timestamp": f / fps + offset + 0.0003 * rng.standard_normal(),
                      "hands": [{"is_right": True,
                                 "keypoints": np.concatenate([uv[f], conf[f][:, None]], axis=1).tolist()}]}
                     for f in range(F)]
    return out


def write_keypoint_records(path, records: list[dict], form: str = "jsonl") -> None:
    """Write one camera's records as keypoints.jsonl or the long keypoints.parquet form."""
    path = Path(path)
    if form == "jsonl":
        atomic.write_bytes(path / "keypoints.jsonl", "".join(json.dumps(r) + "\n" for r in records).encode())
        return
    rows = []
    for r in records:
        for h, hand in enumerate(r["hands"]):
            for j, (u, v, c) in enumerate(hand["keypoints"]):
                rows.append((r["frame"], r["timestamp"], h, hand["is_right"], j, u, v, c))
    table = pd.DataFrame(rows, columns=["frame", "timestamp", "hand", "is_right", "joint", "u", "v", "confidence"])
    table = table.astype({"frame": "int32", "hand": "int8", "joint": "int8", "u": "float32", "v": "float32",
                          "confidence": "float32"})
    atomic.write_parquet(path / "keypoints.parquet", table)


def write_human_demo(raw_root, demo_id: str, records: dict[str, list[dict]], *, task: str = "push_plate",
                     calibration: str = "calib_000", fps: float = 10.0, form: str = "jsonl") -> None:
    num_frames = max(r["frame"] for recs in records.values() for r in recs) + 1 if records else 0
    write_meta(raw_root, {"demo_id": demo_id, "embodiment": "human", "task": task, "calibration": calibration,
                          "cameras": list(records), "fps": fps, "num_frames": int(num_frames), "hand": "right"})
    for cam, recs in records.items():
        write_keypoint_records(Path(raw_root) / "human" / demo_id / cam, recs, form)
