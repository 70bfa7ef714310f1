"""Per-demo storage: masked images as PNG bytes in Parquet, object keypoints as a Parquet table.

observations table (one row per demo x camera x frame): demo, camera, frame, png (binary),
    present_<object> (bool).
object-state table (one row per demo x frame): demo, frame, obj_<name>_{x,y,z} (base frame, gaps
    filled by linear interpolation / nearest value), obj_<name>_valid (bool: measured this frame).
Both join onto the unified trajectory on (demo, frame).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from pipeline.errors import DataError
from pipeline.io import atomic


def encode_png(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise DataError("PNG encoding failed", field="png")
    return buf.tobytes()


def decode_png(data: bytes, *, demo: str | None = None, frame: int | None = None) -> np.ndarray:
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise DataError(f"frame {frame}: PNG bytes cannot be decoded", demo=demo, field="png")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def observation_rows(demo: str, camera: str, images: np.ndarray, present: np.ndarray,
                     objects: tuple[str, ...]) -> pd.DataFrame:
    data = {"demo": demo, "camera": camera, "frame": np.arange(len(images), dtype=np.int32),
            "png": [encode_png(img) for img in images]}
    for i, name in enumerate(objects):
        data[f"present_{name}"] = np.asarray(present)[:, i].astype(bool)
    return pd.DataFrame(data)


def write_observations(path: str | Path, table: pd.DataFrame) -> Path:
    atomic.write_parquet(path, table)
    return Path(path)


def read_observations(path: str | Path, camera: str | None = None) -> dict[str, np.ndarray]:
    """{demo: (T, H, W, 3) uint8} for one camera (the first one if not given)."""
    path = Path(path)
    if not path.is_file():
        raise DataError("file is missing", path=path)
    table = pd.read_parquet(path)
    for col in ("demo", "camera", "frame", "png"):
        if col not in table.columns:
            raise DataError("required column is missing", path=path, field=col)
    camera = camera or str(sorted(table["camera"].unique())[0])
    out = {}
    for demo, part in table[table["camera"] == camera].groupby("demo", sort=True):
        part = part.sort_values("frame")
        if not (part["frame"].to_numpy() == np.arange(len(part))).all():
            raise DataError("frames are not 0..T-1", path=path, demo=str(demo), field="frame")
        out[str(demo)] = np.stack([decode_png(b, demo=str(demo), frame=int(f))
                                   for b, f in zip(part["png"], part["frame"])])
    return out


def object_state_table(demo: str, objects: tuple[str, ...], positions: np.ndarray, valid: np.ndarray
                       ) -> pd.DataFrame:
    """positions (T, n_objects, 3) with NaN where invalid -> gap-filled table keyed by demo+frame."""
    T = positions.shape[0]
    data: dict[str, object] = {"demo": demo, "frame": np.arange(T, dtype=np.int32)}
    for i, name in enumerate(objects):
        series = pd.DataFrame(positions[:, i], columns=list("xyz"))
        if valid[:, i].any():
            series = series.interpolate(limit_direction="both")
        for a in "xyz":
            data[f"obj_{name}_{a}"] = series[a].to_numpy()
        data[f"obj_{name}_valid"] = valid[:, i].astype(bool)
    return pd.DataFrame(data)
