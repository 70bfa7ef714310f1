"""Closed-loop rollouts of a trained policy in the simulator.

Per re-planning step: render both cameras, segment and triangulate with `pipeline.perception`, and
build the observation exactly as the training table was built (`pipeline.eval.observe.Perceiver`;
the frame before each re-planning step is observed too, for the n_obs_steps = 2 history), sample an action chunk with DDIM, execute its first
n_action_steps actions. Each action (a q_t target at the 10 Hz frame rate) is interpolated over the
frame's 50 Hz control steps; every control step goes through `ArmController` (Pinocchio IK with
joint position and velocity limits) and MuJoCo physics. The task's predicate decides success.

Failure modes (first that applies, for failed rollouts): collision (a robot link into the table by
more than 2 mm), joint_limit (more than 5% of control steps could not reach the IK target with a
joint at its limit), dropped_object (a graspable object lifted by more than 3 cm that ends back
within 1 cm of its start height), timeout (none of these: the predicate never held).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Optional

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation, Slerp

from pipeline.sim.control import ArmController
from pipeline.sim.episodes import FRAME_RATE, STEPS_PER_FRAME
from pipeline.sim.render import CameraRenderer
from pipeline.sim.robot_model import HOME_Q
from pipeline.sim.scene import SimWorld
from pipeline.sim.tasks import TASK_NAMES
from pipeline.eval.observe import Perceiver, keypoint_state_writable, q_to_pose, quat_wxyz, robot_q
from pipeline.geometry.retarget import matrix_from_rot6d, rot6d_from_matrix
from pipeline.schema import EE_POS, EE_ROT6D, EE_ROTVEC, GRIPPER, Q_COLUMNS

FAILURE_MODES = ("collision", "joint_limit", "dropped_object", "timeout")


@dataclass
class RolloutConfig:
    timeout_factor: float = 1.4  # rollout length = factor x task.episode_seconds
    collision_depth_m: float = 0.002
    joint_limit_fraction: float = 0.05
    lift_m: float = 0.03
    image_size: int = 48  # masked-image side (pixels), as in the training table


@dataclass
class RolloutResult:
    rollout: int
    success: bool
    failure_mode: Optional[str]
    frames: int
    seconds_simulated: float
    collision: bool
    joint_limit_steps: int
    max_lift_m: float
    video_frames: list = field(default_factory=list, repr=False)

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("video_frames")
        return d


def initial_state(task_name: str, rollout: int, bench_seed: int, task=None) -> dict:
    """The seeded wide-distribution start of rollout `rollout`: identical for every method."""
    from pipeline.sim.tasks import get_task

    task = task or get_task(task_name)
    rng = np.random.default_rng([int(bench_seed), TASK_NAMES.index(task_name), int(rollout)])
    return task.sample_state(rng, "wide")


class PolicyObserver:
    """Builds the policy's observation from rendered frames (lowdim, keypoints or image state)."""

    def __init__(self, policy, world: SimWorld, renderer: CameraRenderer, rig, cfg: RolloutConfig,
                 state_kind: str) -> None:
        self.policy, self.world, self.renderer, self.cfg = policy, world, renderer, cfg
        self.state_kind = state_kind
        self.perceiver = Perceiver(world.task.name, rig, tuple(world.task.objects), int(cfg.image_size))

    def reset(self) -> None:
        self.perceiver.reset()

    def observe(self, gripper_closed: bool) -> tuple[np.ndarray, np.ndarray]:
        """(observation, camera-0 RGB frame)."""
        frames = {c: self.renderer.rgb(c) for c in self.perceiver.cameras}
        tcp = self.world.tcp_pose()
        est, image = self.perceiver.step(frames, tcp[:3, 3], quat_wxyz(tcp[:3, :3]), self.world.gripper_width(),
                                         want_image=self.state_kind == "image")
        first = frames[self.perceiver.cameras[0]]
        if self.state_kind == "image":
            return image.astype(np.float32) / 255.0, first
        q = robot_q(tcp, gripper_closed)
        row = dict(zip(Q_COLUMNS, (float(v) for v in q)))
        row.update(zip(EE_ROT6D, (float(v) for v in rot6d_from_matrix(tcp[:3, :3]))))
        for o in self.world.task.objects:
            for k, a in enumerate("xyz"):
                v = float(est[o][k])
                row[f"obj_{o}_{a}"] = v if np.isfinite(v) else 0.0
        if self.state_kind == "keypoints":
            values, _ = keypoint_state_writable(pd.DataFrame([row]))
            return values[0].astype(np.float32), first
        return np.array([row[c] for c in self.policy.state_columns], dtype=np.float32), first


