"""Mug On Rack: pick up a mug and put it on the rack so that the rack's peg passes through its handle.

Simplifications: threading a real handle onto an inclined peg needs a precise, contact-rich slide.
Here the mug is a solid cylinder whose handle is a flat rectangular ring of three boxes lying in the
table plane at mid-height (a "D-ring" whose opening faces up), and the rack is a single vertical peg
on a small foot. Putting the mug on the rack means lowering it so the peg threads the handle's opening
and the mug stands on the table beside the peg. Success is judged by geometry: the mug upright and
resting on the table, with the peg's axis inside the handle opening.
The robot pinches the mug body from above (finger opening axis across the handle direction), lifts it
over the peg, lowers it and lets go; the mug's yaw is kept, so only the placement point depends on it.
"""

from __future__ import annotations

import mujoco
import numpy as np

from pipeline.sim.motion import Waypoint, pose, top_down
from pipeline.sim.tasks.base import HumanStrategy, Task, set_free_body, tilt_deg, yaw_quat

MUG_RADIUS, MUG_HALF = 0.032, 0.045  # the mug frame sits at the body's centre, handle along +x
HANDLE_COLOR = [0.15, 0.35, 0.9, 1]
HANDLE_Z = -0.005  # handle ring height in the mug frame
BAR_HALF = 0.004  # half thickness of the ring's bars (in the table plane)
BAR_HALF_HEIGHT = 0.006
RACK_XY = np.array([0.5, 0.2])
# A 20 mm peg (real mug-tree pegs are 12-20 mm), 6 cm taller than the mug: a 12 mm, 10 cm peg was 3-4 px
# wide at 640x480 and mostly hidden once the mug stood beside it, so a pixel of colour bleed on each edge
# cost the colour segmenter ~10 % IoU (0.84 against the 0.9 target).
PEG_RADIUS, PEG_HEIGHT = 0.010, 0.15
PEG_CLEARANCE = 0.012  # gap between the centred peg and the opening's edges, on all four sides
FOOT_RADIUS = PEG_RADIUS + 0.006  # the foot stays 6 mm clear of the placed mug's wall
OPENING_HALF_WIDTH = PEG_RADIUS + PEG_CLEARANCE  # the ring's opening: across the handle direction ...
OPENING_OUTER = MUG_RADIUS + 2 * OPENING_HALF_WIDTH  # ... and from the mug wall out to this radius
OPENING_CENTRE = (MUG_RADIUS + OPENING_OUTER) / 2
GRIP_BELOW_RIM = 0.028  # TCP this far below the mug's rim for the top-down pinch
CARRY_Z = PEG_HEIGHT + 0.13  # TCP height while carrying: the mug's base clears the peg's top by 6.8 cm
RESTING_TOL = 0.01


def _handle_dir(state: dict) -> np.ndarray:
    return np.array([np.cos(state["mug_yaw"]), np.sin(state["mug_yaw"])])


def _place_xy(state: dict) -> np.ndarray:
    """Mug centre at which the peg sits in the middle of the handle opening."""
    return RACK_XY - OPENING_CENTRE * _handle_dir(state)


def _gripper_yaw(state: dict) -> float:
    """x_E along the handle (y_E across it, clear of the ring); the choice nearer the neutral wrist."""
    return (float(state["mug_yaw"]) + np.pi / 2) % np.pi - np.pi / 2


def _pinch_body(state: dict, *, carry: float = CARRY_Z, grip_below_rim: float = GRIP_BELOW_RIM,
                drop: float = 0.004, offset: float = 0.0) -> list[Waypoint]:
    """The expert's pinch (defaults); `offset` (m along the handle direction, the v5 human's) moves the TCP off
    the mug's axis at the grasp and by the same vector at the place."""
    rot = top_down(_gripper_yaw(state))
    start = np.asarray(state["mug_xy"])
    place = _place_xy(state)
    if offset:
        start = start + offset * _handle_dir(state)
        place = place + offset * _handle_dir(state)
    z_grip = 2 * MUG_HALF - grip_below_rim
    return [
        Waypoint(pose([*start, z_grip + 0.12], rot), 1.8, False),
        Waypoint(pose([*start, z_grip], rot), 0.9, False, hold=0.1),
        Waypoint(pose([*start, z_grip], rot), 0.4, True, hold=0.25, attach="mug"),
        Waypoint(pose([*start, carry], rot), 1.0, True),
        Waypoint(pose([*place, carry], rot), 1.5, True, hold=0.1),
        Waypoint(pose([*place, z_grip + drop], rot), 1.1, True, hold=0.1),
        Waypoint(pose([*place, z_grip + drop], rot), 0.4, False, hold=0.2, release="mug"),
        Waypoint(pose([*place, z_grip + 0.12], rot), 0.8, False),
    ]


def _pinch_body_human(task: "MugOnRack", state: dict, rng: np.random.Generator) -> list[Waypoint]:
    return _pinch_body(state, carry=PEG_HEIGHT + float(rng.uniform(0.12, 0.16)),
                       grip_below_rim=float(rng.uniform(0.022, 0.032)))


