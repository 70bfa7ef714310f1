"""CPU time of the segmenter's chroma restore against He et al.'s guided filter written out per chroma plane (the
code before the guide's statistics were shared), on frames of a raw tree's videos, in one process, ABBA order.

    PYTHONPATH=$PWD .venv/bin/python bench/chroma_restore.py --raw data/raw

Prints the host, ms of CPU per frame for each, their ratio, and whether every output is bit-identical.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import cv2
import numpy as np

from pipeline.perception.segmentation import restore_chroma
from stress_flaky import host


def guided_filter_one_plane(guide: np.ndarray, src: np.ndarray, radius: int, eps: float) -> np.ndarray:
    """He et al.'s guided filter of one plane with a grey guide, box filters, every statistic computed here."""
    k = (2 * radius + 1, 2 * radius + 1)
    mean_i, mean_p = cv2.boxFilter(guide, -1, k), cv2.boxFilter(src, -1, k)
    cov = cv2.boxFilter(guide * src, -1, k) - mean_i * mean_p
    var = cv2.boxFilter(guide * guide, -1, k) - mean_i * mean_i
    a = cov / (var + eps)
    b = mean_p - a * mean_i
    return cv2.boxFilter(a, -1, k) * guide + cv2.boxFilter(b, -1, k)


def restore_chroma_per_plane(rgb: np.ndarray, radius: int = 1, eps: float = 50.0) -> np.ndarray:
    """The reference: each chroma plane filtered on its own, the guide's statistics recomputed for each."""
    ycc = cv2.cvtColor(rgb, cv2.COLOR_RGB2YCrCb).astype(np.float32)
    for c in (1, 2):
        ycc[..., c] = guided_filter_one_plane(ycc[..., 0], ycc[..., c], radius, eps)
    return cv2.cvtColor(np.clip(ycc + 0.5, 0, 255).astype(np.uint8), cv2.COLOR_YCrCb2RGB)


def video_frames(raw: Path, videos: int, per_video: int) -> list[np.ndarray]:
    frames = []
    for path in sorted(raw.glob("*/*/cam*/video.mp4"))[:videos]:
        capture = cv2.VideoCapture(str(path))
        for _ in range(per_video):
            ok, bgr = capture.read()
            if not ok:
                break
            frames.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
        capture.release()
    return frames


def cpu_ms_per_frame(fn, frames: list[np.ndarray]) -> float:
    tic = time.process_time()
    for rgb in frames:
        fn(rgb)
    return (time.process_time() - tic) / len(frames) * 1e3


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--raw", type=Path, default=Path("data/raw"))
    parser.add_argument("--videos", type=int, default=8)
    parser.add_argument("--frames-per-video", type=int, default=6)
    parser.add_argument("--reps", type=int, default=4)
    args = parser.parse_args(argv)
    cv2.setNumThreads(1)
    frames = video_frames(args.raw, args.videos, args.frames_per_video)
    if not frames:
        raise SystemExit(f"no video frames under {args.raw} (expected <raw>/<kind>/<demo>/cam*/video.mp4)")
    identical = all(np.array_equal(restore_chroma(f), restore_chroma_per_plane(f)) for f in frames)
    shared, per_plane = [], []
    for rep in range(args.reps):
        order = [(shared, restore_chroma), (per_plane, restore_chroma_per_plane)]
        for times, fn in (order if rep % 2 == 0 else order[::-1]):
            times.append(cpu_ms_per_frame(fn, frames))
    print(f"host: {host()}; {len(frames)} frames of {frames[0].shape[1]}x{frames[0].shape[0]}, {args.reps} reps")
    print(f"  per-plane guided filter (reference): {statistics.median(per_plane):.2f} ms CPU per frame")
    print(f"  restore_chroma (shared guide statistics): {statistics.median(shared):.2f} ms CPU per frame")
    print(f"  ratio reference / restore_chroma: {statistics.median(p / s for p, s in zip(per_plane, shared)):.2f}x;"
          f" bit-identical on every frame: {identical}")


if __name__ == "__main__":
    main()
