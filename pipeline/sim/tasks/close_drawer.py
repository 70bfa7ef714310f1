"""Close Drawer: push a cabinet's open drawer shut.

The cabinet stands between the robot and the cameras with its drawer opening toward the cameras
(+x), so both cameras see the hand at the drawer front; the gripper reaches over the cabinet and
pushes the drawer back toward the robot (-x). `cabinet_xy` is the cabinet's front face.
"""

from __future__ import annotations

import mujoco
import numpy as np

from pipeline.sim.motion import Waypoint, pose, top_down
from pipeline.sim.tasks.base import HumanStrategy, Task, set_mocap_body

DEPTH, HALF_WIDTH, HEIGHT = 0.3, 0.15, 0.2
PANEL = 0.01
FRONT_HALF = (0.01, 0.13, 0.07)
FRONT_Z = 0.1
CLOSED_TOL = 0.015
PUSH_Z = 0.1


def _front_x(state: dict) -> float:
    """World x of the drawer panel's outer face."""
    return float(state["cabinet_xy"][0]) + float(state["open"]) + 2 * FRONT_HALF[0]


def _push(state: dict, rng: np.random.Generator, *, z: float = PUSH_Z, lateral: float = 0.0,
          rot=None, speed: float = 1.0) -> list[Waypoint]:
    rot = top_down(0.0) if rot is None else rot  # x_E = +x: the hand's fingers point at the drawer (-x)
    y = float(state["cabinet_xy"][1]) + lateral
    x0 = _front_x(state) + 0.02
    x1 = float(state["cabinet_xy"][0]) + 2 * FRONT_HALF[0] + 0.012
    return [
        Waypoint(pose([x0 + 0.05, y, z + 0.15], rot), 1.8 / speed, True),
        Waypoint(pose([x0 + 0.01, y, z], rot), 0.9 / speed, True, hold=0.1),
        Waypoint(pose([x1, y, z], rot), max(0.8, (x0 - x1) / 0.12) / speed, True, hold=0.2),
        Waypoint(pose([x1 + 0.08, y, z + 0.08], rot), 0.8 / speed, True),
    ]


def _fingertip_push(task: "CloseDrawer", state: dict, rng: np.random.Generator) -> list[Waypoint]:
    return _push(state, rng, z=PUSH_Z + float(rng.uniform(-0.02, 0.02)), lateral=float(rng.uniform(-0.04, 0.04)))


def _low_palm_push(task: "CloseDrawer", state: dict, rng: np.random.Generator) -> list[Waypoint]:
    """Pushes the drawer's bottom edge with the palm, fingers pointing down at the table."""
    z_e = np.array([-1.0, 0.0, 0.0])  # palm faces the drawer
    x_e = np.array([0.0, 0.0, 1.0])  # fingers (-x_E) point down
    y_e = np.cross(z_e, x_e)
    rot = np.stack([x_e, y_e, z_e], axis=1)
    return _push(state, rng, z=float(rng.uniform(0.012, 0.025)), lateral=float(rng.uniform(-0.04, 0.04)), rot=rot)


def _human_plan_v5(state: dict, rng: np.random.Generator, variant: str) -> list[Waypoint]:
    """The v5 human's base plans (pipeline.sim.human_v5): "feasible" or "low_contact" (fingertips on the table)."""
    z = float(rng.uniform(0.0, 0.012)) if variant == "low_contact" else PUSH_Z + float(rng.uniform(-0.03, 0.03))
    return _push(state, rng, z=z, lateral=float(rng.uniform(-0.08, 0.08)))


