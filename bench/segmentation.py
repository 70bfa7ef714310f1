"""Segmentation throughput: frames per second per camera, ColorSegmenter vs a simple baseline.

Baseline: one cv2.inRange box per object in HSV around the albedo's hue (no background classes, no
chroma restoration, no clean-up), the cheapest classical colour segmenter. Same frames, same run.

    .venv/bin/python bench/segmentation.py [--raw DIR] [--task push_plate] [--frames 40]

Without --raw, frames are rendered from the simulator (mp4v round trip).
"""

from __future__ import annotations

import argparse
import colorsys
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the test data builders

os.environ.setdefault("MUJOCO_GL", "egl")


class HsvBoxBaseline:
    def __init__(self, task: str, hue_tol: int = 10) -> None:
        from pipeline.sim.palette import task_palette

        self.boxes = []
        for obj in task_palette(task).objects:
            h, _, _ = colorsys.rgb_to_hsv(*obj.albedos[0])
            hue = int(round(h * 180)) % 180
            self.boxes.append(((max(hue - hue_tol, 0), 80, 60), (min(hue + hue_tol, 179), 255, 255)))

    def segment(self, rgb: np.ndarray) -> np.ndarray:
        hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
        return np.stack([cv2.inRange(hsv, lo, hi) > 0 for lo, hi in self.boxes])


def _frames(args) -> dict[str, list[np.ndarray]]:
    if args.raw:
        from pipeline.io import layout
        from pipeline.perception.video import read_frames

        for emb in layout.EMBODIMENTS:
            for demo in layout.list_demos(args.raw, emb):
                meta = layout.read_meta(args.raw, emb, demo)
                if meta.task == args.task:
                    ddir = layout.demo_dir(args.raw, emb, demo)
                    return {c: list(read_frames(ddir / c, demo=demo)[:args.frames]) for c in meta.cameras}
        raise SystemExit(f"no {args.task} demo under {args.raw}")
    from builders.synthetic_scenes import SceneRenderer

    renderer = SceneRenderer(args.task)
    rng = np.random.default_rng(0)
    out: dict[str, list[np.ndarray]] = {}
    for _ in range(4):
        scene = renderer.render(renderer.truth.task.sample_state(rng, "wide"))
        for cam, f in scene.frames.items():
            out.setdefault(cam, []).append(f)
    renderer.close()
    return {c: (fs * (args.frames // len(fs) + 1))[:args.frames] for c, fs in out.items()}


def _fps(fn, frames, repeats: int = 1) -> float:
    fn(frames[0])  # warm-up
    start = time.perf_counter()
    for _ in range(repeats):
        for f in frames:
            fn(f)
    return repeats * len(frames) / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--raw", type=Path, default=None)
    parser.add_argument("--task", default="push_plate")
    parser.add_argument("--frames", type=int, default=40)
    args = parser.parse_args()
    from pipeline.perception.segmentation import ColorSegmenter

    cv2.setNumThreads(1)
    frames = _frames(args)
    ours, baseline = ColorSegmenter.for_task(args.task), HsvBoxBaseline(args.task)
    h, w = next(iter(frames.values()))[0].shape[:2]
    print(f"task={args.task} frames/camera={args.frames} size={w}x{h} threads=1")
    print(f"{'camera':<8}{'ColorSegmenter fps':>20}{'HSV-box baseline fps':>22}{'ratio (ours/baseline)':>24}")
    for cam, fs in frames.items():
        a, b = _fps(ours.segment, fs), _fps(baseline.segment, fs)
        print(f"{cam:<8}{a:>20.1f}{b:>22.1f}{a / b:>24.3f}")


if __name__ == "__main__":
    main()
