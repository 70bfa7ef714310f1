"""Where things live in `data/raw/` and `data/truth/`, and the JSON/Parquet files there.

See docs/data-format.md. Every name taken from data is checked before it becomes a path.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from pipeline.errors import DataError
from pipeline.io import atomic
from pipeline.io.names import check_name, child

FORMAT_VERSION = 1
EMBODIMENTS = ("human", "robot")
ROBOT_JOINT_COLUMNS = [f"joint_pos_{i}" for i in range(7)]
ROBOT_EE_COLUMNS = ["ee_pos_x", "ee_pos_y", "ee_pos_z", "ee_quat_w", "ee_quat_x", "ee_quat_y", "ee_quat_z"]
ROBOT_EPISODE_COLUMNS = ["frame", "timestamp", *ROBOT_JOINT_COLUMNS, "gripper_width", "gripper_command"]
INT32_MAX = 2 ** 31 - 1  # frame indices are int32 (docs/data-format.md)
JOINT_LIMIT_TOLERANCE_RAD = 0.01  # logged joint positions may exceed the URDF limits by this much
# The raw format's robot is the Franka Panda: its arm joint limits (rad), those of example-robot-data's URDF that
# pipeline.sim.robot_model loads with Pinocchio (tests/test_import_layers.py checks they are equal).
PANDA_JOINT_LOWER = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
PANDA_JOINT_UPPER = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
# The tasks a demo's meta.json may name; pipeline.sim.tasks implements each (and re-exports this tuple).
TASK_NAMES = ("close_drawer", "pan_on_plate", "push_plate", "mug_on_rack", "bottle_upright")
GRIPPER_WIDTH_TOLERANCE_M = 0.002  # and the gripper width its 0..0.08 m range by this much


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


def read_json(path: str | Path, *, demo: str | None = None) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise DataError("file is missing", path=path, demo=demo)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise DataError(f"unreadable file: {exc.strerror or exc}", path=path, demo=demo) from exc
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise DataError(f"not UTF-8 text (byte {exc.start}: {data[exc.start:exc.start + 1]!r}); JSON files "
                        f"must be UTF-8", path=path, demo=demo,
                        field=_key_before(data[:exc.start].decode("utf-8", "replace"))) from exc
    try:
        obj = json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as exc:
        raise DataError(f"invalid JSON: {exc}", path=path, demo=demo, field=_key_before(text[:exc.pos])) from exc
    except ValueError as exc:  # NaN / Infinity (parse_constant)
        token = _CONSTANT.search(text)
        raise DataError(f"invalid JSON: {exc}", path=path, demo=demo,
                        field=_key_before(text[:token.start(1)] if token else text)) from exc
    if not isinstance(obj, dict):
        raise DataError("expected a JSON object", path=path, demo=demo)
    version = obj.get("format_version")
    if version != FORMAT_VERSION:
        raise DataError(f"unsupported format_version {version!r} (expected {FORMAT_VERSION})",
                        path=path, demo=demo, field="format_version")
    return obj


_KEY = re.compile(r'"((?:[^"\\]|\\.)*)"\s*:')
_CONSTANT = re.compile(r'[:,\[]\s*-?(NaN|Infinity)\b')  # a bare constant where a value goes (not inside a string)


def _key_before(text: str) -> str | None:
    """The last object key written before a parse error (the field the bad byte or token belongs to), if any."""
    keys = _KEY.findall(text)
    return keys[-1] if keys else None


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a JSON number")


def _require(obj: dict, key: str, kind: type | tuple, path: Path, demo: str | None) -> Any:
    if key not in obj:
        raise DataError("required field is missing", path=path, demo=demo, field=key)
    value = obj[key]
    if not isinstance(value, kind) or isinstance(value, bool) and kind is not bool:
        expected = " or ".join(k.__name__ for k in (kind if isinstance(kind, tuple) else (kind,)))
        raise DataError(f"wrong type {type(value).__name__} (value {value!r:.60}), expected {expected}", path=path,
                        demo=demo, field=key)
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
    if len(set(cameras)) != len(cameras):
        raise DataError(f"a camera is listed twice: {cameras}", path=path, demo=demo_id, field="cameras")
    fps = float(_require(obj, "fps", (int, float), path, demo_id))
    if not (np.isfinite(fps) and fps > 0):
        raise DataError(f"fps must be a positive finite number, got {fps!r}", path=path, demo=demo_id, field="fps")
    num_frames = int(_require(obj, "num_frames", int, path, demo_id))
    if num_frames <= 0:
        raise DataError("demo is empty", path=path, demo=demo_id, field="num_frames")
    if num_frames > INT32_MAX:
        raise DataError(f"num_frames {num_frames} exceeds the int32 frame index range", path=path, demo=demo_id,
                        field="num_frames")
    task = check_name(_require(obj, "task", str, path, demo_id), field="task", path=path, demo=demo_id)
    if task not in TASK_NAMES:
        raise DataError(f"unknown task {task!r}; known tasks: {', '.join(TASK_NAMES)}", path=path, demo=demo_id,
                        field="task")
    scene = obj.get("scene")
    if scene is not None and not isinstance(scene, dict):
        raise DataError(f"scene must be an object when given, got {type(scene).__name__}", path=path,
                        demo=demo_id, field="scene")
    return DemoMeta(
        demo_id=demo_id,
        embodiment=embodiment,
        task=task,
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


# --- Column checks shared by the Parquet readers ---------------------------------------------------

def _first_bad(series: pd.Series, bad: np.ndarray) -> str:
    k = int(np.flatnonzero(bad)[0])
    return f"row {k}: {series.iloc[k]!r:.60}"


def check_numeric_column(frame: pd.DataFrame, col: str, *, path: Path, demo: str | None,
                         integer: bool = False) -> np.ndarray:
    """Column `col` as a float64 (or int64 for `integer`) array when its Parquet type is numeric.

    Strings are refused, numeric-looking ones too (they are not coerced): the file's writer must store
    numbers. Integer columns refuse floats; booleans count as integers only for `integer` columns.
    """
    series = frame[col]
    dtype = series.dtype
    if integer:
        if pd.api.types.is_bool_dtype(dtype):
            return series.to_numpy(dtype=np.int64)
        if not pd.api.types.is_integer_dtype(dtype):
            if pd.api.types.is_float_dtype(dtype):
                raise DataError(f"must be an integer column, got {dtype}", path=path, demo=demo, field=col)
            _refuse_non_numeric(series, path, demo, col)
        values = series.to_numpy()
        if pd.api.types.is_unsigned_integer_dtype(dtype) and len(values) and int(values.max()) > INT32_MAX:
            raise DataError(f"value {int(values.max())} outside the int32 range", path=path, demo=demo, field=col)
        return values.astype(np.int64)
    if pd.api.types.is_bool_dtype(dtype) or not pd.api.types.is_numeric_dtype(dtype):
        _refuse_non_numeric(series, path, demo, col)
    values = series.to_numpy(dtype=np.float64)
    finite = np.isfinite(values)
    if not finite.all():
        raise DataError(f"non-finite value ({_first_bad(series, ~finite)})", path=path, demo=demo, field=col)
    return values


def _is_number_text(value: object) -> bool:
    try:
        float(value)
        return True
    except (TypeError, ValueError):
        return False


def _refuse_non_numeric(series: pd.Series, path: Path, demo: str | None, col: str) -> None:
    """Raise the DataError for a column that is not numeric: the first non-numeric text if any, else the
    first numeric string (numbers stored as text are refused too: nothing is coerced)."""
    values = series.to_numpy(dtype=object)
    texts = [k for k, v in enumerate(values) if isinstance(v, (str, bytes))]
    if texts:
        wrong = [k for k in texts if not _is_number_text(values[k])]
        k = wrong[0] if wrong else texts[0]
        kind = "non-numeric string" if wrong else "numeric string"
        raise DataError(f"column holds text, not numbers ({kind} {values[k]!r:.60} at row {k}); write it as a "
                        f"numeric Parquet column", path=path, demo=demo, field=col)
    raise DataError(f"column type {series.dtype} is not numeric", path=path, demo=demo, field=col)


def check_frame_indices(frames: np.ndarray, *, path: Path, demo: str | None, num_frames: int | None,
                        field: str = "frame", unique: bool = True) -> None:
    """Frame indices are int32, >= 0, below `num_frames` (meta.json) and, with `unique`, not repeated."""
    if len(frames) == 0:
        return
    lo, hi = int(frames.min()), int(frames.max())
    if lo < 0 or hi > INT32_MAX:
        bad = lo if lo < 0 else hi
        raise DataError(f"frame index {bad} outside 0..{INT32_MAX} (int32)", path=path, demo=demo, field=field)
    if num_frames is not None and hi >= num_frames:
        raise DataError(f"frame index {hi} is not below meta.json num_frames={num_frames}: num_frames is smaller "
                        f"than the data", path=path, demo=demo, field=field)
    if unique:
        values, counts = np.unique(frames, return_counts=True)
        if (counts > 1).any():
            dup = values[counts > 1]
            raise DataError(f"duplicate frame {int(dup[0])} ({len(dup)} frame indices appear more than once)",
                            path=path, demo=demo, field=field)


def check_joint_limits(values: np.ndarray, *, path: Path, demo: str | None,
                       tolerance: float = JOINT_LIMIT_TOLERANCE_RAD) -> None:
    """(T, 7) arm joint positions within the Panda URDF limits (PANDA_JOINT_LOWER/UPPER) plus `tolerance` rad."""
    low, high = values < PANDA_JOINT_LOWER - tolerance, values > PANDA_JOINT_UPPER + tolerance
    bad = low | high
    if bad.any():
        row, j = (int(i) for i in np.argwhere(bad)[0])
        raise DataError(f"row {row}: {values[row, j]:.6g} rad outside the Panda URDF limits "
                        f"[{PANDA_JOINT_LOWER[j]:.4f}, {PANDA_JOINT_UPPER[j]:.4f}] (+-{tolerance:g} rad)", path=path,
                        demo=demo, field=ROBOT_JOINT_COLUMNS[j])


def read_robot_episode(raw_root: str | Path, demo_id: str, meta: DemoMeta | None = None) -> pd.DataFrame:
    """Read and check `robot/<demo>/episode.parquet` (docs/data-format.md, "Robot demo").

    Every column must have a numeric Parquet type; frame indices are int32, unique, strictly increasing
    and below meta.json `num_frames` (read here unless `meta` is given); joint positions are within the
    Panda URDF limits; `gripper_command` is 0 or 1.
    """
    path = demo_dir(raw_root, "robot", demo_id) / "episode.parquet"
    if not path.is_file():
        raise DataError("file is missing", path=path, demo=demo_id)
    if meta is None:
        meta = read_meta(raw_root, "robot", demo_id)
    try:
        frame = pd.read_parquet(path)
    except Exception as exc:  # pyarrow raises several types for corrupt files
        raise DataError(f"unreadable Parquet: {exc}", path=path, demo=demo_id) from exc
    for col in ROBOT_EPISODE_COLUMNS:
        if col not in frame.columns:
            raise DataError("required column is missing", path=path, demo=demo_id, field=col)
    if len(frame) == 0:
        raise DataError("episode is empty", path=path, demo=demo_id, field="frame")
    frames = check_numeric_column(frame, "frame", path=path, demo=demo_id, integer=True)
    check_frame_indices(frames, path=path, demo=demo_id, num_frames=meta.num_frames)
    if (np.diff(frames) <= 0).any():
        k = int(np.argmax(np.diff(frames) <= 0))
        raise DataError(f"frame indices must strictly increase ({frames[k]} then {frames[k + 1]})", path=path,
                        demo=demo_id, field="frame")
    command = check_numeric_column(frame, "gripper_command", path=path, demo=demo_id, integer=True)
    if not np.isin(command, (0, 1)).all():
        raise DataError(f"gripper_command must be 0 or 1 ({_first_bad(frame['gripper_command'], ~np.isin(command, (0, 1)))})",
                        path=path, demo=demo_id, field="gripper_command")
    floats = {col: check_numeric_column(frame, col, path=path, demo=demo_id)
              for col in ["timestamp", *ROBOT_JOINT_COLUMNS, "gripper_width",
                          *[c for c in ROBOT_EE_COLUMNS if c in frame.columns]]}
    if not (np.diff(floats["timestamp"]) > 0).all():
        raise DataError("timestamps must strictly increase", path=path, demo=demo_id, field="timestamp")
    check_joint_limits(np.stack([floats[c] for c in ROBOT_JOINT_COLUMNS], axis=1), path=path, demo=demo_id)
    width = floats["gripper_width"]
    bad = (width < -GRIPPER_WIDTH_TOLERANCE_M) | (width > 0.08 + GRIPPER_WIDTH_TOLERANCE_M)
    if bad.any():
        raise DataError(f"gripper width outside 0..0.08 m ({_first_bad(frame['gripper_width'], bad)})", path=path,
                        demo=demo_id, field="gripper_width")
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
