"""Running one episode in the simulator: the robot expert, the simulated human, and what gets logged."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.sim import hand as hand_model
from pipeline.sim.control import ArmController
from pipeline.sim.motion import TimedPath, hand_tremor, parametrize
from pipeline.sim.robot_model import HOME_Q
from pipeline.sim.scene import CONTROL_DT, ROBOT_PARK_Q, SimWorld

FRAME_RATE = 10.0  # camera / logging rate, Hz
STEPS_PER_FRAME = int(round(1.0 / (FRAME_RATE * CONTROL_DT)))
OPEN_APERTURE = 0.085
PINCH_APERTURE = 0.018
APERTURE_RATE = 0.25  # m/s: the pinch closes in about 0.3 s


@dataclass
class EpisodeLog:
    """Per-frame records at FRAME_RATE."""

    timestamps: list = field(default_factory=list)
    ee_poses: list = field(default_factory=list)  # true TCP (robot) or retargeted hand target (human)
    gripper_closed: list = field(default_factory=list)
    gripper_width: list = field(default_factory=list)
    joint_pos: list = field(default_factory=list)  # robot only
    hand_poses: list = field(default_factory=list)  # human only
    apertures: list = field(default_factory=list)  # human only
    object_poses: list = field(default_factory=list)  # dict per frame
    success: bool = False
    frame_callbacks: list = field(default_factory=list)

    @property
    def num_frames(self) -> int:
        return len(self.timestamps)


def run_robot_expert(world: SimWorld, state: dict, rng: np.random.Generator, on_frame=None) -> EpisodeLog:
    task = world.task
    world.reset(HOME_Q, 0.08)
    task.apply_state(world, state)
    world.step_control(HOME_Q, False)
    path = parametrize(world.tcp_pose(), False, task.expert_plan(world, state, rng), CONTROL_DT)
    return _track_path(world, state, path, on_frame)


def _track_path(world: SimWorld, state: dict, path: TimedPath, on_frame) -> EpisodeLog:
    task = world.task
    controller = ArmController(world)
    log = EpisodeLog()
    total = len(path.times) + int(task.settle_seconds / CONTROL_DT)
    for step in range(total):
        i = min(step, len(path.times) - 1)
        if step % STEPS_PER_FRAME == 0:
            _log_robot_frame(world, log, step * CONTROL_DT, bool(path.gripper_closed[i]))
            if on_frame:
                on_frame(world, log)
        controller.step(path.poses[i], bool(path.gripper_closed[i]))
    log.success = task.success(world, state)
    log.tracking = controller.stats
    return log


def _log_robot_frame(world: SimWorld, log: EpisodeLog, t: float, closed: bool) -> None:
    log.timestamps.append(t)
    log.ee_poses.append(world.tcp_pose())
    log.gripper_closed.append(closed)
    log.gripper_width.append(world.gripper_width())
    log.joint_pos.append(world.robot_q())
    log.object_poses.append(world.task.object_poses(world))


def human_path(world: SimWorld, state: dict, strategy_name: str, rng: np.random.Generator) -> TimedPath:
    """The human's EE-frame path for a strategy, with human variation: speed, approach offset, pauses."""
    task = world.task
    strategy = task.strategy(strategy_name)
    waypoints = strategy.plan(task, state, rng)
    speed = float(rng.uniform(*strategy.speed_range))
    for wp in waypoints:
        wp.duration = wp.duration / speed
        if rng.random() < 0.15:
            wp.hold += float(rng.uniform(0.1, 0.4))  # hesitation
    start = waypoints[0].pose.copy()
    start[:3, 3] += np.array([0.04, rng.uniform(-0.08, 0.08), 0.1])  # the hand enters from the front, above
    path = parametrize(start, False, [*waypoints], CONTROL_DT)
    # Tremor, not kept at zero at contact-critical holds (humans shake there too).
    path.poses[:, :3, 3] += hand_tremor(len(path.times), rng)
    return path


def run_human(world: SimWorld, state: dict, path: TimedPath, on_frame=None, *, hand_contacts: bool = True) -> EpisodeLog:
    """Play a human EE path with the mocap hand (welding grasped objects), logging true hand state."""
    task = world.task
    world.reset(ROBOT_PARK_Q, 0.08)
    world.set_hand_contacts(hand_contacts)
    task.apply_state(world, state)
    events = {}
    for step, kind, obj in path.events:
        events.setdefault(step, []).append((kind, obj))
    open_ap = OPEN_APERTURE if path.open_aperture is None else path.open_aperture
    pinch_ap = PINCH_APERTURE if path.pinch_aperture is None else path.pinch_aperture
    aperture = open_ap
    log = EpisodeLog()
    total = len(path.times) + int(task.settle_seconds / CONTROL_DT)
    for step in range(total):
        i = min(step, len(path.times) - 1)
        closed = bool(path.gripper_closed[i])
        target_ap = pinch_ap if closed else open_ap
        aperture += np.clip(target_ap - aperture, -APERTURE_RATE * CONTROL_DT, APERTURE_RATE * CONTROL_DT)
        hand_pose = hand_model.hand_pose_from_ee(path.poses[i])
        world.set_hand(hand_pose)
        if step < len(path.times):
            for kind, obj in events.get(step, []):
                world.hand_grip(obj, kind == "attach")
        if step % STEPS_PER_FRAME == 0:
            log.timestamps.append(step * CONTROL_DT)
            log.ee_poses.append(path.poses[i].copy())
            log.hand_poses.append(hand_pose)
            log.apertures.append(float(aperture))
            log.gripper_closed.append(closed)
            log.gripper_width.append(float(aperture))
            log.object_poses.append(task.object_poses(world))
            if on_frame:
                on_frame(world, log)
        world.step_control(None, None)
    for obj in task.graspable_objects:
        world.hand_grip(obj, False)
    for _ in range(10):
        world.step_control(None, None)
    log.success = task.success(world, state)
    return log
