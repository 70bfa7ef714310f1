"""Frames of one demo camera: `<camera>/video.mp4` or `<camera>/frames/%06d.png` (docs/data-format.md)."""

from __future__ import annotations

from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from pipeline.errors import DataError


def camera_source(camera_path: Path, *, demo: str | None = None) -> Path:
    """The video file or frame folder of a camera directory."""
    video = camera_path / "video.mp4"
    if video.is_file():
        return video
    frames = camera_path / "frames"
    if frames.is_dir():
        return frames
    raise DataError("no video.mp4 or frames/ folder", path=camera_path, demo=demo, field="video")


def iter_frames(camera_path: Path, *, demo: str | None = None, num_frames: int | None = None,
                size: tuple[int, int] | None = None) -> Iterator[tuple[int, np.ndarray]]:
    """(frame index, RGB uint8 frame). Raises DataError naming demo and frame for missing/undecodable frames.

    num_frames: the count meta.json promises; fewer decodable frames is an error.
    size: (width, height) every frame must have.
    """
    source = camera_source(camera_path, demo=demo)
    if source.is_dir():
        yield from _iter_png(source, demo=demo, num_frames=num_frames, size=size)
        return
    cap = cv2.VideoCapture(str(source))
    if not cap.isOpened():
        raise DataError("cannot open video", path=source, demo=demo, field="frame 0")
    index = 0
    try:
        while num_frames is None or index < num_frames:
            ok, bgr = cap.read()
            if not ok or bgr is None:
                if num_frames is None and index > 0:
                    return
                raise DataError(f"frame {index} is missing or cannot be decoded", path=source, demo=demo,
                                field=f"frame {index}")
            _check_size(bgr, size, source, demo, index)
            yield index, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            index += 1
    finally:
        cap.release()


def _iter_png(folder: Path, *, demo, num_frames, size) -> Iterator[tuple[int, np.ndarray]]:
    index = 0
    while num_frames is None or index < num_frames:
        path = folder / f"{index:06d}.png"
        if not path.is_file():
            if num_frames is None and index > 0:
                return
            raise DataError(f"frame {index} is missing", path=path, demo=demo, field=f"frame {index}")
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise DataError(f"frame {index} cannot be decoded", path=path, demo=demo, field=f"frame {index}")
        _check_size(bgr, size, path, demo, index)
        yield index, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        index += 1


def _check_size(img: np.ndarray, size, path, demo, index) -> None:
    if size is not None and (img.shape[1], img.shape[0]) != tuple(size):
        raise DataError(f"frame {index} is {img.shape[1]}x{img.shape[0]}, expected {size[0]}x{size[1]}",
                        path=path, demo=demo, field=f"frame {index}")


def read_frames(camera_path: Path, *, demo: str | None = None, num_frames: int | None = None,
                size: tuple[int, int] | None = None) -> np.ndarray:
    """All frames as (T, H, W, 3) uint8 RGB."""
    frames = [f for _, f in iter_frames(camera_path, demo=demo, num_frames=num_frames, size=size)]
    return np.stack(frames)
