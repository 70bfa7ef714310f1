"""LeRobot dataset format, codebase v3.0: writer, reader and import into the raw format.

Written with pyarrow and PyAV only (the `lerobot` package pins a torch/opencv/diffusers stack that
conflicts with this one). Layout, as LeRobot v3.0 writes it (docs/interop.md has the field list):

    meta/info.json                              codebase_version, fps, features, path templates, totals
    meta/stats.json                             per feature: min, max, mean, std, count, q01 q10 q50 q90 q99
    meta/tasks.parquet                          index = task string, column task_index
    meta/episodes/chunk-000/file-000.parquet    one row per episode: indices, file locations, stats/...
    data/chunk-000/file-000.parquet             one row per frame
    videos/<key>/chunk-000/file-000.mp4         all episodes of one camera, back to back

Frame columns: index, episode_index, frame_index, timestamp (= frame_index / fps), task_index,
observation.state = q_t (schema.Q_COLUMNS: TCP position, axis-angle rotation, gripper closed),
action = q_{t+1} (the unified trajectory's a_t; the last frame repeats q_T, a hold),
observation.gripper_width, observation.joint_pos (Panda arm joints; NaN for human frames),
embodiment ("robot" / "human"), demo_id, kstar (k* of the chunk starting at this frame: robot 0,
human its annotated k* in [0, K], -1 where no annotated chunk starts), valid (state and action finite).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
import warnings
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any, Iterator, Mapping, Optional, Sequence

import av
import cv2
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
from scipy.spatial.transform import Rotation

from pipeline.errors import DataError
from pipeline.io import atomic, layout
from pipeline.io.names import check_name
from pipeline.perception.video import iter_frames
from pipeline.schema import EE_POS, EE_ROTVEC, GRIPPER, GRIPPER_WIDTH, Q_COLUMNS

CODEBASE_VERSION = "v3.0"
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = "data/" + CHUNK_FILE + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE + ".mp4"
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE + ".parquet"
INFO_PATH, STATS_PATH, TASKS_PATH = "meta/info.json", "meta/stats.json", "meta/tasks.parquet"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
IMAGE_PREFIX = "observation.images."
STATE, ACTION = "observation.state", "action"
JOINT_POS, WIDTH = "observation.joint_pos", "observation.gripper_width"
META_COLUMN = "xdiff/meta"  # per-episode: the raw demo's meta.json as JSON text (for import)
KSTAR_NONE = -1
# LeRobot's defaults (chunks_size, file size limits in MB, video encoding: AV1, GOP 2, CRF 30).
CHUNKS_SIZE, DATA_FILE_MB, VIDEO_FILE_MB = 1000, 100, 200
VIDEO_TOLERANCE_S = 1e-4  # LeRobotDataset's default tolerance between a frame's timestamp and the video's

DEFAULT_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
JOINT_NAMES = list(layout.ROBOT_JOINT_COLUMNS)


@dataclass
class EpisodeInput:
    """One demo to export. trajectory: unified schema (schema.UNIFIED_TRAJECTORY_COLUMNS), one row per
    frame 0..T-1; cameras: camera name -> camera folder (video.mp4 or frames/) or a video file."""

    demo_id: str
    embodiment: str
    trajectory: pd.DataFrame
    cameras: Mapping[str, Path]
    joint_pos: Optional[np.ndarray] = None  # (T, 7) Panda arm joints, robot demos
    meta: dict = field(default_factory=dict)  # the raw meta.json (kept per episode for import)


@dataclass(frozen=True)
class ExportConfig:
    vcodec: str = "libsvtav1"
    crf: int = 30
    gop: int = 2
    pix_fmt: str = "yuv420p"
    robot_type: str = "panda"
    task_description: Optional[str] = None  # the task string; default: the task name
    image_stats_stride: int = 4  # pixel stride for the per-channel image statistics
    overwrite: bool = False


@dataclass
class ExportSummary:
    path: Path
    episodes: int
    frames: int
    seconds: float
    sizes: dict[str, int]  # relative file path -> bytes

    @property
    def total_bytes(self) -> int:
        return sum(self.sizes.values())


# --- Statistics (LeRobot's keys: min, max, mean, std, count, q01 ... q99) -------------------------

def feature_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """(N, d) values -> per-dimension stats, ignoring NaN (all-NaN dimensions give NaN)."""
    x = np.asarray(values, dtype=np.float64).reshape(len(values), -1)
    with np.errstate(invalid="ignore"), _quiet_nan_warnings():
        out = {"min": np.nanmin(x, axis=0), "max": np.nanmax(x, axis=0), "mean": np.nanmean(x, axis=0),
               "std": np.nanstd(x, axis=0), "count": np.array([len(x)])}
        for q in QUANTILES:
            out[f"q{int(round(q * 100)):02d}"] = np.nanquantile(x, q, axis=0)
    return out


class _quiet_nan_warnings:
    def __enter__(self):
        self._ctx = warnings.catch_warnings()
        self._ctx.__enter__()
        warnings.simplefilter("ignore", RuntimeWarning)

    def __exit__(self, *exc):
        return self._ctx.__exit__(*exc)


def image_stats(frames: np.ndarray, stride: int) -> dict[str, np.ndarray]:
    """(T, H, W, 3) uint8 -> per-channel stats in [0, 1] with LeRobot's (3, 1, 1) shape."""
    pixels = frames[:, ::stride, ::stride].reshape(-1, 3).astype(np.float64) / 255.0
    stats = feature_stats(pixels)
    return {k: v if k == "count" else v.reshape(3, 1, 1) for k, v in stats.items()}


