"""Object-state accuracy and cost of the rollout perception at each render setting tried.

    PYTHONPATH=$PWD MUJOCO_GL=egl OMP_NUM_THREADS=1 .venv/bin/python bench/rollout_perception_accuracy.py \
        [--tasks push_plate,pan_on_plate --episodes 2 --stride 4]

Expert episodes from the bench's wide starts (seed 7) are run in the simulator; every --stride-th
frame is rendered at each setting (image scale x MSAA samples x the segmenter's chroma restoration),
segmented, and triangulated with the calibrated rig rescaled to the image (observe.rig_at_resolution).
Per setting: the error of each object's point against the truth (the palette's reference point on the
true body pose: median and p90, cm, over frames where it triangulates), the share of frames where it
triangulates, its distance to the default setting's estimate (640x480, MSAA 4, chroma restored:
what the rollouts use today), and the milliseconds per frame of render + segmentation + object state.
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402


def main() -> None:
    from pipeline.runtime.observer import rig_at_resolution
    from pipeline.eval.starts import initial_state
    from pipeline.geometry.rig import rig_from_json
    from pipeline.perception import ColorSegmenter, ColorSegmenterConfig, object_state, segment
    from pipeline.sim.palette import task_palette
    from pipeline.sim.episodes import run_robot_expert
    from pipeline.sim.generate import rig_truth
    from pipeline.sim.render import CameraRenderer
    from pipeline.sim.robot_model import HOME_Q
    from pipeline.sim.scene import SimWorld
    from pipeline.sim.tasks import get_task

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tasks", default="push_plate,pan_on_plate,mug_on_rack,bottle_upright,close_drawer")
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--stride", type=int, default=4)
    ap.add_argument("--scales", default="1,0.75,0.5,0.375")
    ap.add_argument("--samples", default="4,0")
    args = ap.parse_args()
    scales = [float(s) for s in args.scales.split(",")]
    samples = [int(s) for s in args.samples.split(",")]
    settings = list(itertools.product(scales, samples, (True, False)))
    default = (1.0, 4, True)
    if default not in settings:
        settings.insert(0, default)

    err = defaultdict(list)  # (setting, task, obj) -> cm
    dev = defaultdict(list)  # vs the default setting's estimate
    seen = defaultdict(lambda: [0, 0])  # triangulated, frames
    cost = defaultdict(float)
    frames_done = 0
    for task_name in args.tasks.split(","):
        task = get_task(task_name)
        world = SimWorld(task)
        world.reset(HOME_Q, 0.08)
        rig = rig_from_json(rig_truth(world, "calib_000"))
        palette = task_palette(task_name)
        refs = {o.name: np.asarray(o.reference_point, float) for o in palette.objects}
        renderers, rigs = {}, {}
        for scale, ms in itertools.product(scales, samples):
            w, h = int(round(640 * scale)), int(round(480 * scale))
            renderers[(scale, ms)] = CameraRenderer(world, w, h, samples=ms)
            rigs[scale] = rig_at_resolution(rig, w, h)
        segmenters = {True: ColorSegmenter.for_task(task_name),
                      False: ColorSegmenter.for_task(task_name, ColorSegmenterConfig(chroma_radius=0))}
        cams = sorted(rig.cameras)
        counter = {"frame": 0}
        world.reset(HOME_Q, 0.08)
        for scale, ms, chroma in settings:  # warm-up: GL contexts, the segmenters' lookup tables
            frames = {c: renderers[(scale, ms)].rgb(c) for c in cams}
            object_state(segment(frames, segmenters[chroma]), rigs[scale])

        def on_frame(world, log):
            nonlocal frames_done
            counter["frame"] += 1
            if (counter["frame"] - 1) % args.stride:
                return
            frames_done += 1
            truth = {o: world.body_pose(o)[:3, :3] @ refs[o] + world.body_pose(o)[:3, 3] for o in refs}
            estimates = {}
            for setting in settings:
                scale, ms, chroma = setting
                tic = time.perf_counter()
                frames = {c: renderers[(scale, ms)].rgb(c) for c in cams}
                state = object_state(segment(frames, segmenters[chroma]), rigs[scale])
                cost[setting] += time.perf_counter() - tic
                estimates[setting] = state
            base = estimates[default]
            for setting, state in estimates.items():
                for i, o in enumerate(state.objects):
                    seen[(setting, task_name, o)][1] += 1
                    if not state.valid[i]:
                        continue
                    seen[(setting, task_name, o)][0] += 1
                    err[(setting, task_name, o)].append(100 * float(np.linalg.norm(state.position[i] - truth[o])))
                    if base.valid[i]:
                        dev[(setting, task_name, o)].append(
                            100 * float(np.linalg.norm(state.position[i] - base.position[i])))

        for e in range(args.episodes):
            state = initial_state(task_name, e, 7, task)
            counter["frame"] = 0
            run_robot_expert(world, state, np.random.default_rng([7, e]), on_frame=on_frame)
        for r in renderers.values():
            r.close()

    objects = sorted({(t, o) for (_, t, o) in err})
    print(f"{frames_done} frames ({args.episodes} expert episodes per task, every {args.stride}th frame)")
    print("error vs truth, cm: median / p90 per object; 'valid' = share of frames triangulated; "
          "'vs default' = p90 distance to the default setting's estimate")
    header = f"{'setting':<26} {'ms/frame':>8}  " + "  ".join(f"{t[:6]}/{o[:8]:<8}" for t, o in objects)
    print(header)
    for setting in settings:
        scale, ms, chroma = setting
        name = f"{int(640 * scale)}x{int(480 * scale)} msaa{ms} {'chroma' if chroma else 'raw'}"
        cells = []
        for t, o in objects:
            v = err.get((setting, t, o), [])
            cells.append(f"{np.median(v):5.2f}/{np.percentile(v, 90):5.2f}" if v else "   -/-   ")
        print(f"{name:<26} {1e3 * cost[setting] / max(frames_done, 1):8.1f}  " + "  ".join(f"{c:<15}" for c in cells))
        valid = []
        for t, o in objects:
            a, n = seen[(setting, t, o)]
            d = dev.get((setting, t, o), [])
            valid.append(f"v{a / max(n, 1):.2f} d{np.percentile(d, 90) if d else float('nan'):4.2f}")
        print(f"{'':<26} {'':>8}  " + "  ".join(f"{c:<15}" for c in valid))


if __name__ == "__main__":
    main()
