"""Per-task bench data: generate once (cached), run the pipeline's geometry chain, run perception on
the demo videos, and keep the simulator's feasibility labels aside for the report only.

Cache layout (BenchConfig.cache_dir / <task>):
    gen/raw, gen/truth          pipeline.sim.generate output (robot demos narrow, human demos wide)
    gen/DONE.json               marker: the generation finished with these counts and seed
    rig.json                    calibration from gen/raw (the policy's perception uses it)
    table.parquet               unified trajectories of every demo + obj_<name>_<x|y|z>
    demos.json                  per demo: embodiment, predicted feasibility (pipeline replay),
                                true feasibility and strategy (simulator truth; report only)
    images.npz                  masked images (all cameras stacked) per table row (motiontracks)

Object points and masked images come from `pipeline.perception` run on the demos' videos, with the
same per-frame code (`pipeline.eval.observe.Perceiver`) the rollouts run on rendered frames. From
truth/ only feasibility.json is read, and only for the report's classifier figure.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import pandas as pd

from pipeline.errors import DataError
from pipeline.geometry.calibration import CalibrationConfig, calibrate_session
from pipeline.geometry.feasibility import FeasibilityConfig, replay_trajectory
from pipeline.geometry.keypoints import IngestConfig, ingest_demo
from pipeline.geometry.retarget import RetargetConfig, RobotConfig, retarget_hand, robot_trajectory
from pipeline.geometry.rig import Rig, load_rig, write_rig
from pipeline.geometry.triangulation import TriangulationConfig, triangulate_demo
from pipeline.io import atomic
from pipeline.io.layout import camera_dir, demo_dir, list_demos, read_meta, read_robot_episode, truth_dir
from pipeline.schema import EE_POS, EE_QUAT, EE_ROT6D, EE_ROTVEC, GRIPPER, GRIPPER_WIDTH
from pipeline.eval.observe import Perceiver, backfill

CALIBRATION_SESSION = "calib_000"
DATA_VERSION = 4  # bump when the table's geometry or perception changes (4: occlusion fill in retargeting)
SIM_VERSION = 2  # bump when the simulator's demos change (the generated cache is then rebuilt)


@dataclass
class TaskData:
    task: str
    table: pd.DataFrame  # unified trajectories + obj columns, all demos
    demos: dict  # demo id -> info (embodiment, feasible_pred, feasible_true, strategy)
    rig: Rig
    folder: Path
    images: Optional[np.ndarray] = None  # (rows of table, C, S, S) uint8, aligned with `table`

    @property
    def feasible_demos(self) -> list[str]:
        """Human demos the pipeline's feasibility replay kept (the `filtered` method's D_H+)."""
        return sorted(d for d, v in self.demos.items() if v["embodiment"] == "human" and v["feasible_pred"])


def _generate(task: str, folder: Path, robot_demos: int, human_demos: int, seed: int, workers: int,
              progress: bool) -> None:
    from pipeline.sim.generate import GenerateConfig, generate

    marker = folder / "gen" / "DONE.json"
    want = {"task": task, "robot_demos": robot_demos, "human_demos": human_demos, "seed": seed, "sim": SIM_VERSION}
    if marker.is_file() and json.loads(marker.read_text()) == want:
        return
    # Demos are deterministic per (seed, task, index): a cache from the same seed and sim version only
    # needs the missing indices (e.g. going from 20 to 100 human demos).
    old = json.loads(marker.read_text()) if marker.is_file() else {}
    same_source = all(old.get(k) == want[k] for k in ("task", "seed", "sim"))
    generate(GenerateConfig(task=task, robot_demos=robot_demos, human_demos=human_demos, seed=seed,
                            out=folder / "gen", overwrite=True, workers=workers, render_video=True,
                            truth_masks=False, skip_existing=same_source),
             progress=progress)
    atomic.write_json(marker, want)


def _fill_gaps(traj: pd.DataFrame) -> pd.DataFrame:
    """Long tracking gaps leave NaN poses; interpolate them (then hold at the ends)."""
    cols = [*EE_POS, *EE_ROTVEC, *EE_ROT6D, *EE_QUAT, GRIPPER, GRIPPER_WIDTH]
    out = traj.sort_values("frame").reset_index(drop=True).copy()
    out[cols] = out[cols].interpolate(limit_direction="both")
    out[GRIPPER] = (out[GRIPPER] > 0.5).astype(float)
    return out


def _perceive_demo(perceiver: Perceiver, raw: Path, kind: str, demo: str, traj: pd.DataFrame, num_frames: int,
                   images: bool) -> tuple[np.ndarray, Optional[np.ndarray]]:
    """Object points (len(traj), 3 * n_objects) and masked images for the frames of `traj`.

    Every frame of the demo's videos goes through perception in order (the estimator holds the last
    estimate through occlusions), exactly as a rollout does with rendered frames.
    """
    from pipeline.perception.video import iter_frames

    perceiver.reset()
    ddir = demo_dir(raw, kind, demo)
    iters = {c: iter_frames(camera_dir(ddir, c, demo), demo=demo, num_frames=num_frames) for c in perceiver.cameras}
    ee = traj.set_index("frame")
    rows, imgs = {}, {}
    for f in range(num_frames):
        frames = {c: next(it)[1] for c, it in iters.items()}
        if f in ee.index:
            r = ee.loc[f]
            est, img = perceiver.step(frames, r[EE_POS].to_numpy(float), r[EE_QUAT].to_numpy(float),
                                      float(r[GRIPPER_WIDTH]), want_image=images)
        else:
            est, img = perceiver.step(frames, want_image=False)
        rows[f] = np.concatenate([est[o] for o in perceiver.objects])
        if img is not None:
            imgs[f] = img
    frames_t = traj["frame"].to_numpy()
    values = backfill(np.stack([rows[int(f)] for f in frames_t]))
    image_arr = np.stack([imgs[int(f)] for f in frames_t]) if images else None
    return values, image_arr


def _process_demo(job: tuple):
    """One demo through the geometry chain and perception: (trajectory + obj columns, info, images, error)."""
    from pipeline.geometry.rig import rig_from_json
    from pipeline.sim.tasks import get_task

    task, raw, truth, kind, demo, rig_json, image_size, images = job
    raw, truth = Path(raw), Path(truth)
    rig = rig_from_json(rig_json)
    spec = get_task(task)
    meta = read_meta(raw, kind, demo)
    try:
        if kind == "robot":
            traj = robot_trajectory(read_robot_episode(raw, demo), meta, RobotConfig())
        else:
            sizes = {n: (c.width, c.height) for n, c in rig.cameras.items()}
            kp = ingest_demo(raw, demo, sizes, IngestConfig(), meta=meta)
            pts = triangulate_demo(kp, rig, TriangulationConfig(), num_frames=meta.num_frames)
            traj = retarget_hand(pts, demo=demo, task=task, config=RetargetConfig())
    except DataError as exc:
        return None, None, None, str(exc)
    info = {"embodiment": kind, "feasible_pred": True, "feasible_true": True, "strategy": "expert"}
    if kind == "human":
        res = replay_trajectory(traj, task, meta.raw.get("scene"), FeasibilityConfig())
        truth_feas = json.loads((truth_dir(truth, "human", demo) / "feasibility.json").read_text())
        info.update(feasible_pred=bool(res.feasible), feasible_true=bool(truth_feas["feasible"]),
                    strategy=truth_feas.get("strategy"), failure_true=truth_feas.get("failure_reason"),
                    failure_pred=res.failure_reason)
    traj = _fill_gaps(traj)
    if traj[EE_POS].isna().any().any():
        return None, None, None, "no hand track"
    perceiver = Perceiver(task, rig, tuple(spec.objects), image_size)
    objs, imgs = _perceive_demo(perceiver, raw, kind, demo, traj, meta.num_frames, images)
    for j, col in enumerate(f"obj_{o}_{a}" for o in spec.objects for a in "xyz"):
        traj[col] = objs[:, j]
    return traj, info, imgs, None


def prepare_task_data(task: str, cache_dir, *, robot_demos: int = 5, human_demos: int = 100,
                      seed: int = 0, workers: int = 0, images: bool = False, image_size: int = 48,
                      progress: bool = True, log=print) -> TaskData:
    """Generate (cached) and process one task's demos into the training table.

    workers: processes for generation and for the per-demo geometry + perception pass (0: the CPU
        count, at most 4).
    """
    folder = Path(cache_dir) / task
    _generate(task, folder, robot_demos, human_demos, seed, workers, progress)
    raw, truth = folder / "gen" / "raw", folder / "gen" / "truth"
    table_path, demos_path, img_path = folder / "table.parquet", folder / "demos.json", folder / "images.npz"
    stamp = {"robot_demos": robot_demos, "human_demos": human_demos, "seed": seed, "version": DATA_VERSION,
             "image_size": int(image_size)}
    cached = json.loads(demos_path.read_text()) if demos_path.is_file() else {}
    fresh = (table_path.is_file() and (folder / "rig.json").is_file() and cached.get("_stamp") == stamp
             and (not images or img_path.is_file()))
    if fresh:
        cached.pop("_stamp")
        data = TaskData(task, pd.read_parquet(table_path).copy(deep=True), cached, load_rig(folder / "rig.json"),
                        folder)
        if images:
            data.images = np.load(img_path)["images"]
            if len(data.images) != len(data.table):
                raise DataError("images.npz does not match table.parquet; delete both to rebuild", path=img_path)
        return data
    log(f"[{task}] calibration, geometry chain, perception")
    rig = calibrate_session(raw, CALIBRATION_SESSION, CalibrationConfig()).rig
    write_rig(folder / "rig.json", rig)
    from pipeline.sim.generate import demo_name

    wanted = {demo_name(task, "robot", i) for i in range(robot_demos)} | \
        {demo_name(task, "human", i) for i in range(human_demos)}
    jobs = [(task, str(raw), str(truth), kind, demo, rig.to_json(), int(image_size), bool(images))
            for kind in ("robot", "human") for demo in list_demos(raw, kind) if demo in wanted]
    n_workers = min(int(workers) or min(os.cpu_count() or 1, 4), len(jobs))  # 0: as in generation
    if n_workers <= 1:
        outputs = [_process_demo(job) for job in jobs]
    else:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(n_workers) as pool:
            outputs = pool.map(_process_demo, jobs)
    parts, demos, image_parts = [], {}, []
    for (_, _, _, kind, demo, *_), (traj, info, imgs, error) in zip(jobs, outputs):
        if error:
            log(f"[{task}] skipped {demo}: {error}")
            continue
        parts.append(traj)
        demos[demo] = info
        if images:
            image_parts.append(imgs)
    table = pd.concat(parts, ignore_index=True)
    atomic.write_parquet(table_path, table)
    data = TaskData(task, table, demos, rig, folder)
    if images:
        data.images = np.concatenate(image_parts)
        atomic.write_npz(img_path, images=data.images)
    atomic.write_json(demos_path, {**demos, "_stamp": stamp})
    return data
