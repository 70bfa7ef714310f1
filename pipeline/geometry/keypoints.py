"""HaMeR-style 2D keypoint ingestion: read, validate, normalize, synchronize cameras.

Input: `human/<demo>/<camera>/keypoints.jsonl` or `keypoints.parquet` (docs/data-format.md).
Output: the long table `pipeline.schema.KEYPOINT_COLUMNS`, one row per demo x camera x frame x joint,
where `frame` is the synchronized frame index on the reference (first) camera's timeline and
`timestamp` is the camera's own capture time.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.errors import DataError
from pipeline.io.layout import (INT32_MAX, DemoMeta, camera_dir, check_frame_indices, check_numeric_column, demo_dir,
                                 read_meta)
from pipeline.schema import KEYPOINT_COLUMNS, NUM_HAND_JOINTS

RAW_KEYPOINT_COLUMNS = ["frame", "timestamp", "hand", "is_right", "joint", "u", "v", "confidence"]


@dataclass(frozen=True)
class IngestConfig:
    sync_tolerance_s: float = 0.005  # median camera offset above this refuses the demo
    frame_tolerance_s: float | None = None  # per-frame match tolerance; default: half a frame period


@dataclass(frozen=True)
class CameraKeypoints:
    camera: str
    path: Path
    frames: np.ndarray  # (T,) every frame the file lists (JSONL: also frames without a hand)
    timestamps: np.ndarray  # (T,)
    table: pd.DataFrame  # RAW_KEYPOINT_COLUMNS rows of detected hands


def _fail(message: str, path: Path, demo: str | None, field: str) -> DataError:
    return DataError(message, path=path, demo=demo, field=field)


def read_keypoints_jsonl(path: str | Path, *, demo: str | None = None) -> pd.DataFrame:
    """JSON-lines form -> RAW_KEYPOINT_COLUMNS (frames without a hand carry joint = -1 placeholder rows)."""
    path = Path(path)
    rows_frame, rows_ts, rows_hand, rows_right, kps = [], [], [], [], []
    empty_frames, empty_ts = [], []
    prev: tuple[int, float] | None = None
    with open(path, "r") as fh:
        for line_no, line in enumerate(fh, start=1):
            if not line.strip():
                continue
            where = f"line {line_no}"
            try:
                rec = json.loads(line)
            except json.JSONDecodeError as exc:
                raise _fail(f"invalid JSON on {where}: {exc}", path, demo, "frame") from exc
            if not isinstance(rec, dict):
                raise _fail(f"{where} is not an object", path, demo, "frame")
            frame, ts, hands = rec.get("frame"), rec.get("timestamp"), rec.get("hands")
            if not isinstance(frame, int) or isinstance(frame, bool):
                raise _fail(f"{where}: frame must be an integer, got {frame!r:.60}", path, demo, "frame")
            if not 0 <= frame <= INT32_MAX:
                raise _fail(f"{where}: frame index {frame} outside 0..{INT32_MAX} (int32)", path, demo, "frame")
            if not isinstance(ts, (int, float)) or isinstance(ts, bool) or not np.isfinite(ts):
                raise _fail(f"{where}: timestamp must be a finite number, got {ts!r:.60}", path, demo, "timestamp")
            if prev is not None and frame == prev[0]:
                raise _fail(f"duplicate frame {frame} ({where})", path, demo, "frame")
            if prev is not None and frame < prev[0]:
                raise _fail(f"frame indices must strictly increase ({prev[0]} then {frame}, {where})", path,
                            demo, "frame")
            if prev is not None and ts <= prev[1]:
                raise _fail(f"timestamps must strictly increase (frame {frame}: {ts} after {prev[1]})", path,
                            demo, "timestamp")
            prev = (frame, float(ts))
            if not isinstance(hands, list):
                raise _fail(f"{where}: hands must be a list", path, demo, "hands")
            if len(hands) > 1:
                raise _fail(f"{where} (frame {frame}): {len(hands)} hands detected; demos are single-handed",
                            path, demo, "hands")
            if not hands:
                empty_frames.append(frame)
                empty_ts.append(float(ts))
                continue
            hand = hands[0]
            kp = hand.get("keypoints") if isinstance(hand, dict) else None
            if not isinstance(kp, list) or not all(isinstance(row, list) for row in kp):
                raise _fail(f"{where}: keypoints must be a list of [u, v, confidence] rows", path, demo,
                            "hands.keypoints")
            bad = [v for row in kp for v in row if not isinstance(v, (int, float)) or isinstance(v, bool)]
            if bad:
                raise _fail(f"{where} (frame {frame}): keypoint value {bad[0]!r:.60} is not a JSON number (strings, "
                            f"numeric ones too, are refused)", path, demo, "hands.keypoints")
            is_right = hand.get("is_right", True)
            if not isinstance(is_right, bool):
                raise _fail(f"{where} (frame {frame}): is_right must be true or false, got {is_right!r:.60}", path,
                            demo, "hands.is_right")
            arr = np.asarray(kp, dtype=np.float64)
            if arr.ndim != 2 or arr.shape[1] != 3:
                raise _fail(f"{where}: keypoints must be rows of [u, v, confidence]", path, demo, "hands.keypoints")
            if arr.shape[0] != NUM_HAND_JOINTS:
                raise _fail(f"{where} (frame {frame}): {arr.shape[0]} joints, expected {NUM_HAND_JOINTS}",
                            path, demo, "joint")
            rows_frame.append(frame)
            rows_ts.append(float(ts))
            rows_hand.append(0)
            rows_right.append(is_right)
            kps.append(arr)
    n = len(kps)
    kp_all = np.stack(kps) if n else np.zeros((0, NUM_HAND_JOINTS, 3))
    table = pd.DataFrame({
        "frame": np.repeat(np.asarray(rows_frame, dtype=np.int64), NUM_HAND_JOINTS),
        "timestamp": np.repeat(np.asarray(rows_ts, dtype=np.float64), NUM_HAND_JOINTS),
        "hand": np.zeros(n * NUM_HAND_JOINTS, dtype=np.int8),
        "is_right": np.repeat(np.asarray(rows_right, dtype=bool), NUM_HAND_JOINTS),
        "joint": np.tile(np.arange(NUM_HAND_JOINTS, dtype=np.int8), n),
        "u": kp_all[..., 0].ravel(), "v": kp_all[..., 1].ravel(), "confidence": kp_all[..., 2].ravel(),
    })
    table.attrs["empty_frames"] = (np.asarray(empty_frames, dtype=np.int64), np.asarray(empty_ts, dtype=float))
    return table


def read_keypoints_parquet(path: str | Path, *, demo: str | None = None) -> pd.DataFrame:
    path = Path(path)
    try:
        table = pd.read_parquet(path)
    except Exception as exc:  # pyarrow raises several types for corrupt files
        raise _fail(f"unreadable Parquet: {exc}", path, demo, "frame") from exc
    for col in RAW_KEYPOINT_COLUMNS:
        if col not in table.columns:
            raise _fail("required column is missing", path, demo, col)
    for col in ("frame", "hand", "joint"):
        check_numeric_column(table, col, path=path, demo=demo, integer=True)
    for col in ("timestamp", "u", "v", "confidence"):
        check_numeric_column(table, col, path=path, demo=demo)
    if not pd.api.types.is_bool_dtype(table["is_right"].dtype):
        raise _fail(f"is_right must be a boolean column, got {table['is_right'].dtype}", path, demo, "is_right")
    check_frame_indices(table["frame"].to_numpy(np.int64), path=path, demo=demo, num_frames=None, unique=False)
    dup = table.duplicated(["frame", "hand", "joint"])
    if dup.any():
        k = int(np.flatnonzero(dup.to_numpy())[0])
        raise _fail(f"duplicate frame {int(table['frame'].iloc[k])}: joint {int(table['joint'].iloc[k])} appears "
                    f"more than once", path, demo, "frame")
    hands = table.groupby("frame")["hand"].nunique()
    if (hands > 1).any() or (table["hand"] != 0).any():
        bad = int(hands.index[hands.argmax()]) if (hands > 1).any() else int(table.loc[table["hand"] != 0, "frame"].iloc[0])
        raise _fail(f"frame {bad}: more than one hand; demos are single-handed", path, demo, "hand")
    counts = table.groupby("frame")["joint"].agg(["count", "nunique"])
    bad = counts[(counts["count"] != NUM_HAND_JOINTS) | (counts["nunique"] != NUM_HAND_JOINTS)]
    if len(bad):
        raise _fail(f"frame {int(bad.index[0])}: {int(bad['count'].iloc[0])} joint rows, expected "
                    f"{NUM_HAND_JOINTS} distinct joints", path, demo, "joint")
    if not table["joint"].between(0, NUM_HAND_JOINTS - 1).all():
        raise _fail("joint index outside 0..20", path, demo, "joint")
    table = table[RAW_KEYPOINT_COLUMNS].sort_values(["frame", "joint"], kind="stable").reset_index(drop=True)
    table.attrs["empty_frames"] = (np.zeros(0, dtype=np.int64), np.zeros(0))
    return table


def _validate(table: pd.DataFrame, path: Path, demo: str | None, width: int, height: int,
              num_frames: int | None) -> tuple[np.ndarray, np.ndarray]:
    """Checks shared by both forms; returns every listed (frame, timestamp), sorted by file order."""
    for col in ("u", "v", "confidence", "timestamp"):
        values = table[col].to_numpy(dtype=np.float64)
        if not np.isfinite(values).all():
            first = int(table["frame"].to_numpy()[~np.isfinite(values)][0])
            raise _fail(f"frame {first}: non-finite {col}", path, demo, col)
    for col, limit in (("u", width), ("v", height)):
        values = table[col].to_numpy(dtype=np.float64)
        outside = (values < -0.5) | (values > limit - 0.5)
        if outside.any():
            k = int(np.argmax(outside))
            raise _fail(f"frame {int(table['frame'].iloc[k])}, joint {int(table['joint'].iloc[k])}: {col}="
                        f"{values[k]:.2f} outside the {width}x{height} image", path, demo, col)
    conf = table["confidence"].to_numpy(dtype=np.float64)
    if ((conf < 0) | (conf > 1)).any():
        k = int(np.argmax((conf < 0) | (conf > 1)))
        raise _fail(f"frame {int(table['frame'].iloc[k])}: confidence {conf[k]} outside [0, 1]", path, demo,
                    "confidence")
    per_frame = table.groupby("frame", sort=False)["timestamp"].agg(["first", "nunique"])
    if (per_frame["nunique"] > 1).any():
        raise _fail(f"frame {int(per_frame.index[per_frame['nunique'].argmax()])}: several timestamps", path,
                    demo, "timestamp")
    frames = per_frame.index.to_numpy(dtype=np.int64)
    stamps = per_frame["first"].to_numpy(dtype=np.float64)
    empty_f, empty_t = table.attrs.get("empty_frames", (np.zeros(0, np.int64), np.zeros(0)))
    if len(empty_f):
        frames = np.concatenate([frames, empty_f])
        stamps = np.concatenate([stamps, empty_t])
        order = np.argsort(frames, kind="stable")
        frames, stamps = frames[order], stamps[order]
    if len(frames) == 0:
        raise _fail("no frames: the keypoint file is empty", path, demo, "frame")
    if (np.diff(frames) <= 0).any():
        k = int(np.argmax(np.diff(frames) <= 0))
        raise _fail(f"frame indices must strictly increase ({frames[k]} then {frames[k + 1]})", path, demo, "frame")
    if (np.diff(stamps) <= 0).any():
        k = int(np.argmax(np.diff(stamps) <= 0))
        raise _fail(f"timestamps must strictly increase (frame {frames[k + 1]}: {stamps[k + 1]} after "
                    f"{stamps[k]})", path, demo, "timestamp")
    if frames[0] < 0 or (num_frames is not None and frames[-1] >= num_frames):
        raise _fail(f"frame index outside 0..{num_frames}", path, demo, "frame")
    return frames, stamps


def read_camera_keypoints(demo_path: Path, camera: str, *, demo: str | None, width: int, height: int,
                          num_frames: int | None = None) -> CameraKeypoints:
    """Read and validate one camera's keypoint file (JSONL preferred when both exist)."""
    folder = camera_dir(demo_path, camera, demo)
    jsonl, parquet = folder / "keypoints.jsonl", folder / "keypoints.parquet"
    if jsonl.is_file():
        path, table = jsonl, read_keypoints_jsonl(jsonl, demo=demo)
    elif parquet.is_file():
        path, table = parquet, read_keypoints_parquet(parquet, demo=demo)
    else:
        raise DataError(f"keypoint file is missing for camera {camera} (keypoints.jsonl or .parquet)",
                        path=jsonl, demo=demo, field=f"cameras.{camera}")
    frames, stamps = _validate(table, path, demo, width, height, num_frames)
    if table.empty:
        raise _fail("no hand detected in any frame", path, demo, "hands")
    return CameraKeypoints(camera, path, frames, stamps, table)