def _jsonable(stats: dict[str, np.ndarray]) -> dict[str, Any]:
    return {k: np.asarray(v).tolist() for k, v in stats.items()}


# --- Video ----------------------------------------------------------------------------------------

def iter_source_frames(source: Path, *, demo: str, num_frames: int) -> Iterator[np.ndarray]:
    """RGB frames of a camera folder (video.mp4 or frames/) or of a video file."""
    source = Path(source)
    if source.is_dir():
        for _, frame in iter_frames(source, demo=demo, num_frames=num_frames):
            yield frame
        return
    if not source.is_file():
        raise DataError("video is missing", path=source, demo=demo, field="video")
    count = 0
    for frame in decode_video(source):
        if count == num_frames:
            return
        yield frame.to_ndarray(format="rgb24")
        count += 1
    if count < num_frames:
        raise DataError(f"video has {count} frames, the trajectory {num_frames}", path=source, demo=demo,
                        field=f"frame {count}")


def decode_video(path: Path):
    """PyAV frames of the first video stream (each has .time in seconds)."""
    try:
        container = av.open(str(path))
    except Exception as exc:  # PyAV raises its own error family (av.error.*)
        raise DataError(f"cannot open video: {exc}", path=path, field="video") from exc
    with container:
        if not container.streams.video:
            raise DataError("file has no video stream", path=path, field="video")
        yield from container.decode(video=0)


class _VideoWriter:
    """One camera's mp4 for all episodes; frame n of the file has pts n (time n / fps)."""

    def __init__(self, path: Path, fps: int, config: ExportConfig):
        os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its banner to stderr unless told errors only
        self.path, self.fps, self.config = path, fps, config
        self.container = av.open(str(path), "w", format="mp4")
        options = {"g": str(config.gop), "crf": str(config.crf)}
        if config.vcodec == "libsvtav1":
            options["preset"] = "12"
        self.stream = self.container.add_stream(config.vcodec, rate=fps, options=options)
        self.stream.pix_fmt = config.pix_fmt
        self.size: Optional[tuple[int, int]] = None
        self.frames = 0

    def add(self, rgb: np.ndarray, *, demo: str, camera: str) -> None:
        h, w = rgb.shape[:2]
        if self.size is None:
            if h % 2 or w % 2:
                raise DataError(f"frame size {w}x{h} must be even for {self.config.pix_fmt}", demo=demo,
                                field=f"cameras.{camera}")
            self.stream.width, self.stream.height = w, h
            self.size = (w, h)
        elif (w, h) != self.size:
            raise DataError(f"frame is {w}x{h}, earlier episodes {self.size[0]}x{self.size[1]}", demo=demo,
                            field=f"cameras.{camera}")
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
        frame.pts = self.frames
        frame.time_base = Fraction(1, self.fps)
        for packet in self.stream.encode(frame):
            self.container.mux(packet)
        self.frames += 1

    def close(self) -> None:
        for packet in self.stream.encode():
            self.container.mux(packet)
        self.container.close()


def video_info(path: Path) -> dict[str, Any]:
    """The `info` block LeRobot stores per video feature, read from the written file."""
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        return {"video.height": stream.height, "video.width": stream.width,
                "video.codec": stream.codec_context.codec.canonical_name, "video.pix_fmt": stream.pix_fmt,
                "video.is_depth_map": False, "video.fps": int(stream.base_rate), "video.channels": 3,
                "has_audio": bool(container.streams.audio)}


