"""Offscreen rendering of the two cameras: RGB frames and ground-truth object-id masks."""

from __future__ import annotations

import mujoco
import numpy as np

from pipeline.sim.scene import SimWorld


class CameraRenderer:
    """Renders RGB and per-object segmentation for the world's cameras. Reuse one per world."""

    def __init__(self, world: SimWorld, width: int | None = None, height: int | None = None) -> None:
        self.world = world
        cam = world.cameras[0]
        self.width = width or cam.width
        self.height = height or cam.height
        self.renderer = mujoco.Renderer(world.model, self.height, self.width)
        # geom id -> task object index (1-based, 0 = background) for ground-truth masks.
        self.geom_to_object = np.zeros(world.model.ngeom + 1, dtype=np.uint8)
        if world.task is not None:
            for idx, obj in enumerate(world.task.objects, start=1):
                for g in range(world.model.ngeom):
                    body = world.model.body(world.model.geom_bodyid[g]).name
                    if body == obj or body.startswith(f"{obj}_"):  # not "pan" for "panda_link1"
                        self.geom_to_object[g] = idx

    def rgb(self, camera: str) -> np.ndarray:
        self.renderer.disable_segmentation_rendering()
        self.renderer.update_scene(self.world.data, camera=camera)
        return self.renderer.render().copy()

    def object_mask(self, camera: str) -> np.ndarray:
        """(H, W) uint8: 0 background, i for the task's i-th object (1-based)."""
        self.renderer.enable_segmentation_rendering()
        self.renderer.update_scene(self.world.data, camera=camera)
        seg = self.renderer.render()
        self.renderer.disable_segmentation_rendering()
        ids, types = seg[..., 0], seg[..., 1]
        is_geom = (types == int(mujoco.mjtObj.mjOBJ_GEOM)) & (ids >= 0)
        out = np.zeros(ids.shape, dtype=np.uint8)
        out[is_geom] = self.geom_to_object[ids[is_geom]]
        return out

    def close(self) -> None:
        self.renderer.close()