def synchronize(cameras: list[CameraKeypoints], *, demo: str | None, config: IngestConfig = IngestConfig()
                ) -> dict[str, np.ndarray]:
    """Map each camera's frame index to the reference camera's frame index by nearest timestamp.

    Returns {camera: (T, 2) int array of [camera frame, reference frame]} for matched frames.
    Raises DataError with the measured median offset when a camera's clock disagrees beyond tolerance.
    """
    ref = cameras[0]
    period = float(np.median(np.diff(ref.timestamps))) if len(ref.timestamps) > 1 else np.inf
    frame_tol = config.frame_tolerance_s if config.frame_tolerance_s is not None else period / 2
    out = {ref.camera: np.stack([ref.frames, ref.frames], axis=1)}
    for cam in cameras[1:]:
        idx = np.clip(np.searchsorted(ref.timestamps, cam.timestamps), 1, max(len(ref.timestamps) - 1, 1))
        lo = np.clip(idx - 1, 0, len(ref.timestamps) - 1)
        hi = np.clip(idx, 0, len(ref.timestamps) - 1)
        pick = np.where(np.abs(ref.timestamps[lo] - cam.timestamps) <= np.abs(ref.timestamps[hi] - cam.timestamps),
                        lo, hi)
        offset = cam.timestamps - ref.timestamps[pick]
        median = float(np.median(offset))
        if abs(median) > config.sync_tolerance_s:
            raise DataError(f"cameras {ref.camera} and {cam.camera} are not synchronized: median offset "
                            f"{median * 1000:.1f} ms exceeds {config.sync_tolerance_s * 1000:.1f} ms",
                            path=cam.path, demo=demo, field="timestamp")
        keep = np.abs(offset) <= frame_tol
        out[cam.camera] = np.stack([cam.frames[keep], ref.frames[pick[keep]]], axis=1)
    return out


