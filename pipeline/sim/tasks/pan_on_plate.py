"""Pan On Plate: pick a frying pan up by its handle and put it down on a plate."""

from __future__ import annotations

import mujoco
import numpy as np

from pipeline.sim.motion import Waypoint, pose, top_down
from pipeline.sim.tasks.base import HumanStrategy, Task, set_free_body, tilt_deg, yaw_quat

PLATE_XY = np.array([0.5, 0.22])
PLATE_RADIUS, PLATE_HALF_HEIGHT = 0.1, 0.006
PAN_RADIUS, PAN_HALF_HEIGHT = 0.07, 0.02
HANDLE_HALF = (0.05, 0.012, 0.01)
HANDLE_COLOR = [0.15, 0.6, 0.25, 1]
HANDLE_Z = 0.03  # handle centre above the pan's base centre height
GRASP_ALONG_HANDLE = PAN_RADIUS + 0.035
SUCCESS_RADIUS = 0.05


def _handle_dir(state: dict) -> np.ndarray:
    return np.array([np.cos(state["pan_yaw"]), np.sin(state["pan_yaw"])])


def _grasp_xy(state: dict) -> np.ndarray:
    return np.asarray(state["pan_xy"]) + GRASP_ALONG_HANDLE * _handle_dir(state)


def _gripper_yaw(state: dict) -> float:
    """x_E along the handle; of the two choices take the one nearer the Panda's neutral wrist."""
    yaw = float(state["pan_yaw"])
    yaw = (yaw + np.pi / 2) % np.pi - np.pi / 2
    return yaw


def _top_down_pick_place(state: dict, rng: np.random.Generator, *, lift: float = 0.15, along: float | None = None,
                         z_grasp: float | None = None) -> list[Waypoint]:
    """The expert's pick and place (defaults); `along` (grasp distance from the pan's centre along the handle) and
    `z_grasp` (TCP height at the grasp) are the v5 human's variations."""
    rot = top_down(_gripper_yaw(state))
    grasp = _grasp_xy(state) if along is None else np.asarray(state["pan_xy"]) + along * _handle_dir(state)
    offset = grasp - np.asarray(state["pan_xy"])
    place = PLATE_XY + offset
    if z_grasp is None:
        z_grasp = PAN_HALF_HEIGHT + HANDLE_Z
        z_place = 2 * PLATE_HALF_HEIGHT + PAN_HALF_HEIGHT + HANDLE_Z + 0.006
    else:  # the pan's height relative to the TCP is kept from the grasp to the release
        z_place = 2 * PLATE_HALF_HEIGHT + z_grasp + 0.006
    return [
        Waypoint(pose([*grasp, z_grasp + 0.12], rot), 1.8, False),
        Waypoint(pose([*grasp, z_grasp], rot), 0.9, False, hold=0.1),
        Waypoint(pose([*grasp, z_grasp], rot), 0.4, True, hold=0.2, attach="pan"),
        Waypoint(pose([*grasp, lift], rot), 0.9, True),
        Waypoint(pose([*place, lift], rot), 1.5, True),
        Waypoint(pose([*place, z_place], rot), 0.9, True, hold=0.1),
        Waypoint(pose([*place, z_place], rot), 0.4, False, hold=0.2, release="pan"),
        Waypoint(pose([*place, z_place + 0.12], rot), 0.8, False),
    ]


def _top_down_handle(task: "PanOnPlate", state: dict, rng: np.random.Generator) -> list[Waypoint]:
    return _top_down_pick_place(state, rng, lift=float(rng.uniform(0.13, 0.18)))


def _side_grasp_low(task: "PanOnPlate", state: dict, rng: np.random.Generator) -> list[Waypoint]:
    """Pinch the pan's rim from the side, low against the table, thumb under and fingers over the rim."""
    pan = np.asarray(state["pan_xy"])
    side = float(state["pan_yaw"]) + np.pi / 2 * (1 if rng.random() < 0.5 else -1)
    radial = np.array([np.cos(side), np.sin(side)])
    rim = pan + radial * (PAN_RADIUS - 0.01)
    # Approach horizontally toward the pan centre; finger opening axis vertical.
    z_e = -np.array([radial[0], radial[1], 0.0])
    y_e = np.array([0.0, 0.0, 1.0])
    x_e = np.cross(y_e, z_e)
    rot = np.stack([x_e, y_e, z_e], axis=1)
    z_grip = PAN_HALF_HEIGHT * 1.6
    out = pan + radial * (PAN_RADIUS + 0.08)
    offset = rim - pan
    place = PLATE_XY + offset
    lift = float(rng.uniform(0.1, 0.15))
    z_place = 2 * PLATE_HALF_HEIGHT + PAN_HALF_HEIGHT * 1.6 + 0.006
    return [
        Waypoint(pose([*out, z_grip + 0.05], rot), 1.5, False),
        Waypoint(pose([*out, z_grip], rot), 0.6, False),
        Waypoint(pose([*rim, z_grip], rot), 0.8, False, hold=0.1),
        Waypoint(pose([*rim, z_grip], rot), 0.4, True, hold=0.2, attach="pan"),
        Waypoint(pose([*rim, lift], rot), 0.9, True),
        Waypoint(pose([*place, lift], rot), 1.4, True),
        Waypoint(pose([*place, z_place], rot), 0.9, True, hold=0.1),
        Waypoint(pose([*place, z_place], rot), 0.4, False, hold=0.2, release="pan"),
        Waypoint(pose([*(place + radial * 0.1), z_place + 0.05], rot), 0.8, False),
    ]


