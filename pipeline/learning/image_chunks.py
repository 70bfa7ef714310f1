"""Image ChunkSets for the learning core: the masked image (and optionally q_t) as the state.

Motion Tracks (`image_chunks_like(..., rig=)`): the actions become the gripper points' pixel tracks in every
calibrated camera (pipeline.learning.points.track_rows: trk_<camera>_<point>_<u|v> + gripper), and the state
gets one more plane whose first entries hold the proprioception as 2D points: the current gripper points in
every camera in [-1, 1] image coordinates, then the gripper (`track_proprio`, read by the
`masked_image_proprio_cnn` encoder with proprio_dim = track_proprio_dim(cameras)).
"""

from __future__ import annotations

from typing import Mapping, Optional

import numpy as np
import pandas as pd
import torch

from pipeline.errors import DataError
from pipeline.learning.learning_config import ChunkConfig
from pipeline.learning.data import ChunkSet, build_chunks
from pipeline.learning.points import (gripper_points, normalized_pixels, poses_from_columns, project_tracks,
                                      track_columns, track_rows)
from pipeline.perception.observation_store import decode_png
from pipeline.perception.observations import resize_for_policy
from pipeline.schema import EE_POS as EE_POS_COLS, GRIPPER, Q_COLUMNS

PROPRIO_TRACKS = "proprio_tracks"  # state-column marker: the last obs plane holds track_proprio values


def track_proprio_dim(n_cameras: int) -> int:
    """Entries of the 2D-point proprioception: 3 gripper points x 2 pixel coordinates per camera, + gripper."""
    return 6 * int(n_cameras) + 1


def track_proprio(T: np.ndarray, gripper: np.ndarray, rig) -> np.ndarray:
    """(N, 4, 4) TCP poses + (N,) gripper -> (N, track_proprio_dim): the gripper points projected into every
    camera (sorted), in [-1, 1] image coordinates, then the gripper."""
    uv = normalized_pixels(project_tracks(gripper_points(T), rig), rig)
    return np.concatenate([uv.reshape(len(T), -1), np.asarray(gripper, np.float64).reshape(-1, 1)], axis=1)


def with_proprio_plane(obs: np.ndarray, proprio: np.ndarray) -> np.ndarray:
    """(..., C, S, S) float images + (..., P) values -> (..., C + 1, S, S): one more plane holding the values
    row-major in its first P entries (the layout MaskedImageEncoder reads), zeros after."""
    obs = np.asarray(obs, np.float32)
    *lead, C, H, W = obs.shape
    if proprio.shape[-1] > H * W:
        raise ValueError(f"{proprio.shape[-1]} proprio values do not fit a {H}x{W} plane")
    plane = np.zeros((*lead, H * W), np.float32)
    plane[..., :proprio.shape[-1]] = proprio
    return np.concatenate([obs, plane.reshape(*lead, 1, H, W)], axis=-3)


