"""Whole-demo observation building: segment every frame, render masked images, triangulate objects."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import pandas as pd
from tqdm import tqdm

from pipeline.errors import DataError
from pipeline.geometry.rig import Rig
from pipeline.io import atomic, layout
from pipeline.io.names import child
from pipeline.perception.observation_store import object_state_table, observation_rows, write_observations
from pipeline.perception.observations import IMAGE_SIZE, masked_image, object_state, state_names
from pipeline.perception.segmentation import Segmenter, make_segmenter
from pipeline.perception.video import iter_frames
from pipeline.schema import EE_POS, EE_QUAT, GRIPPER_WIDTH
from pipeline.sim.palette import task_palette


@dataclass
class DemoObservations:
    observations: pd.DataFrame  # demo, camera, frame, png, present_<object>
    # demo, frame, obj_<name>_{x,y,z,valid} for every observations.state_names(task): the objects, then
    # <object>_<part> (e.g. obj_pan_handle_x) for the objects whose orientation the task needs
    object_state: pd.DataFrame


def _ee_rows(trajectory: Optional[pd.DataFrame], demo: str):
    if trajectory is None:
        return None
    part = trajectory[trajectory["demo"] == demo] if "demo" in trajectory.columns else trajectory
    if part.empty:
        raise DataError("demo is not in the unified trajectory table", demo=demo, field="demo")
    for col in [*EE_POS, *EE_QUAT, GRIPPER_WIDTH, "frame"]:
        if col not in part.columns:
            raise DataError("column is missing from the unified trajectory", demo=demo, field=col)
    return part.set_index("frame").sort_index()


def build_demo_observations(raw: str | Path, embodiment: str, demo: str, rig: Rig, *,
                            trajectory: Optional[pd.DataFrame] = None, segmenter: Optional[Segmenter] = None,
                            size: int = IMAGE_SIZE, roi: Optional[dict[str, tuple[int, int, int, int]]] = None,
                            progress: bool = False) -> DemoObservations:
    """Masked images (all cameras) and object keypoints for one raw demo.

    trajectory: the unified trajectory (ee pose + gripper width per frame) for the overlay; without
    it the images show the objects only. roi: optional per-camera crop (x0, y0, x1, y1).
    """
    meta = layout.read_meta(raw, embodiment, demo)
    segmenter = segmenter or make_segmenter(meta.task)
    ddir = layout.demo_dir(raw, embodiment, demo)
    ee = _ee_rows(trajectory, demo)
    for cam in meta.cameras:
        if cam not in rig.cameras:
            raise DataError(f"camera {cam!r} is not in the rig", demo=demo, field="cameras")
    iters = {cam: iter_frames(layout.camera_dir(ddir, cam, demo), demo=demo, num_frames=meta.num_frames,
                              size=(rig.cameras[cam].width, rig.cameras[cam].height)) for cam in meta.cameras}
    n_obj = len(segmenter.objects)
    images = {cam: np.zeros((meta.num_frames, size, size, 3), np.uint8) for cam in meta.cameras}
    present = {cam: np.zeros((meta.num_frames, n_obj), bool) for cam in meta.cameras}
    names = tuple(segmenter.objects)
    try:  # a simulator task: its part keypoints too
        if names == task_palette(meta.task).names:
            names = state_names(meta.task)
    except (KeyError, ValueError):
        pass
    positions = np.full((meta.num_frames, len(names), 3), np.nan)
    valid = np.zeros((meta.num_frames, len(names)), bool)
    for t in tqdm(range(meta.num_frames), desc=f"observe {demo}", unit="frame", disable=not progress):
        segs = {}
        pose, width = None, 0.0
        if ee is not None and t in ee.index:
            row = ee.loc[t]
            pose = (row[EE_POS].to_numpy(float), row[EE_QUAT].to_numpy(float))
            width = float(row[GRIPPER_WIDTH])
        for cam, it in iters.items():
            _, frame = next(it)
            seg = segmenter.segment(frame)
            segs[cam] = seg
            present[cam][t] = seg.present
            images[cam][t] = masked_image(seg, pose, width, rig, cam, size, (roi or {}).get(cam))
        state = object_state(segs, rig)
        positions[t, :n_obj], valid[t, :n_obj] = state.position, state.valid
        with_part = [i for i, p in enumerate(state.parts) if p is not None]
        if len(names) > n_obj and with_part:  # the part keypoints, in state_names order
            positions[t, n_obj:], valid[t, n_obj:] = state.part_position[with_part], state.part_valid[with_part]
    obs = pd.concat([observation_rows(demo, cam, images[cam], present[cam], segmenter.objects)
                     for cam in meta.cameras], ignore_index=True)
    return DemoObservations(obs, object_state_table(demo, names, positions, valid))


def write_demo_observations(out_dir: str | Path, demo: str, result: DemoObservations) -> tuple[Path, Path]:
    """<out>/<demo>/observations.parquet and <out>/<demo>/object_state.parquet (atomic)."""
    folder = child(Path(out_dir), demo, field="demo_id", demo=demo)
    obs_path = write_observations(folder / "observations.parquet", result.observations)
    state_path = folder / "object_state.parquet"
    atomic.write_parquet(state_path, result.object_state)
    return obs_path, state_path
