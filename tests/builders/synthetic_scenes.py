"""Small simulator scenes for tests and the benchmark: RGB frames, exact truth labels, truth rig.

Frames go through an mp4v round trip by default, like the generator's videos.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import cv2
import mujoco
import numpy as np
import pandas as pd

from pipeline.geometry.rig import CameraModel, Rig, write_rig
from pipeline.io import atomic
from pipeline.perception.truth_render import TruthRenderer
from pipeline.sim.scene import HAND_PARK, HOME_Q, ROBOT_PARK_Q


@dataclass
class Scene:
    task: str
    frames: dict[str, np.ndarray]  # camera -> (H, W, 3) uint8 RGB
    labels: dict[str, np.ndarray]  # camera -> (H, W) uint8 exact object ids
    unoccluded: dict[str, np.ndarray]  # camera -> labels with robot and hand hidden
    object_poses: dict[str, np.ndarray]  # object -> (4, 4) base frame
    rig: Rig


def truth_rig(renderer: TruthRenderer) -> Rig:
    cams = {}
    for spec in renderer.world.cameras:
        cams[spec.name] = CameraModel(spec.name, spec.width, spec.height, spec.intrinsics(), np.zeros(5),
                                      spec.T_cam_from_base())
    return Rig("synthetic", cams)


def mp4_roundtrip(frames: list[np.ndarray], fps: float = 10.0) -> list[np.ndarray]:
    h, w = frames[0].shape[:2]
    with tempfile.TemporaryDirectory() as tmp:
        path = str(Path(tmp) / "v.mp4")
        writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
        for f in frames:
            writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
        writer.release()
        cap = cv2.VideoCapture(path)
        out = []
        for _ in frames:
            ok, bgr = cap.read()
            out.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
        cap.release()
    return out


class SceneRenderer:
    """One task world; `render` poses it (task state, robot joints or hand pose) and renders both cameras."""

    def __init__(self, task: str) -> None:
        self.task_name = task
        self.truth = TruthRenderer(task)
        self.world = self.truth.world
        cam = self.world.cameras[0]
        self.rgb_renderer = mujoco.Renderer(self.world.model, cam.height, cam.width)
        self.rig = truth_rig(self.truth)

    def render(self, state: dict, *, robot_q: Optional[np.ndarray] = None, gripper_width: float = 0.08,
               hand_pose: Optional[np.ndarray] = None, mp4: bool = True, hide: tuple[str, ...] = ()) -> Scene:
        w = self.world
        w.reset()
        self.truth.task.apply_state(w, state)
        if hand_pose is not None:
            w.set_robot(ROBOT_PARK_Q, 0.08)
            w.set_hand(hand_pose)
        else:
            w.set_robot(HOME_Q if robot_q is None else robot_q, gripper_width)
            w.data.mocap_pos[w.hand_mocap] = HAND_PARK
        for name in hide:  # move a free object far below the table: absent from every view
            bid = w.model.body(name).id
            adr = w.model.jnt_qposadr[w.model.body_jntadr[bid]]
            w.data.qpos[adr:adr + 3] = [0.0, 0.0, -3.0]
        mujoco.mj_forward(w.model, w.data)
        frames, labels, unocc = {}, {}, {}
        for cam in w.cameras:
            self.rgb_renderer.update_scene(w.data, camera=cam.name)
            frames[cam.name] = self.rgb_renderer.render().copy()
            labels[cam.name] = self.truth.labels(cam.name)
            unocc[cam.name] = self.truth.without_embodiment(cam.name)
        if mp4:
            names = list(frames)
            frames = dict(zip(names, [mp4_roundtrip([frames[n]])[0] for n in names]))
        poses = {name: w.body_pose(name) for name in self.truth.task.objects}
        return Scene(self.task_name, frames, labels, unocc, poses, self.rig)

    def close(self) -> None:
        self.rgb_renderer.close()
        self.truth.close()


def write_mini_dataset(root: Path, task: str, *, num_frames: int = 3, seed: int = 0) -> None:
    """One static robot demo (`<task>-robot-0000`) in the raw + truth layout, for CLI tests."""
    scenes = SceneRenderer(task)
    state = scenes.truth.task.sample_state(np.random.default_rng(seed), "narrow")
    scene = scenes.render(state, mp4=False)
    demo = f"{task}-robot-0000"
    raw, truth = Path(root) / "raw", Path(root) / "truth"
    cameras = list(scene.frames)
    atomic.write_json(raw / "robot" / demo / "meta.json", {
        "format_version": 1, "demo_id": demo, "embodiment": "robot", "task": task, "calibration": "calib_000",
        "cameras": cameras, "fps": 10.0, "num_frames": num_frames,
        "robot": {"urdf": "example-robot-data:panda", "ee_frame": "panda_hand_tcp"}})
    episode = {"frame": np.arange(num_frames, dtype=np.int32), "timestamp": np.arange(num_frames) / 10.0,
               **{f"joint_pos_{i}": np.full(num_frames, HOME_Q[i]) for i in range(7)},
               "gripper_width": np.full(num_frames, 0.08), "gripper_command": np.zeros(num_frames, np.int8)}
    atomic.write_parquet(raw / "robot" / demo / "episode.parquet", pd.DataFrame(episode))
    for cam in cameras:
        path = raw / "robot" / demo / cam / "video.mp4"
        path.parent.mkdir(parents=True, exist_ok=True)
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10.0,
                                 scene.frames[cam].shape[1::-1])
        for _ in range(num_frames):
            writer.write(cv2.cvtColor(scene.frames[cam], cv2.COLOR_RGB2BGR))
        writer.release()
    traj = {"frame": np.arange(num_frames, dtype=np.int32), "timestamp": np.arange(num_frames) / 10.0}
    for name, pose in scene.object_poses.items():
        q = np.zeros(4)
        mujoco.mju_mat2Quat(q, pose[:3, :3].reshape(-1))
        for k, a in enumerate("xyz"):
            traj[f"obj_{name}_{a}"] = np.full(num_frames, pose[k, 3])
        for k, a in enumerate(("qw", "qx", "qy", "qz")):
            traj[f"obj_{name}_{a}"] = np.full(num_frames, q[k])
    atomic.write_parquet(truth / "robot" / demo / "trajectory.parquet", pd.DataFrame(traj))
    rig = Rig("calib_000", scene.rig.cameras)
    write_rig(truth / "calibration" / "calib_000" / "rig.json", rig)
    scenes.close()