class CloseDrawer(Task):
    name = "close_drawer"
    objects = ("cabinet", "drawer")
    graspable_objects = ()
    episode_seconds = 8.0
    strategies = (
        HumanStrategy("fingertip_push", True, "pushes the drawer front with the fingertips, as the robot does",
                      _fingertip_push),
        HumanStrategy("low_palm_push", False, "pushes the bottom edge with the palm, hand flat against the table",
                      _low_palm_push),
    )

    # v5 human (pipeline.sim.human_v5)
    v5_feasible = "fingertip_push"
    v5_gross = ("low_palm_push",)
    v5_variants = ("low_contact",)

    def human_plan_v5(self, state: dict, rng: np.random.Generator, variant: str) -> list[Waypoint]:
        return _human_plan_v5(state, rng, variant)

    def build(self, spec: mujoco.MjSpec) -> None:
        cab = spec.worldbody.add_body(name="cabinet", mocap=True, pos=[0.47, 0.0, 0.0], quat=[0.0, 0.0, 0.0, 1.0])
        color = [0.25, 0.55, 0.3, 1]
        box = mujoco.mjtGeom.mjGEOM_BOX
        kw = dict(type=box, rgba=color, contype=1, conaffinity=7)
        cab.add_geom(name="cabinet_top", pos=[DEPTH / 2, 0, HEIGHT - PANEL], size=[DEPTH / 2, HALF_WIDTH, PANEL], **kw)
        cab.add_geom(name="cabinet_bottom", pos=[DEPTH / 2, 0, PANEL], size=[DEPTH / 2, HALF_WIDTH, PANEL], **kw)
        for side, sign in (("left", 1), ("right", -1)):
            cab.add_geom(name=f"cabinet_{side}", pos=[DEPTH / 2, sign * (HALF_WIDTH - PANEL), HEIGHT / 2],
                         size=[DEPTH / 2, PANEL, HEIGHT / 2], **kw)
        cab.add_geom(name="cabinet_back", pos=[DEPTH - PANEL, 0, HEIGHT / 2], size=[PANEL, HALF_WIDTH, HEIGHT / 2], **kw)
        drawer = cab.add_body(name="drawer", pos=[0, 0, 0])
        drawer.add_joint(name="drawer_slide", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[-1, 0, 0], range=[0, 0.22],
                         damping=[4.0, 0, 0], frictionloss=0.5)
        dcolor = [0.85, 0.8, 0.35, 1]
        drawer.add_geom(name="drawer_front", type=box, pos=[-FRONT_HALF[0], 0, FRONT_Z], size=list(FRONT_HALF),
                        rgba=dcolor, mass=0.4, friction=[0.8, 0.02, 0.001])
        drawer.add_geom(name="drawer_tray", type=box, pos=[0.12, 0, 0.035], size=[0.12, 0.12, 0.005], rgba=dcolor,
                        mass=0.3, contype=0, conaffinity=0)
        drawer.add_geom(name="drawer_handle", type=box, pos=[-2 * FRONT_HALF[0] - 0.01, 0, FRONT_Z + 0.035],
                        size=[0.01, 0.05, 0.006], rgba=[0.3, 0.3, 0.3, 1], mass=0.02)
        spec.add_exclude(bodyname1="cabinet", bodyname2="drawer")

    def sample_state(self, rng: np.random.Generator, distribution: str) -> dict:
        if distribution == "narrow":
            xy = [rng.uniform(0.46, 0.48), rng.uniform(-0.03, 0.03)]
            opening = rng.uniform(0.12, 0.14)
        else:
            xy = [rng.uniform(0.42, 0.52), rng.uniform(-0.18, 0.18)]
            opening = rng.uniform(0.06, 0.16)
        return {"cabinet_xy": [float(v) for v in xy], "open": float(opening)}

    def apply_state(self, world, state: dict) -> None:
        set_mocap_body(world, "cabinet", [*state["cabinet_xy"], 0.0], (0.0, 0.0, 0.0, 1.0))  # front faces +x
        adr = world.model.jnt_qposadr[world.model.joint("drawer_slide").id]
        world.data.qpos[adr] = state["open"]
        mujoco.mj_forward(world.model, world.data)

    def drawer_opening(self, world) -> float:
        return float(world.data.qpos[world.model.jnt_qposadr[world.model.joint("drawer_slide").id]])

    def success(self, world, state: dict) -> bool:
        return self.drawer_opening(world) < CLOSED_TOL

    def expert_plan(self, world, state: dict, rng: np.random.Generator) -> list[Waypoint]:
        return _push(state, rng)