# --- Export ---------------------------------------------------------------------------------------

def _episode_arrays(ep: EpisodeInput, fps: int, kstar: Mapping[tuple[str, int], int]) -> dict[str, np.ndarray]:
    traj = ep.trajectory.sort_values("frame").reset_index(drop=True)
    for col in [*Q_COLUMNS, GRIPPER_WIDTH, "frame"]:
        if col not in traj.columns:
            raise DataError("column is missing from the unified trajectory", demo=ep.demo_id, field=col)
    T = len(traj)
    if T == 0:
        raise DataError("trajectory is empty", demo=ep.demo_id, field="frame")
    if not np.array_equal(traj["frame"].to_numpy(), np.arange(T)):
        raise DataError("trajectory frames must be 0..T-1 without gaps", demo=ep.demo_id, field="frame")
    q = traj[Q_COLUMNS].to_numpy(np.float64)
    action = np.concatenate([q[1:], q[-1:]], axis=0)  # a_t = q_{t+1}; the last step holds
    joints = np.full((T, 7), np.nan)
    if ep.joint_pos is not None:
        joints = np.asarray(ep.joint_pos, dtype=np.float64)
        if joints.shape != (T, 7):
            raise DataError(f"joint_pos has shape {joints.shape}, expected ({T}, 7)", demo=ep.demo_id,
                            field=JOINT_POS)
    frames = np.arange(T, dtype=np.int64)
    if ep.embodiment == "robot":
        ks = np.zeros(T, np.int64)  # robot chunks are used at every noise level
    else:
        ks = np.array([kstar.get((ep.demo_id, int(f)), KSTAR_NONE) for f in frames], np.int64)
    return {"frame_index": frames, "timestamp": (frames / fps).astype(np.float32), STATE: q, ACTION: action,
            WIDTH: traj[[GRIPPER_WIDTH]].to_numpy(np.float64), JOINT_POS: joints, "kstar": ks,
            "valid": np.isfinite(q).all(axis=1) & np.isfinite(action).all(axis=1)}


def _features(cameras: Sequence[str], sizes: Mapping[str, tuple[int, int]], infos: Mapping[str, dict]) -> dict:
    feats: dict[str, dict] = {
        STATE: {"dtype": "float32", "shape": [len(Q_COLUMNS)], "names": list(Q_COLUMNS)},
        ACTION: {"dtype": "float32", "shape": [len(Q_COLUMNS)], "names": list(Q_COLUMNS)},
        WIDTH: {"dtype": "float32", "shape": [1], "names": [GRIPPER_WIDTH]},
        JOINT_POS: {"dtype": "float32", "shape": [7], "names": JOINT_NAMES},
        "embodiment": {"dtype": "string", "shape": [1], "names": None},
        "demo_id": {"dtype": "string", "shape": [1], "names": None},
        "kstar": {"dtype": "int64", "shape": [1], "names": None},
        "valid": {"dtype": "bool", "shape": [1], "names": None},
    }
    for cam in cameras:
        w, h = sizes[cam]
        feats[IMAGE_PREFIX + cam] = {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
                                     "info": infos[cam]}
    feats.update(DEFAULT_FEATURES)
    return feats


def _common_fps(episodes: Sequence[EpisodeInput]) -> int:
    rates = {float(ep.meta.get("fps", 0) or 0) for ep in episodes}
    if len(rates) != 1:
        raise DataError(f"episodes have different fps {sorted(rates)}; a LeRobot dataset has one", field="fps")
    fps = rates.pop()
    if not fps > 0 or abs(fps - round(fps)) > 1e-9:
        raise DataError(f"fps {fps} is not a positive integer (LeRobot stores an integer fps)", field="fps")
    return int(round(fps))


