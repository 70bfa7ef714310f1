"""Bottle Upright: pick up a bottle lying on its side and stand it upright on the table.

Simplifications: the bottle is a solid body cylinder with a narrower neck and a cap (primitive
geoms, no liquid); it lies on its body cylinder, the neck pointing along `neck_yaw`. Success: the
bottle stands on its base (axis within 15 deg of vertical, base on the table) once let go.
The robot pinches the body across its axis from above, lifts, turns the wrist 90 deg about the
finger opening axis so the neck rises, and sets the bottle down; the gripper then approaches
horizontally along the bottle's original neck direction, so the neck points sideways (72-100 deg off the
robot's forward axis): nearer the forward axis the Panda's IK swings through its null space mid-turn.
"""

from __future__ import annotations

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.sim.motion import Waypoint, pose, top_down
from pipeline.sim.tasks.base import HumanStrategy, Task, set_free_body, tilt_deg

BODY_RADIUS, BODY_HALF = 0.03, 0.07  # body cylinder; the bottle frame sits at its centre, z toward the neck
NECK_RADIUS, NECK_HALF = 0.013, 0.03
CAP_RADIUS, CAP_HALF = 0.015, 0.01
GRASP_Z = BODY_RADIUS + 0.004  # TCP height for the top-down pinch of the lying bottle
LIFT_Z = 0.19  # TCP height while turning: the base swings BODY_HALF below the TCP
UPRIGHT_TILT_DEG = 15.0
TURN_SECONDS = 2.4  # the wrist turn; faster, the Panda's IK lags it by centimetres


def _neck_dir(state: dict) -> np.ndarray:
    return np.array([np.cos(state["neck_yaw"]), np.sin(state["neck_yaw"]), 0.0])


