"""Task interface: objects, success predicate, narrow/wide initial-state distributions, the robot
expert's waypoint plan, and the simulated human's strategies."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import mujoco
import numpy as np

from pipeline.sim.motion import Waypoint

DISTRIBUTIONS = ("narrow", "wide")  # narrow: robot demos; wide: human demos and evaluation


@dataclass(frozen=True)
class HumanStrategy:
    name: str
    intended_feasible: bool  # what the strategy is designed to be; the label comes from replay
    description: str
    plan: Callable[["Task", dict, np.random.Generator], list[Waypoint]]
    weight: float = 1.0
    speed_range: tuple[float, float] = (0.8, 1.25)  # >1 = faster than nominal
    hand_contacts: bool = True  # False: the hand only moves objects through its grip (no pushing)


class Task:
    name: str = ""
    objects: tuple[str, ...] = ()  # task objects (segmentation ids 1..n in this order)
    graspable_objects: tuple[str, ...] = ()  # objects the human hand may weld to
    episode_seconds: float = 8.0
    settle_seconds: float = 0.6
    strategies: tuple[HumanStrategy, ...] = ()
    # Human demos v5 (pipeline.sim.human_v5): the v4 feasible strategy whose plan the v5 human varies, the v4
    # gross infeasible strategies kept, the task's own subtle variants of `human_plan_v5`, and the hand's
    # aperture for "wide_grasp" (m).
    v5_feasible: str = ""
    v5_gross: tuple[str, ...] = ()
    v5_variants: tuple[str, ...] = ()
    v5_wide_aperture: float | None = None

    def build(self, spec: mujoco.MjSpec) -> None:
        raise NotImplementedError

    def sample_state(self, rng: np.random.Generator, distribution: str) -> dict:
        raise NotImplementedError

    def apply_state(self, world, state: dict) -> None:
        raise NotImplementedError

    def success(self, world, state: dict) -> bool:
        raise NotImplementedError

    def expert_plan(self, world, state: dict, rng: np.random.Generator) -> list[Waypoint]:
        raise NotImplementedError

    def human_plan_v5(self, state: dict, rng: np.random.Generator, variant: str) -> list[Waypoint]:
        """The v5 human's base plan: "feasible" (the human form of the v4 feasible strategy) or a subtle variant."""
        raise NotImplementedError(f"task {self.name!r} has no v5 human plans")

    def strategy(self, name: str) -> HumanStrategy:
        for s in self.strategies:
            if s.name == name:
                return s
        raise KeyError(f"task {self.name!r} has no human strategy {name!r}")

    def object_poses(self, world) -> dict[str, np.ndarray]:
        """Pose (4x4) of every task object, for ground truth."""
        return {obj: world.body_pose(obj) for obj in self.objects}


def set_free_body(world, body: str, position, quat=(1.0, 0.0, 0.0, 0.0)) -> None:
    joint = world.model.body(body).jntadr[0]
    adr = world.model.jnt_qposadr[joint]
    world.data.qpos[adr:adr + 3] = position
    world.data.qpos[adr + 3:adr + 7] = quat
    dof = world.model.jnt_dofadr[joint]
    world.data.qvel[dof:dof + 6] = 0.0


def set_mocap_body(world, body: str, position, quat=(1.0, 0.0, 0.0, 0.0)) -> None:
    mocap = world.model.body_mocapid[world.model.body(body).id]
    world.data.mocap_pos[mocap] = position
    world.data.mocap_quat[mocap] = quat


def yaw_quat(yaw: float) -> list[float]:
    return [float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))]


def tilt_deg(pose: np.ndarray) -> float:
    """Angle between the body's z axis and world up."""
    return float(np.degrees(np.arccos(np.clip(pose[2, 2], -1.0, 1.0))))