def export_lerobot(episodes: Sequence[EpisodeInput], out_dir: str | Path, *, task: str,
                   kstar: Optional[Mapping[tuple[str, int], int]] = None,
                   config: ExportConfig = ExportConfig()) -> ExportSummary:
    """Write `episodes` (robot first, then human, in the given order) as one LeRobot v3.0 dataset.

    The dataset is built in a temp folder next to `out_dir` and renamed into place at the end.
    """
    start = time.perf_counter()
    if not episodes:
        raise DataError("nothing to export: no episodes", field="episodes")
    kstar = kstar or {}
    out_dir = Path(out_dir)
    if out_dir.exists() and any(out_dir.iterdir()) and not config.overwrite:
        raise DataError("output folder exists and is not empty (use overwrite)", path=out_dir)
    fps = _common_fps(episodes)
    cameras = list(episodes[0].cameras)
    for ep in episodes:
        check_name(ep.demo_id, field="demo_id")
        if ep.embodiment not in layout.EMBODIMENTS:
            raise DataError(f"unknown embodiment {ep.embodiment!r}", demo=ep.demo_id, field="embodiment")
        if list(ep.cameras) != cameras:
            raise DataError(f"cameras {list(ep.cameras)} differ from the first episode's {cameras}",
                            demo=ep.demo_id, field="cameras")
    for cam in cameras:
        check_name(cam, field="cameras")
    task_string = config.task_description or task
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", suffix=".tmp", dir=out_dir.parent))
    try:
        arrays = [_episode_arrays(ep, fps, kstar) for ep in episodes]
        video_meta, infos, sizes, img_stats = _write_videos(tmp, episodes, arrays, cameras, fps, config)
        data = _data_table(episodes, arrays)
        _write_parquet(tmp / DATA_PATH.format(chunk_index=0, file_index=0), data)
        features = _features(cameras, sizes, infos)
        ep_table, stats = _episodes_and_stats(episodes, arrays, data, features, video_meta, img_stats, task_string)
        _write_parquet(tmp / EPISODES_PATH.format(chunk_index=0, file_index=0), ep_table)
        tasks = pd.DataFrame({"task_index": [0]}, index=pd.Index([task_string]))
        _write_parquet(tmp / TASKS_PATH, pa.Table.from_pandas(tasks, preserve_index=True))
        atomic.write_json(tmp / STATS_PATH, stats)
        info = {"codebase_version": CODEBASE_VERSION, "robot_type": config.robot_type,
                "total_episodes": len(episodes), "total_frames": int(data.num_rows), "total_tasks": 1,
                "chunks_size": CHUNKS_SIZE, "data_files_size_in_mb": DATA_FILE_MB,
                "video_files_size_in_mb": VIDEO_FILE_MB, "fps": fps, "splits": {"train": f"0:{len(episodes)}"},
                "data_path": DATA_PATH, "video_path": VIDEO_PATH if cameras else None, "features": features}
        atomic.write_json(tmp / INFO_PATH, info)
        if out_dir.exists():
            shutil.rmtree(out_dir)
        os.replace(tmp, out_dir)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    sizes_on_disk = {str(p.relative_to(out_dir)): p.stat().st_size for p in sorted(out_dir.rglob("*")) if p.is_file()}
    return ExportSummary(out_dir, len(episodes), int(data.num_rows), time.perf_counter() - start, sizes_on_disk)


def _write_parquet(path: Path, table: pa.Table) -> None:
    with atomic.atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="snappy")


def _write_videos(root: Path, episodes, arrays, cameras, fps: int, config: ExportConfig):
    """Encode every camera; returns per-episode {videos/<key>/...} columns, infos, sizes, image stats."""
    video_meta = [dict() for _ in episodes]
    infos, sizes, img_stats = {}, {}, [dict() for _ in episodes]
    for cam in cameras:
        key = IMAGE_PREFIX + cam
        path = root / VIDEO_PATH.format(video_key=key, chunk_index=0, file_index=0)
        path.parent.mkdir(parents=True, exist_ok=True)
        writer = _VideoWriter(path, fps, config)
        try:
            for i, (ep, arr) in enumerate(zip(episodes, arrays)):
                T = len(arr["frame_index"])
                first = writer.frames
                frames = []
                for rgb in iter_source_frames(Path(ep.cameras[cam]), demo=ep.demo_id, num_frames=T):
                    writer.add(rgb, demo=ep.demo_id, camera=cam)
                    frames.append(rgb)
                img_stats[i][key] = image_stats(np.stack(frames), config.image_stats_stride)
                video_meta[i].update({f"videos/{key}/chunk_index": 0, f"videos/{key}/file_index": 0,
                                      f"videos/{key}/from_timestamp": first / fps,
                                      f"videos/{key}/to_timestamp": writer.frames / fps})
        finally:
            writer.close()
        infos[cam], sizes[cam] = video_info(path), writer.size
    return video_meta, infos, sizes, img_stats


def _fixed_list(values: np.ndarray) -> pa.Array:
    values = np.ascontiguousarray(values, dtype=np.float32)
    return pa.FixedSizeListArray.from_arrays(pa.array(values.ravel(), pa.float32()), values.shape[1])