def _handle_pinch_low(task: "MugOnRack", state: dict, rng: np.random.Generator) -> list[Waypoint]:
    """Pinches the handle's outer bar between thumb (under) and index (over), reaching in from the side.

    A horizontal approach with the finger opening axis vertical, 4 cm above the table: the Panda's
    hand is 20 cm across that axis, so the pose is beyond its joint limits or puts the hand in the table.
    """
    handle = np.array([*_handle_dir(state), 0.0])
    z_e = -handle  # approach horizontally toward the mug's centre
    y_e = np.array([0.0, 0.0, 1.0])
    rot = np.stack([np.cross(y_e, z_e), y_e, z_e], axis=1)
    bar = MUG_RADIUS + 2 * (OPENING_CENTRE - MUG_RADIUS) + BAR_HALF  # outer bar's distance from the centre
    z_bar = MUG_HALF + HANDLE_Z
    start = np.asarray(state["mug_xy"]) + bar * handle[:2]
    place = _place_xy(state) + bar * handle[:2]
    outside = start + 0.1 * handle[:2]
    carry = PEG_HEIGHT + float(rng.uniform(0.07, 0.11))
    return [
        Waypoint(pose([*outside, z_bar + 0.05], rot), 1.5, False),
        Waypoint(pose([*outside, z_bar], rot), 0.6, False),
        Waypoint(pose([*start, z_bar], rot), 0.8, False, hold=0.1),
        Waypoint(pose([*start, z_bar], rot), 0.4, True, hold=0.2, attach="mug"),
        Waypoint(pose([*start, carry], rot), 0.9, True),
        Waypoint(pose([*place, carry], rot), 1.4, True, hold=0.1),
        Waypoint(pose([*place, z_bar + 0.004], rot), 1.1, True, hold=0.1),
        Waypoint(pose([*place, z_bar + 0.004], rot), 0.4, False, hold=0.2, release="mug"),
        Waypoint(pose([*(place + 0.1 * handle[:2]), z_bar + 0.05], rot), 0.8, False),
    ]


WIDE_GRASP_APERTURE = OPENING_OUTER + 2 * BAR_HALF + MUG_RADIUS + 0.004  # far wall to the handle's outer bar


def _wide_grasp(state: dict, rng: np.random.Generator, carry: float) -> list[Waypoint]:
    """v5, infeasible: thumb on the far wall, index on the handle's outer bar (0.12 m, wider than the Panda's 0.08 m),
    at the ring's height."""
    handle = _handle_dir(state)
    # The opening axis y_E along the handle: top_down(yaw) has y_E at yaw - 90 deg; the choice nearer neutral.
    yaw = (float(state["mug_yaw"]) + np.pi / 2 + np.pi / 2) % np.pi - np.pi / 2
    rot = top_down(yaw)
    mid = (OPENING_OUTER + 2 * BAR_HALF - MUG_RADIUS) / 2
    start = np.asarray(state["mug_xy"]) + mid * handle
    place = _place_xy(state) + mid * handle
    z = MUG_HALF + HANDLE_Z
    return [
        Waypoint(pose([*start, z + 0.12], rot), 1.8, False),
        Waypoint(pose([*start, z], rot), 0.9, False, hold=0.1),
        Waypoint(pose([*start, z], rot), 0.4, True, hold=0.25, attach="mug"),
        Waypoint(pose([*start, carry], rot), 1.0, True),
        Waypoint(pose([*place, carry], rot), 1.5, True, hold=0.1),
        Waypoint(pose([*place, z + 0.004], rot), 1.1, True, hold=0.1),
        Waypoint(pose([*place, z + 0.004], rot), 0.4, False, hold=0.2, release="mug"),
        Waypoint(pose([*place, z + 0.12], rot), 0.8, False),
    ]


def _human_plan_v5(state: dict, rng: np.random.Generator, variant: str) -> list[Waypoint]:
    """The v5 human's base plans (pipeline.sim.human_v5): "feasible", "low_contact" or "wide_grasp"."""
    carry = PEG_HEIGHT + float(rng.uniform(0.12, 0.16))
    if variant == "wide_grasp":
        return _wide_grasp(state, rng, carry)
    if variant == "low_contact":
        grip_below_rim = 2 * MUG_HALF - float(rng.uniform(0.0, 0.012))
    else:
        grip_below_rim = float(rng.uniform(0.018, 0.036))
    return _pinch_body(state, carry=carry, grip_below_rim=grip_below_rim, offset=float(rng.uniform(-0.008, 0.008)))


