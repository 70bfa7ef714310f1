"""The closed-loop observer: policy observations, built the same way for the training demos and in rollouts.

State (lowdim methods): q_t = [TCP position, TCP axis-angle, gripper (binary)] plus the object
points `obj_<name>_<x|y|z>` from `pipeline.perception` on the camera images: colour segmentation
per camera (`make_segmenter(task)`), then the mask centroids triangulated with the *calibrated* rig
(`object_state`). An object that cannot be triangulated in a frame keeps its last estimate
(`Perceiver` is stateful per episode); frames before the first estimate take the first one
(training tables; in a rollout the very first frame falls back to 0, then holds). Image state
(motiontracks): `perception.masked_image` of every camera (objects in fixed colours, end-effector
skeleton on top; drawn at the stored size and resized, as the training fan-in does), stacked along
channels; Motion Tracks policies (state columns with `image_chunks.PROPRIO_TRACKS`) get one more plane with the
gripper points in 2D (`PolicyObserver`). `PolicyObserver` renders an episode's frames (`make_renderer`) and builds
its observation from them.
Ground-truth object poses never feed the policy.

Measured finger width (bench v5; off by default, so every cached v4 policy sees what it was trained on): the
unified trajectory already carries `gripper_width` (robot demos: the logged finger width; human demos: the retargeted
aperture), and a low-dim policy whose state columns include it (`measured_width_state_columns`) is shown the
simulator's measured width in rollouts (`PolicyObserver` fills the column from `SimWorld.gripper_width()`). The
binary `gripper` command stays in q_t beside it. `robot_q(..., gripper_width=w)` is q_t with the width appended.
"""

from __future__ import annotations

import dataclasses
from typing import Mapping, Optional

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from pipeline.geometry.retarget import rot6d_from_matrix
from pipeline.geometry.rig import Rig
from pipeline.learning.data import keypoint_state
from pipeline.perception import (IMAGE_SIZE, ColorSegmenterConfig, make_segmenter, masked_image, object_state,
                                 segment)
from pipeline.learning.image_chunks import PROPRIO_TRACKS, track_proprio, with_proprio_plane
from pipeline.perception.observations import resize_for_policy
from pipeline.runtime.config import RolloutConfig
from pipeline.schema import EE_ROT6D, EE_ROTVEC, GRIPPER, GRIPPER_WIDTH, Q_COLUMNS
from pipeline.sim.render import CameraRenderer
from pipeline.sim.scene import SimWorld

MEASURED_WIDTH_COLUMN = GRIPPER_WIDTH  # the state column of the measured finger width (metres)


class Perceiver:
    """Per-episode perception: frames of every camera -> object points (hold-last) and masked images.

    segmenter: share one across perceivers of the same task (batched rollouts); its colour lookup
    table is built once. Default: a new `make_segmenter(task)`.
    """

    def __init__(self, task: str, rig: Rig, objects: tuple[str, ...], image_size: int = 48, *,
                 segmenter=None, stored_image_size: int | None = None) -> None:
        self.segmenter = segmenter if segmenter is not None else make_segmenter(task)
        if tuple(self.segmenter.objects) != tuple(objects):
            raise ValueError(f"segmenter objects {self.segmenter.objects} != task objects {objects}")
        self.rig, self.objects, self.image_size = rig, tuple(objects), int(image_size)
        # Masked images are drawn at the size the per-demo perception stage stores, then resized, as in training.
        self.stored_image_size = int(IMAGE_SIZE if stored_image_size is None else stored_image_size)
        self.cameras = tuple(sorted(rig.cameras))
        self.last: dict[str, np.ndarray] = {}

    def reset(self) -> None:
        self.last = {}

    def step(self, frames: Mapping[str, np.ndarray], ee_pos=None, ee_quat_wxyz=None, gripper_width: float = 0.0,
             want_image: bool = False) -> tuple[dict[str, np.ndarray], Optional[np.ndarray]]:
        segs = segment({c: frames[c] for c in self.cameras}, self.segmenter)
        state = object_state(segs, self.rig)
        row = state.row()  # obj_<name>_{x,y,z} for every object and object part (perception.state_columns)
        out = {}
        for name in dict.fromkeys(c[len("obj_"):-2] for c in row):
            xyz = np.array([row[f"obj_{name}_{a}"] for a in "xyz"], float)
            if np.isfinite(xyz).all():  # hold the last estimate through frames where it was not measured
                self.last[name] = xyz
            out[name] = self.last.get(name, np.full(3, np.nan))
        image = None
        if want_image:
            pose = (np.asarray(ee_pos, float), np.asarray(ee_quat_wxyz, float)) if ee_pos is not None else None
            size = self.stored_image_size
            planes = [resize_for_policy(masked_image(segs[c], pose, gripper_width, self.rig, c, size), self.image_size)
                      for c in self.cameras]
            image = np.concatenate([p.transpose(2, 0, 1) for p in planes], axis=0)  # (3*cams, S, S) uint8
        return out, image