def _data_table(episodes, arrays) -> pa.Table:
    lengths = [len(a["frame_index"]) for a in arrays]
    cat = lambda key: np.concatenate([a[key] for a in arrays])
    total = int(sum(lengths))
    columns = {
        STATE: _fixed_list(cat(STATE)), ACTION: _fixed_list(cat(ACTION)),
        WIDTH: pa.array(cat(WIDTH)[:, 0].astype(np.float32)), JOINT_POS: _fixed_list(cat(JOINT_POS)),
        "embodiment": pa.array(np.repeat([ep.embodiment for ep in episodes], lengths).tolist(), pa.string()),
        "demo_id": pa.array(np.repeat([ep.demo_id for ep in episodes], lengths).tolist(), pa.string()),
        "kstar": pa.array(cat("kstar"), pa.int64()), "valid": pa.array(cat("valid"), pa.bool_()),
        "timestamp": pa.array(cat("timestamp"), pa.float32()),
        "frame_index": pa.array(cat("frame_index"), pa.int64()),
        "episode_index": pa.array(np.repeat(np.arange(len(episodes)), lengths).astype(np.int64)),
        "index": pa.array(np.arange(total, dtype=np.int64)),
        "task_index": pa.array(np.zeros(total, np.int64)),
    }
    return pa.table(columns)


def _column_values(table: pa.Table, key: str, rows: slice) -> np.ndarray:
    col = table.column(key).slice(rows.start, rows.stop - rows.start).combine_chunks()
    if pa.types.is_fixed_size_list(col.type):
        return col.flatten().to_numpy(zero_copy_only=False).reshape(len(col), col.type.list_size)
    return col.to_numpy(zero_copy_only=False).astype(np.float64).reshape(-1, 1)


def _episodes_and_stats(episodes, arrays, data: pa.Table, features, video_meta, img_stats, task_string):
    numeric = [k for k, f in features.items() if f["dtype"] not in ("string", "video")]
    rows, offset = [], 0
    for i, (ep, arr) in enumerate(zip(episodes, arrays)):
        T = len(arr["frame_index"])
        row: dict[str, Any] = {"episode_index": i, "tasks": [task_string], "length": T,
                               "data/chunk_index": 0, "data/file_index": 0,
                               "dataset_from_index": offset, "dataset_to_index": offset + T}
        row.update(video_meta[i])
        stats = {k: feature_stats(_column_values(data, k, slice(offset, offset + T))) for k in numeric}
        stats.update(img_stats[i])
        for key in features:
            for name, value in stats.get(key, {}).items():
                row[f"stats/{key}/{name}"] = np.asarray(value).tolist()
        row["meta/episodes/chunk_index"], row["meta/episodes/file_index"] = 0, 0
        row[META_COLUMN] = json.dumps({**ep.meta, "demo_id": ep.demo_id, "embodiment": ep.embodiment},
                                      default=atomic.json_default)
        rows.append(row)
        offset += T
    total = {k: _jsonable(feature_stats(_column_values(data, k, slice(0, data.num_rows)))) for k in numeric}
    for key in (k for k, f in features.items() if f["dtype"] == "video"):
        total[key] = _aggregate_image_stats([s[key] for s in img_stats])
    return pa.Table.from_pylist(rows), total


def _aggregate_image_stats(parts: list[dict[str, np.ndarray]]) -> dict[str, Any]:
    """Count-weighted mean/std, min/max over episodes; quantiles as count-weighted means (as LeRobot does)."""
    counts = np.array([float(p["count"][0]) for p in parts])
    w = (counts / counts.sum())[:, None, None, None]
    mean = np.sum(w * np.stack([p["mean"] for p in parts]), axis=0)
    second = np.sum(w * np.stack([p["std"] ** 2 + p["mean"] ** 2 for p in parts]), axis=0)
    out = {"min": np.min(np.stack([p["min"] for p in parts]), axis=0),
           "max": np.max(np.stack([p["max"] for p in parts]), axis=0),
           "mean": mean, "std": np.sqrt(np.maximum(second - mean ** 2, 0.0)), "count": np.array([int(counts.sum())])}
    for q in QUANTILES:
        name = f"q{int(round(q * 100)):02d}"
        out[name] = np.sum(w * np.stack([p[name] for p in parts]), axis=0)
    return _jsonable(out)


# --- Reader ---------------------------------------------------------------------------------------