def action_to_pose(action: np.ndarray, columns: list[str]) -> tuple[np.ndarray, bool]:
    """A policy action (named by the policy's action columns: rotvec or 6D rotation) -> (TCP target, closed)."""
    if not columns:
        return q_to_pose(action)
    idx = {c: i for i, c in enumerate(columns)}
    T = np.eye(4)
    T[:3, 3] = action[[idx[c] for c in EE_POS]]
    if all(c in idx for c in EE_ROT6D):
        T[:3, :3] = matrix_from_rot6d(action[[idx[c] for c in EE_ROT6D]])
    else:
        T[:3, :3] = Rotation.from_rotvec(action[[idx[c] for c in EE_ROTVEC]]).as_matrix()
    return T, bool(action[idx[GRIPPER]] > 0.5)


def _interpolate(T0: np.ndarray, T1: np.ndarray, n: int) -> list[np.ndarray]:
    rots = Rotation.from_matrix(np.stack([T0[:3, :3], T1[:3, :3]]))
    slerp = Slerp([0.0, 1.0], rots)
    out = []
    for i in range(1, n + 1):
        s = i / n
        T = np.eye(4)
        T[:3, 3] = (1 - s) * T0[:3, 3] + s * T1[:3, 3]
        T[:3, :3] = slerp([s]).as_matrix()[0]
        out.append(T)
    return out


def run_rollout(policy, world: SimWorld, renderer: CameraRenderer, rig, state: dict, *, rollout: int = 0,
                seed: int = 0, state_kind: str = "lowdim", cfg: RolloutConfig = RolloutConfig(),
                record: bool = False, observer: Optional[PolicyObserver] = None) -> RolloutResult:
    """One closed-loop episode from `state`. Deterministic given (policy, state, seed)."""
    task = world.task
    observer = observer or PolicyObserver(policy, world, renderer, rig, cfg, state_kind)
    observer.reset()
    world.reset(HOME_Q, 0.08)
    task.apply_state(world, state)
    world.step_control(HOME_Q, False)
    controller = ArmController(world)
    start_z = {o: world.body_pose(o)[2, 3] for o in task.graspable_objects}
    max_lift, dropped = 0.0, False
    max_frames = int(round(cfg.timeout_factor * task.episode_seconds * FRAME_RATE))
    n_obs = policy.n_obs_steps
    n_act = policy.cfg.chunk.n_action_steps
    history: list[np.ndarray] = []
    video = []
    gripper_closed = False
    target = world.tcp_pose()
    collision = False
    frame, replan = 0, 0
    success = False
    while frame < max_frames:
        obs, img = observer.observe(gripper_closed)
        history.append(obs)
        history = history[-n_obs:]
        if record and img is not None:
            video.append(img)
        actions = policy.predict_action(np.stack(history), seed=int(seed) * 100003 + replan)
        replan += 1
        for a_idx, action in enumerate(actions):
            new_target, closed = action_to_pose(np.asarray(action, dtype=float), policy.action_columns)
            for T in _interpolate(target, new_target, STEPS_PER_FRAME):
                controller.step(T, closed)
                collision = collision or world.robot_table_contact(min_depth=cfg.collision_depth_m)
            target, gripper_closed = new_target, closed
            frame += 1
            for o, z0 in start_z.items():
                lift = world.body_pose(o)[2, 3] - z0
                max_lift = max(max_lift, lift)
            # The frame before the next re-planning step is observed too (n_obs history).
            if n_obs > 1 and a_idx == len(actions) - 2:
                obs_prev, img = observer.observe(gripper_closed)
                history.append(obs_prev)
                history = history[-n_obs:]
                if record and img is not None:
                    video.append(img)
            if frame >= max_frames:
                break
        if task.success(world, state):
            # Settle with the last target held, then confirm.
            for _ in range(int(task.settle_seconds * FRAME_RATE) * STEPS_PER_FRAME):
                controller.step(target, gripper_closed)
            success = bool(task.success(world, state))
            if success:
                break
    if not success:
        success = bool(task.success(world, state))
    if start_z:
        final_lift = max(world.body_pose(o)[2, 3] - z0 for o, z0 in start_z.items())
        dropped = max_lift > cfg.lift_m and final_lift < 0.01
    s = controller.stats
    mode = None
    if not success:
        if collision:
            mode = "collision"
        elif s.joint_limit_steps > cfg.joint_limit_fraction * max(s.steps, 1):
            mode = "joint_limit"
        elif dropped:
            mode = "dropped_object"
        else:
            mode = "timeout"
    return RolloutResult(rollout=rollout, success=success, failure_mode=mode, frames=frame,
                         seconds_simulated=frame / FRAME_RATE, collision=bool(collision),
                         joint_limit_steps=int(s.joint_limit_steps), max_lift_m=float(max_lift),
                         video_frames=video)