def rig_at_resolution(rig: Rig, width: int, height: int) -> Rig:
    """The rig with every camera's intrinsics rescaled to a (width, height) image of the same view.

    Pixel centres sit at integers (OpenCV): u' = (u + 0.5) * s - 0.5. Distortion is in normalized
    coordinates and does not change. Same rig back when the size already matches.
    """
    cams = {}
    for name, cam in rig.cameras.items():
        if (cam.width, cam.height) == (int(width), int(height)):
            cams[name] = cam
            continue
        sx, sy = width / cam.width, height / cam.height
        K = np.array(cam.K, dtype=float).copy()
        K[0, 0], K[0, 1], K[0, 2] = K[0, 0] * sx, K[0, 1] * sx, (K[0, 2] + 0.5) * sx - 0.5
        K[1, 1], K[1, 2] = K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5
        cams[name] = dataclasses.replace(cam, width=int(width), height=int(height), K=K)
    return dataclasses.replace(rig, cameras=cams)


def robot_q(tcp_pose: np.ndarray, gripper_closed: bool, gripper_width: Optional[float] = None) -> np.ndarray:
    """q_t from the robot's TCP pose and its binary gripper command (schema.Q_COLUMNS order); with
    `gripper_width` (the measured finger width, metres) that value is appended (Q_COLUMNS + [gripper_width])."""
    rotvec = Rotation.from_matrix(tcp_pose[:3, :3]).as_rotvec()
    q = np.concatenate([tcp_pose[:3, 3], rotvec, [1.0 if gripper_closed else 0.0]])
    return q if gripper_width is None else np.concatenate([q, [float(gripper_width)]])


def measured_width_state_columns(state_columns, measured_width: bool = True) -> list[str]:
    """Low-dim state columns with the measured finger width right after the binary gripper column (added once;
    measured_width False: the columns without it, the v4 state)."""
    cols = [c for c in state_columns if c != MEASURED_WIDTH_COLUMN]
    if not measured_width:
        return cols
    at = cols.index(GRIPPER) + 1 if GRIPPER in cols else len(cols)
    return [*cols[:at], MEASURED_WIDTH_COLUMN, *cols[at:]]


def quat_wxyz(R: np.ndarray) -> np.ndarray:
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return np.array([w, x, y, z])


def q_to_pose(q: np.ndarray) -> tuple[np.ndarray, bool]:
    """Inverse of robot_q: (4x4 TCP target, gripper closed)."""
    T = np.eye(4)
    T[:3, 3] = q[:3]
    T[:3, :3] = Rotation.from_rotvec(q[3:6]).as_matrix()
    return T, bool(q[6] > 0.5)


def keypoint_state_writable(frame):
    """learning.data.keypoint_state on a copy whose rotation columns are float32.

    Under pandas copy-on-write, `frame[cols].to_numpy(np.float64)` can be a read-only view that
    scipy's Rotation.from_rotvec rejects; a float32 column forces to_numpy to copy. Used for the
    pointpolicy state both when building training chunks and in rollouts, so both see the same values.
    """
    frame = frame.copy()
    for col in EE_ROTVEC:
        frame[col] = frame[col].astype(np.float32)
    return keypoint_state(frame)