class LeRobotDatasetFiles:
    """A LeRobot v3.0 dataset on disk, read with pyarrow and PyAV (no torch)."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        info_path = self.root / INFO_PATH
        if not info_path.is_file():
            raise DataError("not a LeRobot dataset: meta/info.json is missing", path=info_path)
        try:
            self.info = json.loads(info_path.read_text())
        except json.JSONDecodeError as exc:
            raise DataError(f"invalid JSON: {exc}", path=info_path) from exc
        version = self.info.get("codebase_version")
        if version != CODEBASE_VERSION:
            raise DataError(f"codebase_version {version!r} is not {CODEBASE_VERSION}", path=info_path,
                            field="codebase_version")
        for key in ("fps", "features", "data_path"):
            if key not in self.info:
                raise DataError("required field is missing", path=info_path, field=key)
        self.features: dict[str, dict] = self.info["features"]
        self.fps = int(self.info["fps"])
        self.episodes = self._read_all(self.root / "meta/episodes", "episodes")
        self.data = self._read_all(self.root / "data", "data")
        tasks_path = self.root / TASKS_PATH
        if not tasks_path.is_file():
            raise DataError("file is missing", path=tasks_path, field="tasks")
        tasks = pd.read_parquet(tasks_path)
        self.tasks = {int(i): str(t) for t, i in zip(tasks.index, tasks["task_index"])}
        for col in ("episode_index", "length", "dataset_from_index", "dataset_to_index"):
            if col not in self.episodes.columns:
                raise DataError("required column is missing", path=self.root / "meta/episodes", field=col)

    def _read_all(self, folder: Path, what: str) -> pd.DataFrame:
        files = sorted(folder.glob("chunk-*/file-*.parquet"))
        if not files:
            raise DataError(f"no {what} parquet files", path=folder, field=what)
        try:
            return pd.concat([pd.read_parquet(f) for f in files], ignore_index=True)
        except Exception as exc:  # pyarrow raises several types for corrupt files
            raise DataError(f"unreadable Parquet: {exc}", path=folder, field=what) from exc

    @property
    def video_keys(self) -> list[str]:
        return [k for k, f in self.features.items() if f.get("dtype") == "video"]

    def episode(self, episode_index: int) -> pd.Series:
        match = self.episodes[self.episodes["episode_index"] == episode_index]
        if match.empty:
            raise DataError(f"episode {episode_index} is not in meta/episodes", path=self.root, field="episode_index")
        return match.iloc[0]

    def episode_rows(self, episode_index: int) -> pd.DataFrame:
        ep = self.episode(episode_index)
        rows = self.data[(self.data["index"] >= ep["dataset_from_index"]) & (self.data["index"] < ep["dataset_to_index"])]
        return rows.sort_values("frame_index").reset_index(drop=True)

    def require(self, key: str, name: Optional[str] = None) -> None:
        """DataError naming the feature (or `feature:name` entry) when it is missing."""
        if key not in self.features or key not in self.data.columns and self.features[key].get("dtype") != "video":
            raise DataError("feature is missing from the dataset", path=self.root / INFO_PATH, field=key)
        if name is not None and name not in (self.features[key].get("names") or []):
            raise DataError(f"feature {key} has no entry named {name!r}", path=self.root / INFO_PATH,
                            field=f"{key}:{name}")

    def values(self, rows: pd.DataFrame, key: str, name: Optional[str] = None) -> np.ndarray:
        """(T, d) float64 of a numeric feature, or (T,) of one named entry."""
        self.require(key, name)
        arr = np.stack([np.atleast_1d(np.asarray(v, dtype=np.float64)) for v in rows[key]])
        if name is not None:
            return arr[:, list(self.features[key]["names"]).index(name)]
        return arr

    def video_path(self, episode: pd.Series, key: str) -> Path:
        template = self.info.get("video_path") or VIDEO_PATH
        chunk = int(episode[f"videos/{key}/chunk_index"])
        file = int(episode[f"videos/{key}/file_index"])
        path = self.root / template.format(video_key=key, chunk_index=chunk, file_index=file)
        if not str(path.resolve()).startswith(str(self.root.resolve())):
            raise DataError("video path escapes the dataset", path=path, field=key)
        return path

    def episode_frames(self, episode_index: int, key: str) -> np.ndarray:
        """(T, H, W, 3) uint8 frames of one episode, matched by timestamp like LeRobotDataset."""
        self.require(key)
        ep = self.episode(episode_index)
        for col in (f"videos/{key}/from_timestamp", f"videos/{key}/chunk_index"):
            if col not in ep.index:
                raise DataError("required column is missing", path=self.root / "meta/episodes", field=col)
        wanted = float(ep[f"videos/{key}/from_timestamp"]) + self.episode_rows(episode_index)["timestamp"].to_numpy(float)
        path = self.video_path(ep, key)
        out: list[Optional[np.ndarray]] = [None] * len(wanted)
        last = wanted.max() + VIDEO_TOLERANCE_S
        for frame in decode_video(path):
            t = float(frame.time)
            if t > last:
                break
            hit = np.flatnonzero(np.abs(wanted - t) < VIDEO_TOLERANCE_S)
            if len(hit):
                rgb = frame.to_ndarray(format="rgb24")
                for h in hit:
                    out[h] = rgb
        missing = [i for i, f in enumerate(out) if f is None]
        if missing:
            raise DataError(f"no video frame within {VIDEO_TOLERANCE_S}s of timestamp {wanted[missing[0]]:.4f}",
                            path=path, field=f"{key} frame {missing[0]}")
        return np.stack(out)


# --- Import ---------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ImportSpec:
    """Where the raw robot episode's columns come from: `feature` or `feature:entry name`."""

    joints: str = JOINT_POS  # 7 arm joint positions
    gripper_width: str = WIDTH
    gripper_closed: str = f"{STATE}:{GRIPPER}"  # > 0.5 = closed
    calibration: Optional[str] = None  # session name when the dataset does not record one
    task: Optional[str] = None  # task name when the task string is not a safe name
    video_form: str = "mp4"  # raw camera video: "mp4" (mp4v, like the simulator) or "png" (frames/)
    overwrite: bool = False


