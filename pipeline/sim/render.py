"""Offscreen rendering of the two cameras: RGB frames and ground-truth object-id masks."""

from __future__ import annotations

from typing import Optional

import mujoco
import numpy as np

from pipeline.sim.scene import SimWorld


class CameraRenderer:
    """Renders RGB and per-object segmentation for the world's cameras. Reuse one per world.

    One renderer (one GL context) also serves other worlds of the same task: pass their `data` to
    `rgb` / `object_mask` (batched rollouts render every rollout's MjData through one context).

    width, height: image size (default: the cameras' own). samples: MSAA samples of the offscreen
    buffer (default: the model's, `visual.quality.offsamples`); with llvmpipe, 4x MSAA is most of a
    frame's cost. The offscreen buffer is allocated at exactly (width, height).
    """

    def __init__(self, world: SimWorld, width: int | None = None, height: int | None = None, *,
                 samples: Optional[int] = None) -> None:
        self.world = world
        cam = world.cameras[0]
        self.width = width or cam.width
        self.height = height or cam.height
        vis = world.model.vis
        saved = (vis.global_.offwidth, vis.global_.offheight, vis.quality.offsamples)
        vis.global_.offwidth, vis.global_.offheight = max(self.width, 1), max(self.height, 1)
        if samples is not None:
            vis.quality.offsamples = int(samples)
        self.samples = int(vis.quality.offsamples)
        try:
            self.renderer = mujoco.Renderer(world.model, self.height, self.width)
        finally:  # the context has its buffer; the model keeps its own settings
            vis.global_.offwidth, vis.global_.offheight, vis.quality.offsamples = saved
        # geom id -> task object index (1-based, 0 = background) for ground-truth masks.
        self.geom_to_object = np.zeros(world.model.ngeom + 1, dtype=np.uint8)
        if world.task is not None:
            for idx, obj in enumerate(world.task.objects, start=1):
                for g in range(world.model.ngeom):
                    body = world.model.body(world.model.geom_bodyid[g]).name
                    if body == obj or body.startswith(f"{obj}_"):  # not "pan" for "panda_link1"
                        self.geom_to_object[g] = idx

    def rgb(self, camera: str, data: Optional[mujoco.MjData] = None) -> np.ndarray:
        """(H, W, 3) uint8 frame of `camera` for `data` (default: this renderer's world)."""
        self.renderer.disable_segmentation_rendering()
        self.renderer.update_scene(self.world.data if data is None else data, camera=camera)
        return self.renderer.render().copy()

    def object_mask(self, camera: str, data: Optional[mujoco.MjData] = None) -> np.ndarray:
        """(H, W) uint8: 0 background, i for the task's i-th object (1-based)."""
        self.renderer.enable_segmentation_rendering()
        self.renderer.update_scene(self.world.data if data is None else data, camera=camera)
        seg = self.renderer.render()
        self.renderer.disable_segmentation_rendering()
        ids, types = seg[..., 0], seg[..., 1]
        is_geom = (types == int(mujoco.mjtObj.mjOBJ_GEOM)) & (ids >= 0)
        out = np.zeros(ids.shape, dtype=np.uint8)
        out[is_geom] = self.geom_to_object[ids[is_geom]]
        return out

    def close(self) -> None:
        self.renderer.close()