class MugOnRack(Task):
    name = "mug_on_rack"
    objects = ("mug", "rack")
    graspable_objects = ("mug",)
    episode_seconds = 9.5
    strategies = (
        HumanStrategy("pinch_body", True, "pinches the mug body from above, as the robot does",
                      _pinch_body_human, hand_contacts=False),
        HumanStrategy("handle_pinch_low", False, "pinches the handle from the side, low against the table",
                      _handle_pinch_low, hand_contacts=False),
    )

    # v5 human (pipeline.sim.human_v5)
    v5_feasible = "pinch_body"
    v5_gross = ("handle_pinch_low",)
    v5_variants = ("low_contact", "wide_grasp")
    v5_wide_aperture = WIDE_GRASP_APERTURE

    def human_plan_v5(self, state: dict, rng: np.random.Generator, variant: str) -> list[Waypoint]:
        return _human_plan_v5(state, rng, variant)

    def build(self, spec: mujoco.MjSpec) -> None:
        mug = spec.worldbody.add_body(name="mug", pos=[0.5, -0.1, MUG_HALF])
        mug.add_freejoint(name="mug_free")
        color = [0.85, 0.15, 0.6, 1]  # magenta
        box = mujoco.mjtGeom.mjGEOM_BOX
        # Stiff contacts: the fast-closing fingers would otherwise sink deep into the mug's wall.
        kw = dict(rgba=color, friction=[1.0, 0.02, 0.001], condim=4, solref=[0.004, 1.0],
                  solimp=[0.95, 0.99, 0.001, 0.5, 2])
        mug.add_geom(name="mug_body", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[MUG_RADIUS, MUG_HALF, 0],
                     mass=0.22, **kw)
        mug.add_geom(name="mug_inside", type=mujoco.mjtGeom.mjGEOM_CYLINDER, pos=[0, 0, MUG_HALF],
                     size=[MUG_RADIUS - 0.005, 0.0005, 0], rgba=[0.25, 0.05, 0.15, 1], contype=0, conaffinity=0,
                     mass=0.001)
        side_centre = (MUG_RADIUS - 0.002 + OPENING_OUTER + 2 * BAR_HALF) / 2
        side_half = (OPENING_OUTER + 2 * BAR_HALF - MUG_RADIUS + 0.002) / 2
        # A blue handle: a colour of its own lets perception find the handle, so the mug's yaw.
        handle_kw = {**kw, "rgba": HANDLE_COLOR}
        for name, sign in (("left", 1), ("right", -1)):
            mug.add_geom(name=f"mug_handle_{name}", type=box,
                         pos=[side_centre, sign * (OPENING_HALF_WIDTH + BAR_HALF), HANDLE_Z],
                         size=[side_half, BAR_HALF, BAR_HALF_HEIGHT], mass=0.01, **handle_kw)
        mug.add_geom(name="mug_handle_outer", type=box, pos=[OPENING_OUTER + BAR_HALF, 0, HANDLE_Z],
                     size=[BAR_HALF, OPENING_HALF_WIDTH + 2 * BAR_HALF, BAR_HALF_HEIGHT], mass=0.01, **handle_kw)
        rack = spec.worldbody.add_body(name="rack", pos=[*RACK_XY, 0.0])
        rack_kw = dict(type=mujoco.mjtGeom.mjGEOM_CYLINDER, rgba=[0.5, 0.85, 0.1, 1], contype=1, conaffinity=7)
        rack.add_geom(name="rack_foot", pos=[0, 0, 0.003], size=[FOOT_RADIUS, 0.003, 0], **rack_kw)
        rack.add_geom(name="rack_peg", pos=[0, 0, PEG_HEIGHT / 2], size=[PEG_RADIUS, PEG_HEIGHT / 2, 0], **rack_kw)

    def sample_state(self, rng: np.random.Generator, distribution: str) -> dict:
        if distribution == "narrow":
            xy = [rng.uniform(0.48, 0.52), rng.uniform(-0.1, -0.07)]
            yaw = np.pi / 2 + rng.uniform(-0.15, 0.15)  # handle toward the rack
        else:
            xy = [rng.uniform(0.4, 0.6), rng.uniform(-0.2, 0.02)]
            yaw = rng.uniform(-np.pi, np.pi)
        return {"mug_xy": [float(v) for v in xy], "mug_yaw": float(yaw)}

    def apply_state(self, world, state: dict) -> None:
        set_free_body(world, "mug", [*state["mug_xy"], MUG_HALF + 1e-4], yaw_quat(state["mug_yaw"]))
        mujoco.mj_forward(world.model, world.data)

    def peg_in_handle(self, world) -> bool:
        """The peg's axis passes inside the handle opening (in the mug's frame, at the ring's height)."""
        mug = world.body_pose("mug")
        peg_local = mug[:3, :3].T @ (np.array([*RACK_XY, mug[2, 3] + HANDLE_Z]) - mug[:3, 3])
        radial, across = peg_local[0], peg_local[1]
        return bool(MUG_RADIUS < radial < OPENING_OUTER and abs(across) < OPENING_HALF_WIDTH)

    def success(self, world, state: dict) -> bool:
        mug = world.body_pose("mug")
        resting = abs(mug[2, 3] - MUG_HALF) < RESTING_TOL and tilt_deg(mug) < 15
        return bool(resting and self.peg_in_handle(world))

    def expert_plan(self, world, state: dict, rng: np.random.Generator) -> list[Waypoint]:
        return _pinch_body(state)