@dataclass
class ImportSummary:
    imported: list[str]
    skipped: dict[str, str]  # demo or episode -> reason
    seconds: float


def _split(ref: str) -> tuple[str, Optional[str]]:
    key, _, name = ref.partition(":")
    return key, name or None


def _panda_episodes(ds: LeRobotDatasetFiles) -> list[int]:
    """Episodes recorded on a Panda: the `embodiment` column says robot, or the dataset's robot_type does."""
    if "embodiment" in ds.data.columns:
        robot = ds.data[ds.data["embodiment"] == "robot"]["episode_index"].unique()
        return sorted(int(e) for e in robot)
    robot_type = str(ds.info.get("robot_type") or "").lower()
    if "panda" in robot_type or "franka" in robot_type:
        return sorted(int(e) for e in ds.episodes["episode_index"])
    raise DataError(f"robot_type {ds.info.get('robot_type')!r} is not a Franka Panda and frames carry no "
                    "embodiment column", path=ds.root / INFO_PATH, field="robot_type")


def import_lerobot(dataset_dir: str | Path, out_raw: str | Path, spec: ImportSpec = ImportSpec()) -> ImportSummary:
    """Panda episodes of a LeRobot v3.0 dataset -> robot demos in `out_raw` (docs/data-format.md).

    A missing feature raises DataError naming it (before anything is written); a failing episode is
    reported in `skipped` and the others go on.
    """
    start = time.perf_counter()
    ds = LeRobotDatasetFiles(dataset_dir)
    for ref in (spec.joints, spec.gripper_width, spec.gripper_closed):
        ds.require(*_split(ref))
    cameras = [k[len(IMAGE_PREFIX):] for k in ds.video_keys if k.startswith(IMAGE_PREFIX)]
    if len(cameras) < 2:
        raise DataError(f"need at least two camera videos, found {len(cameras)}", path=ds.root / INFO_PATH,
                        field=f"{IMAGE_PREFIX}*")
    for cam in cameras:
        check_name(cam, field="cameras", path=ds.root / INFO_PATH)
    state_names = ds.features.get(STATE, {}).get("names") or []
    has_pose = all(n in state_names for n in [*EE_POS, *EE_ROTVEC])
    imported, skipped = [], {}
    for index in _panda_episodes(ds):
        label = f"episode {index}"
        try:
            demo = _import_episode(ds, index, Path(out_raw), cameras, spec, has_pose)
            imported.append(demo)
        except DataError as exc:
            skipped[label] = str(exc)
    return ImportSummary(imported, skipped, time.perf_counter() - start)


def _episode_meta(ds: LeRobotDatasetFiles, ep: pd.Series, rows: pd.DataFrame, index: int) -> dict:
    stored: dict = {}
    if META_COLUMN in ep.index and isinstance(ep[META_COLUMN], str):
        try:
            stored = json.loads(ep[META_COLUMN])
        except json.JSONDecodeError:
            stored = {}
    if "demo_id" in rows.columns:
        demo = str(rows["demo_id"].iloc[0])
    else:
        demo = f"{check_name(ds.root.name, field='dataset')}-episode-{index:06d}"
    return {"stored": stored, "demo": check_name(demo, field="demo_id")}


