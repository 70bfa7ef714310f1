"""Where `make demo`'s time goes: the main job's event log summed by asset, and cProfile of its two costliest pieces.

    python bench/profile_make_demo.py steps --log data/main_job.log          # step seconds per (job, asset)
    PYTHONPATH=$PWD MUJOCO_GL=egl OMP_NUM_THREADS=1 .venv/bin/python bench/profile_make_demo.py perceive \\
        --raw data/raw --demo push_plate-human-0003                            # one demo's object_state
    PYTHONPATH=$PWD MUJOCO_GL=egl OMP_NUM_THREADS=1 .venv/bin/python bench/profile_make_demo.py generate \\
        --task push_plate --index 3                                            # one simulated human demo

`steps` needs only the log (`data/main_job.log`, which the main job writes): each step's seconds from its
STEP_START to its STEP_SUCCESS / STEP_FAILURE line, summed per job and asset, and each run's span. The two
profiles print CPU seconds and cProfile's top functions by own CPU time. The host is printed first.
"""

from __future__ import annotations

import argparse
import collections
import cProfile
import datetime as dt
import pstats
import re
import tempfile
import time
from pathlib import Path

from stress_flaky import host

LOG_LINE = re.compile(r"(\S+ \S+) (\S+) (\w{8}) (?:(\S+) )?(?:DEBUG|INFO|WARNING|ERROR) (\w+):")


def step_seconds(log: Path) -> tuple[dict[tuple[str, str], list[float]], dict[str, list[float]]]:
    """((job, asset) -> step seconds, job -> run spans in seconds) from a main-job event log."""
    started: dict[tuple[str, str], tuple[dt.datetime, str]] = {}
    steps: dict[tuple[str, str], list[float]] = collections.defaultdict(list)
    first: dict[str, tuple[str, dt.datetime]] = {}
    last: dict[str, dt.datetime] = {}
    for line in log.read_text(errors="replace").splitlines():
        m = LOG_LINE.match(line)
        if not m:
            continue
        when, job, run, step, event = dt.datetime.fromisoformat(m[1]), m[2], m[3], m[4], m[5]
        first.setdefault(run, (job, when))
        last[run] = when
        if event == "STEP_START":
            started[(run, step)] = (when, job)
        elif event in ("STEP_SUCCESS", "STEP_FAILURE") and (run, step) in started:
            begun, job = started.pop((run, step))
            steps[(job, step)].append((when - begun).total_seconds())
    spans: dict[str, list[float]] = collections.defaultdict(list)
    for run, (job, begun) in first.items():
        spans[job].append((last[run] - begun).total_seconds())
    return steps, spans


def print_steps(log: Path) -> None:
    steps, spans = step_seconds(log)
    if not steps:
        raise SystemExit(f"{log}: no STEP_START / STEP_SUCCESS lines (is it a main job's event log?)")
    print(f"{'job':<18}{'runs':>5}{'run spans s':>13}")
    for job, values in sorted(spans.items(), key=lambda kv: -sum(kv[1])):
        print(f"{job:<18}{len(values):>5}{sum(values):>13.0f}")
    print(f"\n{'job':<18}{'asset':<34}{'n':>4}{'total s':>9}{'mean s':>8}")
    for (job, asset), values in sorted(steps.items(), key=lambda kv: -sum(kv[1])):
        print(f"{job:<18}{asset:<34}{len(values):>4}{sum(values):>9.0f}{sum(values) / len(values):>8.1f}")


def profiled(fn, top: int) -> None:
    profile = cProfile.Profile(time.process_time)  # CPU time, so other load does not inflate it
    tic = time.process_time()
    profile.enable()
    fn()
    profile.disable()
    print(f"CPU seconds: {time.process_time() - tic:.2f}")
    pstats.Stats(profile).sort_stats("tottime").print_stats(top)


def profile_perceive(raw: Path, demo: str, top: int) -> None:
    from pipeline import process  # the pipeline only for the profiles, not for `steps`
    from pipeline.config import load_config
    from pipeline.io.layout import read_meta

    cfg = load_config("main_job")
    meta = read_meta(raw, "human" if "-human-" in demo else "robot", demo)
    rig = process.calibrate(raw, meta.calibration, cfg)[0].rig
    if meta.embodiment == "human":
        keypoints, _ = process.ingest_keypoints(raw, meta, rig, cfg)
        trajectory, _ = process.retarget(process.triangulate_keypoints(keypoints, meta, rig, cfg), meta, cfg)
    else:
        trajectory, _ = process.unify_robot(raw, meta, cfg)
    print(f"{demo}: {meta.num_frames} frames, cameras {', '.join(meta.cameras)}")
    profiled(lambda: process.perceive_objects(raw, meta, rig, trajectory, cfg), top)


def profile_generate(task: str, index: int, top: int) -> None:
    from pipeline.sim.generate import generate_human_demo  # the simulator only for this profile
    from pipeline.sim.scene import SimWorld
    from pipeline.sim.tasks import get_task

    out = Path(tempfile.mkdtemp(prefix="profile_generate_"))
    world = SimWorld(get_task(task))
    print(f"one human demo of {task} (index {index}, seed 0, videos and truth masks) into {out}")
    profiled(lambda: generate_human_demo(world, out / "raw", out / "truth", task, index, 0), top)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="what", required=True)
    steps = sub.add_parser("steps")
    steps.add_argument("--log", type=Path, default=Path("data/main_job.log"))
    perceive = sub.add_parser("perceive")
    perceive.add_argument("--raw", type=Path, default=Path("data/raw"))
    perceive.add_argument("--demo", default="push_plate-human-0003")
    perceive.add_argument("--top", type=int, default=15)
    gen = sub.add_parser("generate")
    gen.add_argument("--task", default="push_plate")
    gen.add_argument("--index", type=int, default=3)
    gen.add_argument("--top", type=int, default=15)
    args = parser.parse_args(argv)
    print(f"host: {host()}")
    if args.what == "steps":
        print_steps(args.log)
    elif args.what == "perceive":
        profile_perceive(args.raw, args.demo, args.top)
    else:
        profile_generate(args.task, args.index, args.top)


if __name__ == "__main__":
    main()
