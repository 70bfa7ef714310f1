"""Image ChunkSets for the learning core: the masked image (and optionally q_t) as the state."""

from __future__ import annotations

from typing import Mapping, Optional

import numpy as np
import pandas as pd
import torch

from pipeline.errors import DataError
from pipeline.learning.config import ChunkConfig
from pipeline.learning.data import ChunkSet, build_chunks
from pipeline.schema import Q_COLUMNS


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