def pack_proprio(images: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(T, H, W, 3) uint8 + (T, P) -> (T, 4, H, W) float32: image planes in [0, 1], q in plane 3."""
    T, H, W, _ = images.shape
    out = np.zeros((T, 4, H, W), dtype=np.float32)
    out[:, :3] = images.transpose(0, 3, 1, 2) / 255.0
    plane = out[:, 3].reshape(T, -1)
    plane[:, :q.shape[1]] = q
    out[:, 3] = plane.reshape(T, H, W)
    return out


def build_image_chunks(trajectory: pd.DataFrame, images: Mapping[str, np.ndarray],
                       cfg: Optional[ChunkConfig] = None, *, proprio: bool = False) -> ChunkSet:
    """Chunks whose state is the masked image of each frame (plus q_t when `proprio`).

    trajectory: unified table (pipeline.schema); images: {demo: (T, H, W, 3) uint8} with frame n at n.
    Actions and chunk layout are exactly build_chunks' (same order, same padding).
    """
    cfg = cfg or ChunkConfig()
    lowdim = ChunkConfig(horizon=cfg.horizon, n_obs_steps=cfg.n_obs_steps, n_action_steps=cfg.n_action_steps,
                         state_columns=list(Q_COLUMNS), action_columns=cfg.action_columns)
    base = build_chunks(trajectory, lowdim)
    per_demo = {}
    for demo, episode in trajectory.groupby("demo", sort=True):
        demo = str(demo)
        if demo not in images:
            raise DataError("no masked images for this demo", demo=demo, field="images")
        episode = episode.sort_values("frame")
        frames = episode["frame"].to_numpy()
        imgs = np.asarray(images[demo])
        if frames.max() >= len(imgs):
            raise DataError(f"frame {int(frames.max())} has no masked image ({len(imgs)} stored)", demo=demo,
                            field="frame")
        imgs = imgs[frames]
        state = pack_proprio(imgs, episode[Q_COLUMNS].to_numpy(np.float32)) if proprio else \
            imgs.transpose(0, 3, 1, 2).astype(np.float32) / 255.0
        per_demo[demo] = (state, {int(f): i for i, f in enumerate(frames)})
    obs = []
    n = cfg.n_obs_steps
    for demo, frame in zip(base.demo, base.frame):
        state, pos = per_demo[str(demo)]
        cur = pos[int(frame)]
        obs.append(state[np.clip(np.arange(cur - n + 1, cur + 1), 0, len(state) - 1)])
    columns = ["masked_image", *(Q_COLUMNS if proprio else [])]
    return ChunkSet(torch.from_numpy(np.stack(obs)), base.actions, base.is_robot, base.demo, base.frame,
                    columns, list(base.action_columns))


def stack_cameras(observations: pd.DataFrame, size: Optional[int] = None) -> np.ndarray:
    """One demo's stored observations (demo, camera, frame, png; pipeline.perception.observation_store) ->
    (T, 3 * cameras, S, S) uint8: every camera's masked image, cameras in sorted order (the rollout
    observer's layout, pipeline.runtime.observer), resized to `size` x `size` when given."""
    for col in ("demo", "camera", "frame", "png"):
        if col not in observations.columns:
            raise DataError("required column is missing", field=col)
    demos = observations["demo"].astype(str).unique()
    if len(demos) != 1:
        raise DataError(f"expected one demo's observations, got {len(demos)}", field="demo")
    demo = str(demos[0])
    planes = []
    for camera in sorted(observations["camera"].astype(str).unique()):
        part = observations[observations["camera"].astype(str) == camera].sort_values("frame")
        if not (part["frame"].to_numpy() == np.arange(len(part))).all():
            raise DataError(f"camera {camera}: frames are not 0..T-1", demo=demo, field="frame")
        imgs = [decode_png(b, demo=demo, frame=int(f)) for b, f in zip(part["png"], part["frame"])]
        if size is not None:
            imgs = [resize_for_policy(img, size) for img in imgs]
        planes.append(np.stack(imgs).transpose(0, 3, 1, 2))
    if len({p.shape for p in planes}) != 1:
        raise DataError("cameras have different frame counts or image sizes", demo=demo, field="png")
    return np.ascontiguousarray(np.concatenate(planes, axis=1))


def image_chunks_like(chunks: ChunkSet, images: Mapping[str, np.ndarray], rig=None) -> ChunkSet:
    """The image-state ChunkSet aligned row for row with a low-dim one (same demos, frames, order).

    images: {demo: (T, C, H, W) uint8}, frame n at index n (see stack_cameras). A chunk whose current
    step is frame f gets the images of frames f - n_obs_steps + 1 .. f, clamped to the demo's first
    chunk frame (build_chunks pads the start of each demo, or of its gap-free run, the same way).
    rig: None keeps the low-dim chunks' pose actions; the calibrated rig makes Motion Tracks chunks (module
    docstring): track actions and the 2D-point proprioception plane, both from the chunks' own poses.
    """
    if len(chunks) == 0:
        raise DataError("no chunks", field="demo")
    n = int(chunks.obs.shape[1])
    first = {str(d): int(chunks.frame[chunks.demo == d].min()) for d in set(chunks.demo.tolist())}
    obs = None
    for i, (demo, frame) in enumerate(zip(chunks.demo, chunks.frame)):
        demo = str(demo)
        if demo not in images:
            raise DataError("no masked images for this demo", demo=demo, field="images")
        imgs = images[demo]
        window = np.clip(np.arange(int(frame) - n + 1, int(frame) + 1), first[demo], None)
        if window.max() >= len(imgs):
            raise DataError(f"frame {int(window.max())} has no masked image ({len(imgs)} stored)", demo=demo,
                            field="frame")
        if obs is None:
            obs = np.empty((len(chunks), n, *imgs.shape[1:]), dtype=np.float32)
        obs[i] = imgs[window].astype(np.float32) / 255.0
    if rig is None:
        return ChunkSet(torch.from_numpy(obs), chunks.actions.clone(), chunks.is_robot.clone(), chunks.demo.copy(),
                        chunks.frame.copy(), ["masked_image"], list(chunks.action_columns))
    actions, action_columns = track_actions(chunks, rig)
    state = chunks.obs.numpy().reshape(-1, chunks.obs.shape[-1])
    poses, grip = _poses(state, chunks.state_columns)
    proprio = track_proprio(poses, grip, rig).reshape(len(chunks), n, -1)

    names = [f"proprio_{c}" for c in track_columns(rig.cameras)] + [f"proprio_{GRIPPER}"]
    return ChunkSet(torch.from_numpy(with_proprio_plane(obs, proprio)), actions, chunks.is_robot.clone(),
                    chunks.demo.copy(), chunks.frame.copy(), ["masked_image", PROPRIO_TRACKS, *names],
                    action_columns)


def _poses(rows: np.ndarray, columns) -> tuple[np.ndarray, np.ndarray]:
    columns = list(columns)
    for col in (*EE_POS_COLS, GRIPPER):
        if col not in columns:
            raise DataError("the low-dim chunks have no TCP pose to derive tracks from", field=col)
    return poses_from_columns(rows, columns), np.asarray(rows[:, columns.index(GRIPPER)], np.float64)


def track_actions(chunks: ChunkSet, rig) -> tuple[torch.Tensor, list[str]]:
    """Pose-action chunks -> (N, H, 6 * cameras + 1) track actions and their columns (module docstring)."""
    flat = chunks.actions.numpy().reshape(-1, chunks.action_dim).astype(np.float64)
    poses, grip = _poses(flat, chunks.action_columns)
    tracks = track_rows(poses, grip, rig).reshape(len(chunks), chunks.horizon, -1)
    return torch.from_numpy(tracks.astype(np.float32)), [*track_columns(rig.cameras), GRIPPER]