def _import_episode(ds: LeRobotDatasetFiles, index: int, out_raw: Path, cameras: list[str], spec: ImportSpec,
                    has_pose: bool) -> str:
    ep = ds.episode(index)
    rows = ds.episode_rows(index)
    found = _episode_meta(ds, ep, rows, index)
    demo, stored = found["demo"], found["stored"]
    task_string = ds.tasks.get(int(rows["task_index"].iloc[0]), "")
    task = spec.task or stored.get("task") or task_string
    task = check_name(task, field="task", demo=demo)
    calibration = spec.calibration or stored.get("calibration")
    if not calibration:
        raise DataError("the dataset records no calibration session; name one", demo=demo, field="calibration")
    check_name(calibration, field="calibration", demo=demo)
    folder = layout.demo_dir(out_raw, "robot", demo)
    if (folder / "meta.json").exists() and not spec.overwrite:
        raise DataError("demo already exists in the raw tree (use overwrite)", path=folder, demo=demo)
    T = len(rows)
    joints = ds.values(rows, *_split(spec.joints))
    if joints.ndim != 2 or joints.shape[1] < 7:
        raise DataError(f"joint feature has {joints.shape[-1]} entries, need 7", demo=demo, field=spec.joints)
    episode = pd.DataFrame({"frame": np.arange(T, dtype=np.int32),
                            "timestamp": rows["timestamp"].to_numpy(np.float64)})
    for i, col in enumerate(layout.ROBOT_JOINT_COLUMNS):
        episode[col] = joints[:, i]
    width = ds.values(rows, *_split(spec.gripper_width))
    episode["gripper_width"] = width.reshape(T, -1)[:, 0]
    closed = ds.values(rows, *_split(spec.gripper_closed))
    episode["gripper_command"] = (closed.reshape(T, -1)[:, 0] > 0.5).astype(np.int8)
    if has_pose:
        state = ds.values(rows, STATE)
        names = list(ds.features[STATE]["names"])
        pos = state[:, [names.index(n) for n in EE_POS]]
        rotvec = state[:, [names.index(n) for n in EE_ROTVEC]]
        xyzw = Rotation.from_rotvec(rotvec).as_quat()
        for i, col in enumerate(EE_POS):
            episode[col] = pos[:, i]
        for i, col in enumerate(("ee_quat_w", "ee_quat_x", "ee_quat_y", "ee_quat_z")):
            episode[col] = xyzw[:, (3, 0, 1, 2)[i]]
    values = episode[layout.ROBOT_EPISODE_COLUMNS].to_numpy(float)
    if not np.isfinite(values).all():
        bad = layout.ROBOT_EPISODE_COLUMNS[int((~np.isfinite(values)).any(axis=0).argmax())]
        raise DataError("non-finite values", demo=demo, field=bad)
    frames = {cam: ds.episode_frames(index, IMAGE_PREFIX + cam) for cam in cameras}
    for cam, video in frames.items():
        _write_camera(folder / check_name(cam, field="cameras"), video, ds.fps, spec.video_form, demo)
    atomic.write_parquet(folder / "episode.parquet", episode)
    meta = {k: v for k, v in stored.items() if k not in ("format_version",)}
    meta.update({"demo_id": demo, "embodiment": "robot", "task": task, "calibration": calibration,
                 "cameras": cameras, "fps": float(ds.fps), "num_frames": T})
    meta.pop("hand", None)
    meta.setdefault("robot", {"urdf": "example-robot-data:panda", "ee_frame": "panda_hand_tcp"})
    layout.write_meta(out_raw, meta)  # written last: marks the demo complete
    return demo


def _write_camera(folder: Path, frames: np.ndarray, fps: int, form: str, demo: str) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    if form == "png":
        for i, rgb in enumerate(frames):
            ok, png = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            if not ok:
                raise DataError("PNG encoding failed", path=folder, demo=demo, field=f"frame {i}")
            atomic.write_bytes(folder / "frames" / f"{i:06d}.png", png.tobytes())
        return
    if form != "mp4":
        raise ValueError(f"unknown video form {form!r} (mp4 or png)")
    h, w = frames.shape[1:3]
    with atomic.atomic_path(folder / "video.mp4") as tmp:
        tmp_mp4 = tmp.with_suffix(".mp4")
        writer = cv2.VideoWriter(str(tmp_mp4), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (w, h))
        for rgb in frames:
            writer.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        writer.release()
        os.replace(tmp_mp4, tmp)