def _wide_grasp(state: dict, rng: np.random.Generator, lift: float) -> list[Waypoint]:
    """v5, infeasible: the hand spans the pan's body at its rim (0.15 m, wider than the Panda's 0.08 m opening)."""
    rot = top_down(_gripper_yaw(state))  # the opening axis across the handle direction
    centre = np.asarray(state["pan_xy"])
    z_grip = 2 * PAN_HALF_HEIGHT - 0.005
    z_place = 2 * PLATE_HALF_HEIGHT + z_grip + 0.006
    return [
        Waypoint(pose([*centre, z_grip + 0.12], rot), 1.8, False),
        Waypoint(pose([*centre, z_grip], rot), 0.9, False, hold=0.1),
        Waypoint(pose([*centre, z_grip], rot), 0.4, True, hold=0.2, attach="pan"),
        Waypoint(pose([*centre, lift], rot), 0.9, True),
        Waypoint(pose([*PLATE_XY, lift], rot), 1.5, True),
        Waypoint(pose([*PLATE_XY, z_place], rot), 0.9, True, hold=0.1),
        Waypoint(pose([*PLATE_XY, z_place], rot), 0.4, False, hold=0.2, release="pan"),
        Waypoint(pose([*PLATE_XY, z_place + 0.12], rot), 0.8, False),
    ]


WIDE_GRASP_APERTURE = 2 * PAN_RADIUS + 0.01


def _human_plan_v5(state: dict, rng: np.random.Generator, variant: str) -> list[Waypoint]:
    """The v5 human's base plans (pipeline.sim.human_v5): "feasible", "low_contact" or "wide_grasp"."""
    lift = float(rng.uniform(0.13, 0.18))
    if variant == "wide_grasp":
        return _wide_grasp(state, rng, lift)
    along = GRASP_ALONG_HANDLE + float(rng.uniform(-0.025, 0.035))
    z_grasp = float(rng.uniform(0.0, 0.012)) if variant == "low_contact" else None
    return _top_down_pick_place(state, rng, lift=lift, along=along, z_grasp=z_grasp)


class PanOnPlate(Task):
    name = "pan_on_plate"
    objects = ("pan", "plate")
    graspable_objects = ("pan",)
    episode_seconds = 9.5
    strategies = (
        HumanStrategy("top_down_handle", True, "pinches the handle from above, as the robot does",
                      _top_down_handle, hand_contacts=False),
        HumanStrategy("side_grasp_low", False, "grabs the rim from the side, low against the table",
                      _side_grasp_low, hand_contacts=False),
    )

    # v5 human (pipeline.sim.human_v5)
    v5_feasible = "top_down_handle"
    v5_gross = ("side_grasp_low",)
    v5_variants = ("low_contact", "wide_grasp")
    v5_wide_aperture = WIDE_GRASP_APERTURE

    def human_plan_v5(self, state: dict, rng: np.random.Generator, variant: str) -> list[Waypoint]:
        return _human_plan_v5(state, rng, variant)

    def build(self, spec: mujoco.MjSpec) -> None:
        pan = spec.worldbody.add_body(name="pan", pos=[0.5, -0.1, PAN_HALF_HEIGHT])
        pan.add_freejoint(name="pan_free")
        color = [0.8, 0.25, 0.1, 1]
        pan.add_geom(name="pan_base", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[PAN_RADIUS, PAN_HALF_HEIGHT, 0],
                     rgba=color, mass=0.15, friction=[0.6, 0.02, 0.001])
        # A green silicone handle: a colour of its own lets perception find the handle, so the pan's yaw.
        pan.add_geom(name="pan_handle", type=mujoco.mjtGeom.mjGEOM_BOX,
                     pos=[PAN_RADIUS + HANDLE_HALF[0] - 0.005, 0, HANDLE_Z], size=list(HANDLE_HALF), rgba=HANDLE_COLOR,
                     mass=0.03, friction=[1.5, 0.05, 0.001], condim=4)
        plate = spec.worldbody.add_body(name="plate", pos=[*PLATE_XY, PLATE_HALF_HEIGHT])
        plate.add_geom(name="plate_geom", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                       size=[PLATE_RADIUS, PLATE_HALF_HEIGHT, 0], rgba=[0.2, 0.45, 0.9, 1], contype=1, conaffinity=7)

    def sample_state(self, rng: np.random.Generator, distribution: str) -> dict:
        if distribution == "narrow":
            xy = [rng.uniform(0.48, 0.52), rng.uniform(-0.14, -0.11)]
            yaw = np.pi + rng.uniform(-0.15, 0.15)
        else:
            xy = [rng.uniform(0.42, 0.6), rng.uniform(-0.2, -0.04)]
            yaw = np.pi + rng.uniform(-0.9, 0.9)
        return {"pan_xy": [float(v) for v in xy], "pan_yaw": float(yaw)}

    def apply_state(self, world, state: dict) -> None:
        set_free_body(world, "pan", [*state["pan_xy"], PAN_HALF_HEIGHT + 1e-4], yaw_quat(state["pan_yaw"]))

    def success(self, world, state: dict) -> bool:
        pan = world.body_pose("pan")
        upright = tilt_deg(pan) < 15
        resting = pan[2, 3] < 2 * PLATE_HALF_HEIGHT + PAN_HALF_HEIGHT + 0.01
        return bool(upright and resting and np.linalg.norm(pan[:2, 3] - PLATE_XY) < SUCCESS_RADIUS)

    def expert_plan(self, world, state: dict, rng: np.random.Generator) -> list[Waypoint]:
        return _top_down_pick_place(state, rng)
