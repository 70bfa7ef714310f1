"""Where things live in `data/raw/` and `data/truth/`, and the JSON/Parquet files there.

See docs/data-format.md. Every name taken from data is checked before it becomes a path.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

from pipeline.errors import DataError
from pipeline.io import atomic
from pipeline.io.names import check_name, child

FORMAT_VERSION = 1
EMBODIMENTS = ("human", "robot")
ROBOT_JOINT_COLUMNS = [f"joint_pos_{i}" for i in range(7)]
ROBOT_EE_COLUMNS = ["ee_pos_x", "ee_pos_y", "ee_pos_z", "ee_quat_w", "ee_quat_x", "ee_quat_y", "ee_quat_z"]
ROBOT_EPISODE_COLUMNS = ["frame", "timestamp", *ROBOT_JOINT_COLUMNS, "gripper_width", "gripper_command"]


@dataclass(frozen=True)
class DemoMeta:
    demo_id: str
    embodiment: str
    task: str
    calibration: str
    cameras: tuple[str, ...]
    fps: float
    num_frames: int
    raw: dict[str, Any]


def calibration_dir(raw_root: str | Path, session: str) -> Path:
    return child(Path(raw_root) / "calibration", session, field="session")


def demo_dir(raw_root: str | Path, embodiment: str, demo_id: str) -> Path:
    if embodiment not in EMBODIMENTS:
        raise DataError(f"unknown embodiment {embodiment!r}", demo=demo_id, field="embodiment")
    return child(Path(raw_root) / embodiment, demo_id, field="demo_id", demo=demo_id)


def camera_dir(demo_path: Path, camera: str, demo_id: str | None = None) -> Path:
    return child(demo_path, camera, field="cameras", demo=demo_id)


def list_complete_folders(base: str | Path, marker: str, *, field: str) -> list[str]:
    """Sorted names of sub-folders of `base` that are safe names and hold `marker` (written last)."""
    base = Path(base)
    if not base.is_dir():
        return []
    out = []
    for p in sorted(base.iterdir()):
        try:
            check_name(p.name, field=field)
        except DataError:
            continue
        if (p / marker).is_file():
            out.append(p.name)
    return out


def list_demos(raw_root: str | Path, embodiment: str) -> list[str]:
    """Demo ids (folder names that are safe and hold a meta.json), sorted."""
    return list_complete_folders(Path(raw_root) / embodiment, "meta.json", field="demo_id")


def list_sessions(raw_root: str | Path) -> list[str]:
    """Calibration sessions (safe folder names holding a session.json), sorted."""
    return list_complete_folders(Path(raw_root) / "calibration", "session.json", field="session")


def read_json(path: str | Path, *, demo: str | None = None) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise DataError("file is missing", path=path, demo=demo)
    try:
        obj = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise DataError(f"invalid JSON: {exc}", path=path, demo=demo) from exc
    if not isinstance(obj, dict):
        raise DataError("expected a JSON object", path=path, demo=demo)
    version = obj.get("format_version")
    if version != FORMAT_VERSION:
        raise DataError(f"unsupported format_version {version!r} (expected {FORMAT_VERSION})",
                        path=path, demo=demo, field="format_version")
    return obj


def _require(obj: dict, key: str, kind: type | tuple, path: Path, demo: str | None) -> Any:
    if key not in obj:
        raise DataError("required field is missing", path=path, demo=demo, field=key)
    value = obj[key]
    if not isinstance(value, kind) or isinstance(value, bool) and kind is not bool:
        raise DataError(f"wrong type {type(value).__name__}", path=path, demo=demo, field=key)
    return value


def read_meta(raw_root: str | Path, embodiment: str, demo_id: str) -> DemoMeta:
    path = demo_dir(raw_root, embodiment, demo_id) / "meta.json"
    obj = read_json(path, demo=demo_id)
    if _require(obj, "demo_id", str, path, demo_id) != demo_id:
        raise DataError(f"demo_id {obj['demo_id']!r} does not match its folder", path=path, demo=demo_id,
                        field="demo_id")
    if _require(obj, "embodiment", str, path, demo_id) != embodiment:
        raise DataError(f"embodiment {obj['embodiment']!r} does not match folder {embodiment!r}", path=path,
                        demo=demo_id, field="embodiment")
    cameras = _require(obj, "cameras", list, path, demo_id)
    if len(cameras) < 2:
        raise DataError("need at least two cameras", path=path, demo=demo_id, field="cameras")
    for cam in cameras:
        check_name(cam, field="cameras", path=path, demo=demo_id)
    fps = float(_require(obj, "fps", (int, float), path, demo_id))
    if not fps > 0:
        raise DataError("fps must be positive", path=path, demo=demo_id, field="fps")
    num_frames = int(_require(obj, "num_frames", int, path, demo_id))
    if num_frames <= 0:
        raise DataError("demo is empty", path=path, demo=demo_id, field="num_frames")
    return DemoMeta(
        demo_id=demo_id,
        embodiment=embodiment,
        task=check_name(_require(obj, "task", str, path, demo_id), field="task", path=path, demo=demo_id),
        calibration=check_name(_require(obj, "calibration", str, path, demo_id), field="calibration",
                               path=path, demo=demo_id),
        cameras=tuple(cameras),
        fps=fps,
        num_frames=num_frames,
        raw=obj,
    )


def write_meta(raw_root: str | Path, meta: dict[str, Any]) -> Path:
    demo_id = check_name(meta["demo_id"], field="demo_id")
    path = demo_dir(raw_root, meta["embodiment"], demo_id) / "meta.json"
    atomic.write_json(path, {"format_version": FORMAT_VERSION, **meta})
    return path


def read_robot_episode(raw_root: str | Path, demo_id: str) -> pd.DataFrame:
    path = demo_dir(raw_root, "robot", demo_id) / "episode.parquet"
    if not path.is_file():
        raise DataError("file is missing", path=path, demo=demo_id)
    try:
        frame = pd.read_parquet(path)
    except Exception as exc:  # pyarrow raises several types for corrupt files
        raise DataError(f"unreadable Parquet: {exc}", path=path, demo=demo_id) from exc
    for col in ROBOT_EPISODE_COLUMNS:
        if col not in frame.columns:
            raise DataError("required column is missing", path=path, demo=demo_id, field=col)
    if len(frame) == 0:
        raise DataError("episode is empty", path=path, demo=demo_id, field="frame")
    values = frame[ROBOT_EPISODE_COLUMNS].to_numpy(dtype=float)
    bad = ~pd.notna(values).all(axis=0) | ~(abs(values) < 1e9).all(axis=0)
    if bad.any():
        raise DataError("non-finite values", path=path, demo=demo_id,
                        field=ROBOT_EPISODE_COLUMNS[int(bad.argmax())])
    if not (frame["timestamp"].diff().dropna() > 0).all():
        raise DataError("timestamps must strictly increase", path=path, demo=demo_id, field="timestamp")
    return frame


def truth_dir(truth_root: str | Path, embodiment: str, demo_id: str) -> Path:
    return child(Path(truth_root) / embodiment, demo_id, field="demo_id", demo=demo_id)


def read_rig(path: str | Path) -> dict[str, Any]:
    """Read a camera-rig JSON (calibration output or ground truth)."""
    path = Path(path)
    obj = read_json(path)
    cams = _require(obj, "cameras", dict, path, None)
    for name, cam in cams.items():
        check_name(name, field="cameras", path=path)
        for key in ("width", "height", "K", "dist", "T_cam_from_base"):
            if key not in cam:
                raise DataError("required field is missing", path=path, field=f"cameras.{name}.{key}")
    return obj
