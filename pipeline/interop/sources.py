"""Inputs for export and viewing: pipeline outputs when they exist, else recomputed from raw data.

This is the only module that knows the output layout (`<outputs>/<asset>/<partition>.parquet|.json`,
kstar in `<outputs>/kstar_annotations/<task>.parquet` with columns demo, frame, kstar). Everything
else in `pipeline.interop` takes in-memory tables. Without outputs it runs the geometry library
itself: calibrate -> ingest -> triangulate -> retarget (human) or FK / logged pose (robot).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import pandas as pd

from pipeline.errors import DataError
from pipeline.geometry.calibration import calibrate_session
from pipeline.geometry.keypoints import IngestConfig, ingest_demo
from pipeline.geometry.retarget import retarget_hand, robot_trajectory
from pipeline.geometry.rig import Rig, load_rig
from pipeline.geometry.triangulation import triangulate_demo
from pipeline.interop.lerobot_dataset import EpisodeInput
from pipeline.io import layout
from pipeline.io.names import check_name, child

TRAJECTORY_ASSETS = {"human": "human_trajectory", "robot": "robot_trajectory"}
OBJECT_STATE_ASSETS = {"human": "object_state", "robot": "robot_object_state"}

_RIG_CACHE: dict[tuple[str, str, str], Rig] = {}


def _output_file(outputs: Optional[Path], asset: str, partition: str, suffix: str = ".parquet") -> Optional[Path]:
    """`<outputs>/<asset>/<partition><suffix>` if it exists (names checked), else None."""
    if outputs is None:
        return None
    folder = Path(outputs) / asset
    path = child(folder, check_name(partition, field="partition") + suffix, field="partition")
    return path if path.is_file() else None


def _read_parquet(path: Path, demo: Optional[str]) -> pd.DataFrame:
    try:
        return pd.read_parquet(path)
    except Exception as exc:  # pyarrow raises several types for corrupt files
        raise DataError(f"unreadable Parquet: {exc}", path=path, demo=demo) from exc


def session_rig(raw: str | Path, session: str, outputs: Optional[str | Path] = None) -> Rig:
    """The calibrated rig of a session: the `camera_rig` output, else calibrate the raw session (cached)."""
    key = (str(raw), session, str(outputs))
    if key in _RIG_CACHE:
        return _RIG_CACHE[key]
    stored = _output_file(Path(outputs) if outputs else None, "camera_rig", session, ".json")
    if stored is not None:
        rig = load_rig(stored)
    else:
        rig = calibrate_session(raw, session).rig
    _RIG_CACHE[key] = rig
    return rig


@dataclass
class HumanGeometry:
    keypoints_2d: pd.DataFrame  # schema.KEYPOINT_COLUMNS
    points_3d: pd.DataFrame  # triangulation.POINT_COLUMNS
    trajectory: pd.DataFrame  # schema.UNIFIED_TRAJECTORY_COLUMNS


def human_geometry(raw: str | Path, demo: str, rig: Rig, outputs: Optional[str | Path] = None,
                   meta: Optional[layout.DemoMeta] = None) -> HumanGeometry:
    """2D keypoints, 3D hand and retargeted trajectory of one human demo (stored or recomputed)."""
    meta = meta or layout.read_meta(raw, "human", demo)
    out = Path(outputs) if outputs else None
    path = _output_file(out, "keypoints_2d", demo)
    if path is not None:
        kp2d = _read_parquet(path, demo)
    else:
        sizes = {name: (cam.width, cam.height) for name, cam in rig.cameras.items()}
        kp2d = ingest_demo(raw, demo, sizes, IngestConfig(), meta=meta)
    path = _output_file(out, "keypoints_3d", demo)
    points = _read_parquet(path, demo) if path is not None else triangulate_demo(kp2d, rig,
                                                                                 num_frames=meta.num_frames)
    path = _output_file(out, TRAJECTORY_ASSETS["human"], demo)
    traj = _read_parquet(path, demo) if path is not None else retarget_hand(points, demo=demo, task=meta.task)
    return HumanGeometry(kp2d, points, traj)


def demo_trajectory(raw: str | Path, embodiment: str, demo: str, outputs: Optional[str | Path] = None,
                    meta: Optional[layout.DemoMeta] = None) -> pd.DataFrame:
    """The unified trajectory of one demo: the stored output, else computed from the raw demo."""
    meta = meta or layout.read_meta(raw, embodiment, demo)
    path = _output_file(Path(outputs) if outputs else None, TRAJECTORY_ASSETS[embodiment], demo)
    if path is not None:
        return _read_parquet(path, demo)
    if embodiment == "robot":
        return robot_trajectory(layout.read_robot_episode(raw, demo), meta)
    rig = session_rig(raw, meta.calibration, outputs)
    return human_geometry(raw, demo, rig, outputs, meta=meta).trajectory


def object_points(outputs: Optional[str | Path], embodiment: str, demo: str) -> Optional[pd.DataFrame]:
    """The stored object-state table (demo, frame, obj_<name>_{x,y,z,valid}) or None."""
    path = _output_file(Path(outputs) if outputs else None, OBJECT_STATE_ASSETS[embodiment], demo)
    return _read_parquet(path, demo) if path is not None else None


def kstar_mapping(outputs: Optional[str | Path], task: str) -> dict[tuple[str, int], int]:
    """{(demo, chunk start frame): k*} from `<outputs>/kstar_annotations/<task>.parquet` ({} if absent)."""
    path = _output_file(Path(outputs) if outputs else None, "kstar_annotations", task)
    if path is None:
        return {}
    table = _read_parquet(path, None)
    for col in ("demo", "frame", "kstar"):
        if col not in table.columns:
            raise DataError("required column is missing", path=path, field=col)
    return {(str(d), int(f)): int(k) for d, f, k in zip(table["demo"], table["frame"], table["kstar"])}


def pipeline_episodes(task: str, raw: str | Path, outputs: Optional[str | Path] = None):
    """Adapter for `export_lerobot`: every robot and human demo of `task` in `raw` as an EpisodeInput.

    Returns (episodes, kstar mapping, errors {demo: message}); a demo that fails is reported, not fatal.
    """
    check_name(task, field="task")
    episodes, errors = [], {}
    for embodiment in ("robot", "human"):
        for demo in layout.list_demos(raw, embodiment):
            try:
                meta = layout.read_meta(raw, embodiment, demo)
                if meta.task != task:
                    continue
                traj = demo_trajectory(raw, embodiment, demo, outputs, meta=meta)
                joints = None
                if embodiment == "robot":
                    episode = layout.read_robot_episode(raw, demo)
                    joints = episode[layout.ROBOT_JOINT_COLUMNS].to_numpy(np.float64)
                ddir = layout.demo_dir(raw, embodiment, demo)
                cameras = {cam: layout.camera_dir(ddir, cam, demo) for cam in meta.cameras}
                episodes.append(EpisodeInput(demo_id=demo, embodiment=embodiment, trajectory=traj,
                                             cameras=cameras, joint_pos=joints, meta=meta.raw))
            except DataError as exc:
                errors[demo] = str(exc)
    return episodes, kstar_mapping(outputs, task), errors
