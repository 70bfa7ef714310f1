"""Push Plate: slide a plate across the table until it sits between a fork and a knife."""

from __future__ import annotations

import mujoco
import numpy as np

from pipeline.sim.motion import Waypoint, pose, top_down
from pipeline.sim.tasks.base import HumanStrategy, Task, set_free_body, tilt_deg

TARGET = np.array([0.5, 0.2])
PLATE_RADIUS, PLATE_HALF_HEIGHT = 0.08, 0.018
SUCCESS_RADIUS = 0.04
PUSH_HEIGHT = 0.022  # TCP height while pushing: fingertips ~1 cm above the table
STAGING_DISTANCE = 0.11  # the final push starts this far in front of the slot


def _push_direction(state: dict) -> np.ndarray:
    start = np.asarray(state["plate_xy"])
    d = TARGET - start
    return d / np.linalg.norm(d)


def _push_segment(start: np.ndarray, goal: np.ndarray, rot_for, *, speed: float, lateral: float,
                  height: float, first: bool) -> list[Waypoint]:
    """Waypoints that push a plate centred at `start` in a straight line until it is centred at `goal`."""
    d = (goal - start) / max(np.linalg.norm(goal - start), 1e-9)
    perp = np.array([-d[1], d[0]])
    # x_E = -d: the hand's fingers (-x_E) point along the push, the wrist stays behind.
    rot = rot_for(float(np.arctan2(d[1], d[0])) + np.pi)
    behind = start - d * (PLATE_RADIUS + 0.03) + perp * lateral
    contact_end = goal - d * (PLATE_RADIUS + 0.008) + perp * lateral
    dist = float(np.linalg.norm(contact_end - behind))
    return [
        Waypoint(pose([*behind, 0.12], rot), (1.8 if first else 1.0) / speed, True),
        Waypoint(pose([*behind, height], rot), 0.8 / speed, True, hold=0.1),
        Waypoint(pose([*contact_end, height], rot), max(0.6, dist / 0.12) / speed, True, hold=0.2),
        Waypoint(pose([*(contact_end - d * 0.04), 0.12], rot), 0.7 / speed, True),
    ]


def _push_waypoints(state: dict, rng: np.random.Generator, *, speed: float = 1.0, lateral: float = 0.0,
                    rot_for=top_down, height: float = PUSH_HEIGHT) -> list[Waypoint]:
    """Two straight pushes: first to a staging point in front of the slot, then straight into it."""
    start = np.asarray(state["plate_xy"])
    staging = np.array([TARGET[0], TARGET[1] - STAGING_DISTANCE])
    out: list[Waypoint] = []
    if np.linalg.norm(staging - start) > 0.02:
        out += _push_segment(start, staging, rot_for, speed=speed, lateral=lateral, height=height, first=True)
    out += _push_segment(staging, TARGET, rot_for, speed=speed, lateral=lateral, height=height, first=not out)
    return out


def _fingertip_push(task: "PushPlate", state: dict, rng: np.random.Generator) -> list[Waypoint]:
    return _push_waypoints(state, rng, speed=1.0, lateral=float(rng.uniform(-0.01, 0.01)))


def _scoop_and_carry(task: "PushPlate", state: dict, rng: np.random.Generator) -> list[Waypoint]:
    """Slide the flat fingers under the plate's rim, lift it and carry it over: palm up, at table height."""
    start = np.asarray(state["plate_xy"])
    d = _push_direction(state)
    # Palm up, fingers pointing along d: z_E (palm normal) = +z, y_E across, x_E = -(finger direction).
    z_e = np.array([0.0, 0.0, 1.0])
    x_e = -np.array([d[0], d[1], 0.0])
    y_e = np.cross(z_e, x_e)
    rot = np.stack([x_e, y_e, z_e], axis=1)
    under = start - d * (PLATE_RADIUS - 0.03)
    # The stylized hand holds its pinch 5 cm in front of the palm: with the palm up, the grasp point
    # sits 5 cm above the table so the palm slides along the table top under the rim.
    scoop_h = 0.055
    lift_h = scoop_h + float(rng.uniform(0.08, 0.12))
    return [
        Waypoint(pose([*(start - d * (PLATE_RADIUS + 0.12)), scoop_h + 0.05], rot), 1.2, False),
        Waypoint(pose([*(start - d * (PLATE_RADIUS + 0.05)), scoop_h], rot), 0.8, False),
        Waypoint(pose([*under, scoop_h], rot), 0.6, True, hold=0.15, attach="plate"),
        Waypoint(pose([*under, lift_h], rot), 0.8, True),
        Waypoint(pose([*(TARGET - d * (PLATE_RADIUS - 0.03)), lift_h], rot), 1.2, True),
        Waypoint(pose([*(TARGET - d * (PLATE_RADIUS - 0.03)), scoop_h], rot), 0.8, True,
                 hold=0.1, release="plate"),
        Waypoint(pose([*(TARGET - d * (PLATE_RADIUS + 0.1)), scoop_h], rot), 0.8, False),
    ]