def ingest_demo(raw_root: str | Path, demo_id: str, camera_sizes: dict[str, tuple[int, int]],
                config: IngestConfig = IngestConfig(), meta: DemoMeta | None = None) -> pd.DataFrame:
    """One human demo -> KEYPOINT_COLUMNS long table (synchronized frames only).

    `camera_sizes` maps camera name -> (width, height), e.g. from the calibration rig.
    """
    meta = meta or read_meta(raw_root, "human", demo_id)
    path = demo_dir(raw_root, "human", demo_id)
    per_cam = []
    for cam in meta.cameras:
        if cam not in camera_sizes:
            raise DataError(f"camera {cam} is not in the calibration rig", path=path / "meta.json", demo=demo_id,
                            field="cameras")
        w, h = camera_sizes[cam]
        per_cam.append(read_camera_keypoints(path, cam, demo=demo_id, width=w, height=h,
                                             num_frames=meta.num_frames))
    mapping = synchronize(per_cam, demo=demo_id, config=config)
    parts = []
    for ck in per_cam:
        pairs = mapping[ck.camera]
        lookup = pd.Series(pairs[:, 1], index=pairs[:, 0])
        t = ck.table[ck.table["frame"].isin(lookup.index)]
        parts.append(pd.DataFrame({
            "demo": demo_id, "camera": ck.camera,
            "frame": lookup.loc[t["frame"].to_numpy()].to_numpy().astype(np.int32),
            "timestamp": t["timestamp"].to_numpy(np.float64), "joint": t["joint"].to_numpy(np.int8),
            "u": t["u"].to_numpy(np.float32), "v": t["v"].to_numpy(np.float32),
            "confidence": t["confidence"].to_numpy(np.float32)}))
    return pd.concat(parts, ignore_index=True)[KEYPOINT_COLUMNS]