def _grasp_frames(state: dict, along: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(grasp xy, top-down pinch rotation, upright rotation) for a pinch `along` m from the body centre.

    x_E lies along the bottle axis; turning about y_E by +-90 deg brings the neck up, so the upright
    gripper approaches along the neck direction. The sign of x_E (measured on the Panda's IK) is the
    neck for a neck pointing left and the base for one pointing right, mirroring the wrist.
    """
    yaw = float(state["neck_yaw"])
    gripper_yaw = yaw if yaw >= 0 else yaw + np.pi
    neck_along_x = np.cos(gripper_yaw - yaw) > 0
    pinch = top_down(gripper_yaw)
    turn = Rotation.from_euler("y", 90.0 if neck_along_x else -90.0, degrees=True).as_matrix()
    grasp_xy = np.asarray(state["bottle_xy"]) + along * _neck_dir(state)[:2]
    return grasp_xy, pinch, pinch @ turn


def _pinch_and_turn(state: dict, *, along: float = 0.0, lift: float = LIFT_Z, drop: float = 0.004,
                    grasp_z: float = GRASP_Z) -> list[Waypoint]:
    grasp, pinch, upright = _grasp_frames(state, along)
    # Upright, the grasp point sits BODY_HALF + along above the base, on the bottle's axis.
    axis_offset = (grasp_z - BODY_RADIUS) * upright[:, 2]  # TCP stood this far off the axis along z_E
    stand_xy = grasp - axis_offset[:2]
    stand_z = BODY_HALF + along + drop
    back = -upright[:, 2]
    return [
        Waypoint(pose([*grasp, grasp_z + 0.13], pinch), 1.8, False),
        Waypoint(pose([*grasp, grasp_z], pinch), 0.9, False, hold=0.1),
        Waypoint(pose([*grasp, grasp_z], pinch), 0.4, True, hold=0.25, attach="bottle"),
        Waypoint(pose([*grasp, lift], pinch), 1.0, True),
        Waypoint(pose([*stand_xy, lift], upright), TURN_SECONDS, True, hold=0.1),
        Waypoint(pose([*stand_xy, stand_z], upright), 1.0, True, hold=0.1),
        Waypoint(pose([*stand_xy, stand_z], upright), 0.4, False, hold=0.2, release="bottle"),
        Waypoint(pose([*(stand_xy + 0.1 * back[:2]), stand_z + 0.02], upright), 0.8, False),
    ]


def _pinch_and_turn_human(task: "BottleUpright", state: dict, rng: np.random.Generator) -> list[Waypoint]:
    return _pinch_and_turn(state, along=float(rng.uniform(-0.015, 0.015)), lift=float(rng.uniform(0.18, 0.22)))


def _palm_cradle(task: "BottleUpright", state: dict, rng: np.random.Generator) -> list[Waypoint]:
    """Slides the open hand under the lying bottle, palm up, lifts it cradled and tips it upright in the palm.

    Palm up at table height needs the Panda's hand (which sits behind the TCP along -z_E) below the
    table: the pose is beyond the arm's joint limits.
    """
    neck = _neck_dir(state)
    side = np.cross([0.0, 0.0, 1.0], neck)  # the hand slides in across the bottle, from this side
    if rng.random() < 0.5:
        side = -side
    centre = np.asarray(state["bottle_xy"]) + float(rng.uniform(-0.01, 0.01)) * neck[:2]
    # Palm up (z_E = +z), fingers (-x_E) pointing across the bottle toward -side.
    cradle = np.stack([side, np.cross([0.0, 0.0, 1.0], side), [0.0, 0.0, 1.0]], axis=1)
    # Tip it upright: rotate the hand 90 deg about the horizontal axis across the bottle, neck rising.
    tip = Rotation.from_rotvec(np.pi / 2 * np.cross(neck, [0.0, 0.0, 1.0])).as_matrix() @ cradle
    below = BODY_RADIUS  # TCP at the bottle's axis, the palm just under it
    lift = float(rng.uniform(0.16, 0.2))
    return [
        Waypoint(pose([*(centre + side[:2] * 0.15), 0.05], cradle), 1.4, False),
        Waypoint(pose([*(centre + side[:2] * 0.08), below], cradle), 0.7, False),
        Waypoint(pose([*centre, below], cradle), 0.7, True, hold=0.15, attach="bottle"),
        Waypoint(pose([*centre, lift], cradle), 0.9, True),
        Waypoint(pose([*centre, lift], tip), 1.2, True, hold=0.1),
        Waypoint(pose([*centre, BODY_HALF + 0.004], tip), 1.0, True, hold=0.1, release="bottle"),
        Waypoint(pose([*(centre + side[:2] * 0.12), BODY_HALF + 0.03], tip), 0.8, False),
    ]


def _human_plan_v5(state: dict, rng: np.random.Generator, variant: str) -> list[Waypoint]:
    """The v5 human's base plans (pipeline.sim.human_v5): "feasible" or "low_contact"."""
    along, lift = float(rng.uniform(-0.03, 0.03)), float(rng.uniform(0.18, 0.22))
    grasp_z = float(rng.uniform(0.0, 0.012)) if variant == "low_contact" else GRASP_Z
    return _pinch_and_turn(state, along=along, lift=lift, grasp_z=grasp_z)


class BottleUpright(Task):
    name = "bottle_upright"
    objects = ("bottle",)
    graspable_objects = ("bottle",)
    episode_seconds = 10.0
    strategies = (
        HumanStrategy("pinch_and_turn", True,
                      "pinches the body from above, lifts it and turns the wrist, as the robot does",
                      _pinch_and_turn_human, hand_contacts=False),
        HumanStrategy("palm_cradle", False, "scoops the bottle up palm up and tips it upright in the palm",
                      _palm_cradle, hand_contacts=False),
    )

    # v5 human (pipeline.sim.human_v5)
    v5_feasible = "pinch_and_turn"
    v5_gross = ("palm_cradle",)
    v5_variants = ("low_contact",)

    def human_plan_v5(self, state: dict, rng: np.random.Generator, variant: str) -> list[Waypoint]:
        return _human_plan_v5(state, rng, variant)

    def build(self, spec: mujoco.MjSpec) -> None:
        bottle = spec.worldbody.add_body(name="bottle", pos=[0.5, 0.0, BODY_RADIUS])
        bottle.add_freejoint(name="bottle_free")
        cyl = mujoco.mjtGeom.mjGEOM_CYLINDER
        glass = [0.1, 0.75, 0.7, 1]  # teal
        # Rolling friction keeps the lying cylinder from rolling away on its own; stiff contacts keep the
        # fast-closing fingers from sinking into it.
        kw = dict(type=cyl, condim=6, friction=[1.0, 0.01, 0.0005], solref=[0.004, 1.0],
                  solimp=[0.95, 0.99, 0.001, 0.5, 2])
        bottle.add_geom(name="bottle_body", size=[BODY_RADIUS, BODY_HALF, 0], rgba=glass, mass=0.18, **kw)
        bottle.add_geom(name="bottle_neck", pos=[0, 0, BODY_HALF + NECK_HALF], size=[NECK_RADIUS, NECK_HALF, 0],
                        rgba=glass, mass=0.02, **kw)
        bottle.add_geom(name="bottle_cap", pos=[0, 0, BODY_HALF + 2 * NECK_HALF + CAP_HALF],
                        size=[CAP_RADIUS, CAP_HALF, 0], rgba=[0.1, 0.1, 0.55, 1], mass=0.005, **kw)

    def sample_state(self, rng: np.random.Generator, distribution: str) -> dict:
        if distribution == "narrow":
            xy = [rng.uniform(0.48, 0.52), rng.uniform(-0.03, 0.03)]
            yaw = rng.uniform(1.45, 1.6)
        else:
            xy = [rng.uniform(0.45, 0.58), rng.uniform(-0.15, 0.15)]
            yaw = rng.choice([-1.0, 1.0]) * rng.uniform(1.25, 1.75)
        return {"bottle_xy": [float(v) for v in xy], "neck_yaw": float(yaw)}

    def apply_state(self, world, state: dict) -> None:
        # Lying: the bottle's z axis (toward the neck) horizontal along neck_yaw.
        lying = Rotation.from_rotvec([0.0, 0.0, state["neck_yaw"]]) * Rotation.from_rotvec([0.0, np.pi / 2, 0.0])
        x, y, z, w = lying.as_quat()
        set_free_body(world, "bottle", [*state["bottle_xy"], BODY_RADIUS + 1e-4], [w, x, y, z])
        mujoco.mj_forward(world.model, world.data)

    def success(self, world, state: dict) -> bool:
        bottle = world.body_pose("bottle")
        upright = tilt_deg(bottle) < UPRIGHT_TILT_DEG
        standing = abs(bottle[2, 3] - BODY_HALF) < 0.01
        return bool(upright and standing)

    def expert_plan(self, world, state: dict, rng: np.random.Generator) -> list[Waypoint]:
        return _pinch_and_turn(state)