def _human_plan_v5(state: dict, rng: np.random.Generator, variant: str) -> list[Waypoint]:
    """The v5 human's base plans (pipeline.sim.human_v5): "feasible" or "low_contact" (fingertips on the table)."""
    height = float(rng.uniform(0.0, 0.012)) if variant == "low_contact" else PUSH_HEIGHT
    return _push_waypoints(state, rng, lateral=float(rng.uniform(-0.03, 0.03)), height=height)


class PushPlate(Task):
    name = "push_plate"
    objects = ("plate", "fork", "knife")
    graspable_objects = ("plate",)
    episode_seconds = 9.0
    strategies = (
        HumanStrategy("fingertip_push", True, "pushes the rim with the fingertips, as the robot does",
                      _fingertip_push, weight=1.0),
        HumanStrategy("scoop_and_carry", False, "slides the fingers under the plate and carries it, palm up",
                      _scoop_and_carry, weight=1.0, hand_contacts=False),
    )

    # v5 human (pipeline.sim.human_v5)
    v5_feasible = "fingertip_push"
    v5_gross = ("scoop_and_carry",)
    v5_variants = ("low_contact",)

    def human_plan_v5(self, state: dict, rng: np.random.Generator, variant: str) -> list[Waypoint]:
        return _human_plan_v5(state, rng, variant)

    def build(self, spec: mujoco.MjSpec) -> None:
        plate = spec.worldbody.add_body(name="plate", pos=[0.5, 0.0, PLATE_HALF_HEIGHT])
        plate.add_freejoint(name="plate_free")
        plate.add_geom(name="plate_geom", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                       size=[PLATE_RADIUS, PLATE_HALF_HEIGHT, 0], rgba=[0.2, 0.45, 0.9, 1], mass=0.35,
                       friction=[0.35, 0.01, 0.001], condim=4)
        for name, dx, rgba in (("fork", -0.135, [0.75, 0.75, 0.2, 1]), ("knife", 0.135, [0.65, 0.2, 0.75, 1])):
            body = spec.worldbody.add_body(name=name, pos=[TARGET[0] + dx, TARGET[1], 0.004])
            body.add_geom(name=f"{name}_geom", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.012, 0.09, 0.004],
                          rgba=rgba, contype=1, conaffinity=7)

    def sample_state(self, rng: np.random.Generator, distribution: str) -> dict:
        if distribution == "narrow":
            xy = [rng.uniform(0.48, 0.52), rng.uniform(-0.06, -0.03)]
        else:
            xy = [rng.uniform(0.38, 0.62), rng.uniform(-0.16, 0.04)]
        return {"plate_xy": [float(v) for v in xy]}

    def apply_state(self, world, state: dict) -> None:
        set_free_body(world, "plate", [*state["plate_xy"], PLATE_HALF_HEIGHT])

    def success(self, world, state: dict) -> bool:
        plate = world.body_pose("plate")
        on_table = plate[2, 3] < PLATE_HALF_HEIGHT + 0.01 and tilt_deg(plate) < 10
        return bool(on_table and np.linalg.norm(plate[:2, 3] - TARGET) < SUCCESS_RADIUS)

    def expert_plan(self, world, state: dict, rng: np.random.Generator) -> list[Waypoint]:
        return _push_waypoints(state, rng)