def make_renderer(world: SimWorld, cfg: RolloutConfig) -> CameraRenderer:
    cam = world.cameras[0]
    w, h = int(round(cam.width * cfg.render_scale)), int(round(cam.height * cfg.render_scale))
    return CameraRenderer(world, w, h, samples=cfg.render_samples)


def make_segmenter_for(task_name: str, cfg: RolloutConfig):
    return make_segmenter(task_name) if cfg.restore_chroma else \
        make_segmenter(task_name, config=ColorSegmenterConfig(chroma_radius=0))


class PolicyObserver:
    """Builds the policy's observation from rendered frames (lowdim, keypoints or image state).

    The renderer may be shared with other worlds (it renders `world.data`); the rig is rescaled
    to the renderer's image size. segmenter: shared across observers of one task (optional).
    """

    def __init__(self, policy, world: SimWorld, renderer: CameraRenderer, rig, cfg: RolloutConfig,
                 state_kind: str, *, segmenter=None) -> None:
        self.policy, self.world, self.renderer, self.cfg = policy, world, renderer, cfg
        self.state_kind = state_kind
        # The calibrated rig at its own resolution: track actions and 2D-point proprioception are in its pixels.
        self.rig = rig
        self.track_proprio = state_kind == "image" and PROPRIO_TRACKS in getattr(policy, "state_columns", [])
        rig = rig_at_resolution(rig, renderer.width, renderer.height)
        if segmenter is None and not cfg.restore_chroma:
            segmenter = make_segmenter_for(world.task.name, cfg)
        self.perceiver = Perceiver(world.task.name, rig, tuple(world.task.objects), int(cfg.image_size),
                                   segmenter=segmenter, stored_image_size=int(cfg.stored_image_size))

    def reset(self) -> None:
        self.perceiver.reset()

    def render(self) -> dict[str, np.ndarray]:
        return {c: self.renderer.rgb(c, self.world.data) for c in self.perceiver.cameras}

    def observe(self, gripper_closed: bool) -> tuple[np.ndarray, np.ndarray]:
        """(observation, camera-0 RGB frame)."""
        return self.from_frames(self.render(), gripper_closed)

    def from_frames(self, frames: dict[str, np.ndarray], gripper_closed: bool) -> tuple[np.ndarray, np.ndarray]:
        tcp = self.world.tcp_pose()
        est, image = self.perceiver.step(frames, tcp[:3, 3], quat_wxyz(tcp[:3, :3]), self.world.gripper_width(),
                                         want_image=self.state_kind == "image")
        first = frames[self.perceiver.cameras[0]]
        if self.state_kind == "image":
            obs = image.astype(np.float32) / 255.0
            if self.track_proprio:  # Motion Tracks: proprioception as the gripper points' 2D positions
                obs = with_proprio_plane(obs, track_proprio(tcp[None], [1.0 if gripper_closed else 0.0], self.rig)[0])
            return obs, first
        q = robot_q(tcp, gripper_closed)
        row = dict(zip(Q_COLUMNS, (float(v) for v in q)))
        row.update(zip(EE_ROT6D, (float(v) for v in rot6d_from_matrix(tcp[:3, :3]))))
        # The measured finger width (observe.MEASURED_WIDTH_COLUMN), for a policy trained with it in its state.
        row[GRIPPER_WIDTH] = float(self.world.gripper_width())
        for name, xyz in est.items():  # objects and their parts (the training tables' obj_ columns)
            for k, a in enumerate("xyz"):
                v = float(xyz[k])
                row[f"obj_{name}_{a}"] = v if np.isfinite(v) else 0.0
        if self.state_kind == "keypoints":
            values, _ = keypoint_state_writable(pd.DataFrame([row]))
            return values[0].astype(np.float32), first
        return np.array([row[c] for c in self.policy.state_columns], dtype=np.float32), first
