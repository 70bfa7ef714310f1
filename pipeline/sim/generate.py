"""Generate a data set in the user format (`raw/`) plus its ground truth (`truth/`).

    raw/calibration/<session>/...        board views + anchor capture     (docs/data-format.md)
    raw/human/<task>-human-NNNN/...      videos, HaMeR-style keypoints, meta.json
    raw/robot/<task>-robot-NNNN/...      episode.parquet, videos, meta.json
    truth/...                            rig.json, true trajectories, 3D keypoints, masks, feasibility

Every demo has its own RNG stream derived from (seed, task, kind, index), so results do not depend
on the number of worker processes.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from pipeline import schema
from pipeline.io import atomic
from pipeline.io.layout import FORMAT_VERSION, demo_dir, list_demos, truth_dir
from pipeline.sim import hand as hand_model
from pipeline.sim.episodes import FRAME_RATE, EpisodeLog, human_path, run_human, run_robot_expert
from pipeline.sim.human_v5 import HUMAN_VERSIONS, KeypointErrorV5, draw_hand_scale, draw_strategy, human_path_v5
from pipeline.sim.render import CameraRenderer
from pipeline.sim.replay import replay_ee_path
from pipeline.sim.scene import ROBOT_PARK_Q, SimWorld
from pipeline.sim.sensors import (KeypointNoise, anchor_pose, board_view_poses, detect_keypoints,
                                  shared_board_poses)
from pipeline.sim.tasks import TASK_NAMES, get_task

CALIBRATION_SESSION = "calib_000"
MAX_ATTEMPTS = 6


class GenerationError(ValueError):
    pass


@dataclass(frozen=True)
class GenerateConfig:
    task: str
    robot_demos: int
    human_demos: int
    seed: int
    out: Path
    overwrite: bool = False
    workers: int = 0  # 0 = CPU count
    render_video: bool = True
    truth_masks: bool = True  # with render_video: also render the ground-truth object masks (segmentation eval)
    calibration_views: int = 18
    skip_existing: bool = False  # keep complete demos already in `out` (deterministic per index) and add the rest
    robot_distribution: str = "narrow"  # "wide": robot demos from the evaluation distribution (the bench's oracle)
    # 4: the v4 human (the sample data, the v4 bench); 5: bench v5's human (pipeline.sim.human_v5,
    # docs/evaluation.md "Bench v5"): rest pose and reach, human variation, subtle infeasible strategies,
    # HaMeR-scale keypoint errors, hand scale.
    human_version: int = 4


def demo_name(task_name: str, kind: str, index: int) -> str:
    return f"{task_name}-{kind}-{index:04d}"


def _rng(seed: int, *parts) -> np.random.Generator:
    words = [seed] + [zlib.crc32(str(p).encode()) for p in parts]
    return np.random.default_rng(words)


def _quat_wxyz(rot: np.ndarray) -> np.ndarray:
    x, y, z, w = Rotation.from_matrix(rot).as_quat()
    return np.array([w, x, y, z])


# --- calibration --------------------------------------------------------------------------------

def generate_calibration(raw: Path, truth: Path, seed: int, views: int, session: str = CALIBRATION_SESSION) -> None:
    world = SimWorld(None)
    world.reset(ROBOT_PARK_Q, 0.08)
    renderer = CameraRenderer(world)
    rng = _rng(seed, "calibration", session)
    board = world.board
    cols, rows = board.inner_corners
    center = np.array([(cols - 1) * board.square / 2, (rows - 1) * board.square / 2, 0.0])
    root = raw / "calibration" / session
    # Views held in front of one camera get names unique to that camera (1000 * camera index + k).
    for ci, cam in enumerate(world.cameras):
        for k, pose in enumerate(board_view_poses(cam, center, views, rng)):
            world.set_board(pose)
            _write_png(root / cam.name / f"board_{1000 * (ci + 1) + k:04d}.png", renderer.rgb(cam.name))
    # Simultaneous views: the same file name in every camera folder.
    for k, pose in enumerate(shared_board_poses(world.cameras, center, views // 2, rng)):
        world.set_board(pose)
        for cam in world.cameras:
            _write_png(root / cam.name / f"board_{k:04d}.png", renderer.rgb(cam.name))
    anchor = anchor_pose()
    world.set_board(anchor)
    for cam in world.cameras:
        _write_png(root / cam.name / "anchor.png", renderer.rgb(cam.name))
    renderer.close()
    atomic.write_json(root / "session.json", {
        "format_version": FORMAT_VERSION, "session": session,
        "cameras": {c.name: {"width": c.width, "height": c.height} for c in world.cameras},
        "board": {"type": "checkerboard", "inner_corners": [cols, rows], "square_size_m": board.square,
                  "origin_square": "black"},
        "anchor": {"image": "anchor.png", "T_base_from_board": anchor.tolist()},
    })
    atomic.write_json(truth / "calibration" / session / "rig.json", rig_truth(world, session))


def rig_truth(world: SimWorld, session: str) -> dict:
    return {"format_version": FORMAT_VERSION, "session": session, "cameras": {
        c.name: {"width": c.width, "height": c.height, "K": c.intrinsics().tolist(), "dist": [0.0] * 5,
                 "T_cam_from_base": c.T_cam_from_base().tolist(), "rms_px": None, "num_boards": None}
        for c in world.cameras}}


def _write_png(path: Path, rgb: np.ndarray) -> None:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    assert ok
    atomic.write_bytes(path, buf.tobytes())


# --- recording ------------------------------------------------------------------------------------

class _Recorder:
    """Per-frame callback: renders videos and masks and runs the simulated keypoint detector."""

    def __init__(self, world: SimWorld, rng: np.random.Generator, human: bool, render_video: bool,
                 truth_masks: bool = True, *, hand_scale: float = 1.0, errors: dict | None = None) -> None:
        self.world, self.rng, self.human, self.render_video = world, rng, human, render_video
        self.truth_masks = truth_masks
        # Human v5: the hand's bone-length scale and each camera's KeypointErrorV5 (None: the v4 detector).
        self.hand_scale, self.errors = hand_scale, errors
        self.renderer = CameraRenderer(world) if render_video else None
        self.noise = KeypointNoise()
        self.frames = {c.name: [] for c in world.cameras}
        self.masks = {c.name: [] for c in world.cameras}
        self.detections = {c.name: [] for c in world.cameras}
        self.keypoints3d = []
        self.visible = {c.name: [] for c in world.cameras}
        self.apertures = []

    def __call__(self, world: SimWorld, log: EpisodeLog) -> None:
        if self.render_video:
            for cam in world.cameras:
                self.frames[cam.name].append(self.renderer.rgb(cam.name))
                if self.truth_masks:
                    self.masks[cam.name].append(self.renderer.object_mask(cam.name))
        if self.human:
            aperture = log.apertures[-1]
            if self.errors is None:
                points = hand_model.keypoints_world(world.hand_pose(), aperture)
            else:
                points = hand_model.keypoints_world_scaled(world.hand_pose(), aperture, self.hand_scale)
            self.keypoints3d.append(points)
            for cam in world.cameras:
                det = detect_keypoints(world, cam, points, self.rng, self.noise,
                                       None if self.errors is None else self.errors[cam.name])
                self.detections[cam.name].append(det)
                vis = det[2] if det is not None else np.zeros(len(points), dtype=bool)
                self.visible[cam.name].append(vis)

    def close(self) -> None:
        if self.renderer:
            self.renderer.close()


def _write_video(path: Path, frames: list[np.ndarray], fps: float) -> None:
    h, w = frames[0].shape[:2]
    with atomic.atomic_path(path) as tmp:
        tmp_mp4 = tmp.with_suffix(".mp4")
        writer = cv2.VideoWriter(str(tmp_mp4), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
        for f in frames:
            writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
        writer.release()
        os.replace(tmp_mp4, tmp)


def _write_keypoints(path_dir: Path, camera_index: int, timestamps: np.ndarray, detections: list,
                     rng: np.random.Generator, noise: KeypointNoise, use_parquet: bool) -> None:
    offset = noise.camera_clock_offset_s[camera_index % len(noise.camera_clock_offset_s)]
    stamps = timestamps + offset + rng.normal(0, noise.clock_jitter_s, len(timestamps))
    stamps = np.maximum.accumulate(stamps + np.arange(len(stamps)) * 1e-7)
    if use_parquet:
        rows = []
        for f, (t, det) in enumerate(zip(stamps, detections)):
            if det is None:
                continue
            uv, conf, _ = det
            for j in range(len(uv)):
                rows.append((f, float(t), 0, True, j, float(uv[j, 0]), float(uv[j, 1]), float(conf[j])))
        frame = pd.DataFrame(rows, columns=["frame", "timestamp", "hand", "is_right", "joint", "u", "v", "confidence"])
        frame = frame.astype({"frame": "int32", "hand": "int8", "joint": "int8", "u": "float32", "v": "float32",
                              "confidence": "float32"})
        atomic.write_parquet(path_dir / "keypoints.parquet", frame)
    else:
        lines = []
        for f, (t, det) in enumerate(zip(stamps, detections)):
            hands = []
            if det is not None:
                uv, conf, _ = det
                hands.append({"is_right": True, "keypoints": [[round(float(u), 3), round(float(v), 3),
                                                               round(float(c), 4)] for (u, v), c in zip(uv, conf)]})
            lines.append(json.dumps({"frame": f, "timestamp": round(float(t), 6), "hands": hands}))
        atomic.write_bytes(path_dir / "keypoints.jsonl", ("\n".join(lines) + "\n").encode())


def _trajectory_table(log: EpisodeLog, task, human: bool) -> pd.DataFrame:
    ee = np.stack(log.ee_poses)
    data = {"frame": np.arange(log.num_frames, dtype=np.int32), "timestamp": np.asarray(log.timestamps)}
    for k, col in enumerate(schema.EE_POS):
        data[col] = ee[:, k, 3]
    quats = np.stack([_quat_wxyz(r) for r in ee[:, :3, :3]])
    for k, col in enumerate(schema.EE_QUAT):
        data[col] = quats[:, k]
    data[schema.GRIPPER] = np.asarray(log.gripper_closed, dtype=float)
    data[schema.GRIPPER_WIDTH] = np.asarray(log.gripper_width, dtype=float)
    if human:
        hp = np.stack(log.hand_poses)
        hq = np.stack([_quat_wxyz(r) for r in hp[:, :3, :3]])
        for k, col in enumerate(schema.HAND_POS):
            data[col] = hp[:, k, 3]
        for k, col in enumerate(schema.HAND_QUAT):
            data[col] = hq[:, k]
    for obj in task.objects:
        poses = np.stack([p[obj] for p in log.object_poses])
        q = np.stack([_quat_wxyz(r) for r in poses[:, :3, :3]])
        for k, axis in enumerate("xyz"):
            data[f"obj_{obj}_{axis}"] = poses[:, k, 3]
        for k, axis in enumerate(("qw", "qx", "qy", "qz")):
            data[f"obj_{obj}_{axis}"] = q[:, k]
    return pd.DataFrame(data)


def _meta(demo_id: str, embodiment: str, task: str, world: SimWorld, num_frames: int, state: dict) -> dict:
    meta = {"demo_id": demo_id, "embodiment": embodiment, "task": task, "calibration": CALIBRATION_SESSION,
            "cameras": [c.name for c in world.cameras], "fps": FRAME_RATE, "num_frames": num_frames,
            # Object layout as the operator set it up; only the feasibility replay reads it.
            "scene": state}
    if embodiment == "human":
        meta["hand"] = "right"
    else:
        meta["robot"] = {"urdf": "example-robot-data:panda", "ee_frame": "panda_hand_tcp"}
    return meta


@dataclass
class HumanRun:
    """One simulated human demo as `record_human` recorded it."""
    strategy: object  # the task's Strategy (human v4) or a human_v5.V5Strategy
    state: dict  # the scene the successful attempt ran in
    log: EpisodeLog
    recorder: _Recorder  # its detections, 3D keypoints, visibility (and frames, masks with render_video)
    attempts: int
    v5_info: dict | None  # human v5: the path's draws, the hand scale and the keypoint errors; None for v4


def record_human(world: SimWorld, demo_id: str, rng: np.random.Generator, next_state: Callable[[], dict],
                 rng_of: Callable[..., np.random.Generator], *, human_version: int = 4, render_video: bool = True,
                 truth_masks: bool = True, max_attempts: int = MAX_ATTEMPTS) -> HumanRun:
    """The simulated human of `human_version` (4: episodes.human_path and the v4 detector; 5: pipeline.sim.human_v5)
    performs world.task once, recorded.

    The strategy is drawn once from `rng`; then up to max_attempts of (scene `next_state()`, path from `rng`) until
    the human's own run succeeds, so retries do not bias the strategy mix; then the recorded run. `rng_of(stream,
    *parts)` gives the demo's other streams: "human-sensors" (the detector), and for v5 "human-style" (the hand
    scale) and ("human-sensors-v5", camera name) (each camera's keypoint error). The generator and the SDEdit
    baseline's per-start human (pipeline.eval.sdedit) both run the human through here."""
    if human_version not in HUMAN_VERSIONS:
        raise GenerationError(f"{demo_id}: human_version must be one of {HUMAN_VERSIONS}, got {human_version!r}")
    task = world.task
    if human_version == 4:
        weights = np.array([s.weight for s in task.strategies])
        strategy = task.strategies[rng.choice(len(weights), p=weights / weights.sum())]
    else:
        strategy = draw_strategy(task, rng)
    v5_info = None
    for attempt in range(max_attempts):
        state = next_state()
        if human_version == 4:
            path = human_path(world, state, strategy.name, rng)
        else:
            try:
                planned = human_path_v5(world, state, strategy, rng)
            except ValueError as exc:  # no rest position or no segment to flick: a generator limit, said as such
                raise GenerationError(f"{demo_id} (strategy {strategy.name}): {exc}") from exc
            path, v5_info = planned.path, planned.info
        trial = run_human(world, state, path, hand_contacts=strategy.hand_contacts)
        if trial.success:
            break
    else:
        raise GenerationError(f"{demo_id}: the simulated human failed {max_attempts} times")
    if human_version == 4:
        recorder = _Recorder(world, rng_of("human-sensors"), True, render_video, truth_masks)
    else:
        hand_scale = draw_hand_scale(rng_of("human-style"))
        errors = {cam.name: KeypointErrorV5(rng_of("human-sensors-v5", cam.name)) for cam in world.cameras}
        recorder = _Recorder(world, rng_of("human-sensors"), True, render_video, truth_masks,
                             hand_scale=hand_scale, errors=errors)
        v5_info = {**v5_info, "hand_scale": hand_scale,
                   "keypoint_rms_px": {c: e.rms for c, e in errors.items()},
                   "outlier_rate": {c: e.outlier_rate for c, e in errors.items()}}
    log = run_human(world, state, path, on_frame=recorder, hand_contacts=strategy.hand_contacts)
    recorder.close()
    return HumanRun(strategy, state, log, recorder, attempt + 1, v5_info)


def generate_human_demo(world: SimWorld, raw: Path, truth: Path, task_name: str, index: int, seed: int,
                        render_video: bool = True, truth_masks: bool = True, human_version: int = 4) -> dict:
    task = world.task
    demo_id = demo_name(task_name, "human", index)
    rng = _rng(seed, task_name, "human", index)
    run = record_human(world, demo_id, rng, lambda: task.sample_state(rng, "wide"),
                       lambda stream, *parts: _rng(seed, task_name, stream, index, *parts),
                       human_version=human_version, render_video=render_video, truth_masks=truth_masks)
    strategy, state, log, recorder = run.strategy, run.state, run.log, run.recorder
    replay = replay_ee_path(world, state, np.asarray(log.timestamps), np.stack(log.ee_poses),
                            np.asarray(log.gripper_closed))
    ddir = demo_dir(raw, "human", demo_id)
    tdir = truth_dir(truth, "human", demo_id)
    timestamps = np.asarray(log.timestamps)
    noise = KeypointNoise()
    for ci, cam in enumerate(world.cameras):
        cdir = ddir / cam.name
        _write_keypoints(cdir, ci, timestamps, recorder.detections[cam.name], _rng(seed, demo_id, "clock", ci),
                         noise, use_parquet=index % 2 == 1)
        if render_video:
            _write_video(cdir / "video.mp4", recorder.frames[cam.name], FRAME_RATE)
        if render_video and truth_masks:
            atomic.write_npz(tdir / f"masks_{cam.name}.npz", masks=np.stack(recorder.masks[cam.name]),
                             objects=np.array(task.objects))
    kp = np.stack(recorder.keypoints3d)
    n, j = kp.shape[:2]
    kp_table = pd.DataFrame({"frame": np.repeat(np.arange(n), j).astype(np.int32),
                             "joint": np.tile(np.arange(j), n).astype(np.int8),
                             "x": kp[..., 0].ravel(), "y": kp[..., 1].ravel(), "z": kp[..., 2].ravel()})
    for cam in world.cameras:
        kp_table[f"visible_{cam.name}"] = np.stack(recorder.visible[cam.name]).ravel()
    atomic.write_parquet(tdir / "keypoints3d.parquet", kp_table)
    atomic.write_parquet(tdir / "trajectory.parquet", _trajectory_table(log, task, human=True))
    feas = {"format_version": FORMAT_VERSION, "demo_id": demo_id, "strategy": strategy.name,
            "intended_feasible": strategy.intended_feasible, "feasible": replay.success,
            "failure_reason": replay.failure_reason, "replay": replay.to_dict(), "human_attempts": run.attempts}
    if human_version != 4:
        feas["human_version"] = human_version
        feas["human_v5"] = run.v5_info
    atomic.write_json(tdir / "feasibility.json", feas)
    atomic.write_json(tdir / "scene.json", {"format_version": FORMAT_VERSION, "state": state})
    # meta.json last: a demo folder without it is incomplete and ignored by readers.
    atomic.write_json(ddir / "meta.json", {"format_version": FORMAT_VERSION,
                                           **_meta(demo_id, "human", task_name, world, log.num_frames, state)})
    return {"demo_id": demo_id, "kind": "human", "strategy": strategy.name, "feasible": replay.success,
            "failure_reason": replay.failure_reason, "frames": log.num_frames}


def generate_robot_demo(world: SimWorld, raw: Path, truth: Path, task_name: str, index: int, seed: int,
                        render_video: bool = True, truth_masks: bool = True, distribution: str = "narrow") -> dict:
    task = world.task
    demo_id = demo_name(task_name, "robot", index)
    rng = _rng(seed, task_name, "robot", index)
    for attempt in range(MAX_ATTEMPTS):
        state = task.sample_state(rng, distribution)
        plan_seed = int(rng.integers(2**31))
        trial = run_robot_expert(world, state, np.random.default_rng(plan_seed))
        if trial.success:
            break
    else:
        raise GenerationError(f"{demo_id}: the expert failed {MAX_ATTEMPTS} times")
    recorder = _Recorder(world, rng, False, render_video, truth_masks)
    log = run_robot_expert(world, state, np.random.default_rng(plan_seed), on_frame=recorder)
    recorder.close()
    ddir = demo_dir(raw, "robot", demo_id)
    tdir = truth_dir(truth, "robot", demo_id)
    ee = np.stack(log.ee_poses)
    q = np.stack(log.joint_pos)
    episode = {"frame": np.arange(log.num_frames, dtype=np.int32), "timestamp": np.asarray(log.timestamps)}
    for k in range(7):
        episode[f"joint_pos_{k}"] = q[:, k]
    episode["gripper_width"] = np.asarray(log.gripper_width)
    episode["gripper_command"] = np.asarray(log.gripper_closed, dtype=np.int8)
    for k, col in enumerate(schema.EE_POS):
        episode[col] = ee[:, k, 3]
    quats = np.stack([_quat_wxyz(r) for r in ee[:, :3, :3]])
    for k, col in enumerate(schema.EE_QUAT):
        episode[col] = quats[:, k]
    atomic.write_parquet(ddir / "episode.parquet", pd.DataFrame(episode))
    if render_video:
        for cam in world.cameras:
            _write_video(ddir / cam.name / "video.mp4", recorder.frames[cam.name], FRAME_RATE)
            if truth_masks:
                atomic.write_npz(tdir / f"masks_{cam.name}.npz", masks=np.stack(recorder.masks[cam.name]),
                                 objects=np.array(task.objects))
    atomic.write_parquet(tdir / "trajectory.parquet", _trajectory_table(log, task, human=False))
    atomic.write_json(tdir / "scene.json", {"format_version": FORMAT_VERSION, "state": state})
    atomic.write_json(ddir / "meta.json", {"format_version": FORMAT_VERSION,
                                           **_meta(demo_id, "robot", task_name, world, log.num_frames, state)})
    return {"demo_id": demo_id, "kind": "robot", "strategy": "expert", "feasible": True, "failure_reason": None,
            "frames": log.num_frames}


# --- orchestration --------------------------------------------------------------------------------

_WORLD_CACHE: dict[str, SimWorld] = {}


def _job(args: tuple) -> dict:
    kind, task_name, index, seed, raw, truth, render_video, truth_masks, robot_distribution, human_version = args
    world = _WORLD_CACHE.get(task_name)
    if world is None:
        world = _WORLD_CACHE[task_name] = SimWorld(get_task(task_name))
    if kind == "human":
        return generate_human_demo(world, Path(raw), Path(truth), task_name, index, seed, render_video, truth_masks,
                                   human_version)
    return generate_robot_demo(world, Path(raw), Path(truth), task_name, index, seed, render_video, truth_masks,
                               robot_distribution)


def worker_pool(workers: int):
    """A pool of `workers` simulation processes (spawned: MuJoCo's EGL contexts do not survive a fork), to share
    across several `generate` calls so that its processes start once."""
    return mp.get_context("spawn").Pool(workers)


def generate(config: GenerateConfig, progress: bool = True, pool=None) -> pd.DataFrame:
    """Generate one task's demos into config.out/{raw,truth}; returns a per-demo summary table. `pool` (from
    `worker_pool`): run the demos there instead of in a pool of this call's own (config.workers)."""
    if config.task not in TASK_NAMES:
        raise GenerationError(f"unknown task {config.task!r}; known: {', '.join(TASK_NAMES)}")
    get_task(config.task)  # raises for registered-but-unimplemented tasks
    if config.robot_demos < 0 or config.human_demos < 0:
        raise GenerationError("demo counts must be >= 0 "
                              f"(got --robot-demos {config.robot_demos}, --human-demos {config.human_demos})")
    raw, truth = Path(config.out) / "raw", Path(config.out) / "truth"
    existing = [d for kind in ("human", "robot") for d in list_demos(raw, kind) if d.startswith(f"{config.task}-")]
    if existing and config.skip_existing:
        keep = set(existing)
        existing = []
    else:
        keep = set()
    if existing and not config.overwrite:
        raise GenerationError(f"{raw} already holds {len(existing)} demos of task {config.task!r} "
                              f"(e.g. {existing[0]}); pass --overwrite to replace them")
    if existing:
        for kind in ("human", "robot"):
            for d in list_demos(raw, kind):
                if d.startswith(f"{config.task}-"):
                    shutil.rmtree(demo_dir(raw, kind, d))
                    shutil.rmtree(truth_dir(truth, kind, d), ignore_errors=True)
    if not (raw / "calibration" / CALIBRATION_SESSION / "session.json").is_file():
        generate_calibration(raw, truth, config.seed, config.calibration_views)
    if config.human_version not in HUMAN_VERSIONS:
        raise GenerationError(f"human_version must be one of {HUMAN_VERSIONS}, got {config.human_version!r}")
    media = (config.render_video, config.truth_masks, config.robot_distribution, config.human_version)
    jobs = [("robot", config.task, i, config.seed, str(raw), str(truth), *media) for i in range(config.robot_demos)
            if demo_name(config.task, "robot", i) not in keep]
    jobs += [("human", config.task, i, config.seed, str(raw), str(truth), *media) for i in range(config.human_demos)
             if demo_name(config.task, "human", i) not in keep]
    workers = config.workers or min(os.cpu_count() or 1, 4)
    results = []
    bar = tqdm(total=len(jobs), desc=f"sim {config.task}", unit="demo", disable=not progress)
    if pool is not None and jobs:
        for res in pool.imap_unordered(_job, jobs):
            results.append(res)
            bar.update()
    elif workers <= 1 or len(jobs) <= 1:
        for job in jobs:
            results.append(_job(job))
            bar.update()
    else:
        with worker_pool(workers) as own:
            for res in own.imap_unordered(_job, jobs):
                results.append(res)
                bar.update()
    bar.close()
    if not results:  # everything was already there (skip_existing)
        return pd.DataFrame(columns=["demo_id", "kind", "strategy", "feasible", "failure_reason", "frames"])
    summary = pd.DataFrame(results).sort_values("demo_id").reset_index(drop=True)
    return summary
