"""Colour and geometry facts about each task's objects, read from the task's own MuJoCo build.

`task_palette(name)` is what the default colour segmenter is fitted from: for every task object the
albedo of its geoms (achromatic geoms such as the drawer's grey handle are skipped: they cannot be
told apart from the robot's grey fingers by colour), plus the albedos of the scene's non-object
surfaces (table, robot, fingers, floor, skin, board) that act as competing background classes.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import mujoco
import numpy as np

from pipeline.sim.scene import SKIN_COLOR, TABLE_COLOR
from pipeline.sim.tasks import get_task

# Scene surfaces that are never task objects (scene.py: table, robot links, fingers, floor, hand, board).
BACKGROUND_ALBEDOS = {
    "table": TABLE_COLOR[:3],
    "robot": (0.92, 0.92, 0.92),
    "fingers": (0.25, 0.25, 0.25),
    "floor": (0.3, 0.3, 0.32),
    "skin": SKIN_COLOR[:3],
}
MIN_SATURATION = 0.15  # geoms below this (grey/white) are not used as colour prototypes
# Objects whose keypoint is one geom's centre rather than the volume centroid of all coloured geoms:
# the drawer's tray slides inside the cabinet, so what the cameras see (and track) is its front panel.
REFERENCE_GEOMS = {("close_drawer", "drawer"): ("drawer_front",)}
# Objects whose keypoint is the centre of one outer face of the bounding box of their reference
# geoms (REFERENCE_GEOMS, else all coloured geoms), given by the face's outward normal in the body
# frame: a face that both cameras see whole, while the rest of the object shows in varying parts.
# The drawer: its front panel's front (world +x = body -x: the cabinet is turned 180 degrees about z
# and opens towards the cameras); its tray shows above and beside the panel as far as the drawer is
# open. The cabinet: its top; what shows of its front (edges, inside) depends on the drawer.
# Estimate: observations._face_centroid (the face's edges away from the camera plus its known size).
REFERENCE_FACES = {("close_drawer", "drawer"): (-1, 0, 0), ("close_drawer", "cabinet"): (0, 0, 1)}
# Objects whose orientation the task needs, and the part of them (its geoms, coloured apart from the
# rest of the object) whose keypoint gives it: the object keypoint -> part keypoint direction.
# The flag: the object stays upright, so the part lies in a horizontal plane at a fixed height above
# the object keypoint, and its keypoint is the mean of the cameras' part masks back-projected onto
# that plane (observations._part_keypoints). That needs only one camera (the pan's handle behind the
# pan in one view) and does not mix different pieces of the part seen by different cameras (the mug's
# handle ring, half hidden by the mug's body); otherwise the part centroid is triangulated.
PART_GEOMS = {
    ("pan_on_plate", "pan"): ("handle", ("pan_handle",), True),
    ("mug_on_rack", "mug"): ("handle", ("mug_handle_left", "mug_handle_right", "mug_handle_outer"), True),
    ("bottle_upright", "bottle"): ("cap", ("bottle_cap",), False),  # the bottle lies, then stands
}
FLAT_RATIO = 0.4  # object keypoints of flat objects get the horizontal-plane perspective correction


@dataclass(frozen=True)
class ObjectInfo:
    name: str
    albedos: tuple[tuple[float, float, float], ...]  # chromatic geom colours, RGB in [0, 1]
    # Body-frame point the object keypoint estimates: x, y = centroid of the top-view footprint of the
    # coloured geoms, z = their volume centroid (overrides: REFERENCE_GEOMS, REFERENCE_FACES).
    reference_point: tuple[float, float, float]
    flat: bool = True  # the reference geoms form a slab: thinnest extent <= FLAT_RATIO x the largest
    slab_axis: int = 2  # base-frame axis of the slab's normal (2 = horizontal slab; objects stand upright)
    convex: bool = False  # a single box/cylinder/sphere geom: its silhouette is convex
    # REFERENCE_FACES objects: half extents (base axes) of the box whose face is the keypoint; the face's
    # normal is base axis `slab_axis`. None for every other object.
    face_half: tuple[float, float, float] | None = None
    # PART_GEOMS objects: the part's name, its albedos (none shared with the rest of the object) and
    # the body-frame point its keypoint estimates (volume centroid of the part's geoms).
    part: str | None = None
    part_albedos: tuple[tuple[float, float, float], ...] = ()
    part_reference_point: tuple[float, float, float] | None = None
    part_on_plane: bool = False  # PART_GEOMS flag: upright object, keypoint from the part's plane footprints


@dataclass(frozen=True)
class TaskPalette:
    task: str
    objects: tuple[ObjectInfo, ...]
    background: dict[str, tuple[float, float, float]]

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(o.name for o in self.objects)


def _saturation(rgb) -> float:
    rgb = np.asarray(rgb, dtype=float)
    return float((rgb.max() - rgb.min()) / max(rgb.max(), 1e-6))


def _geom_volume_and_centre(geom) -> tuple[float, np.ndarray]:
    size = np.asarray(geom.size, dtype=float)
    if geom.type == mujoco.mjtGeom.mjGEOM_BOX:
        vol = 8.0 * size[0] * size[1] * size[2]
    elif geom.type == mujoco.mjtGeom.mjGEOM_CYLINDER:
        vol = np.pi * size[0] ** 2 * 2.0 * size[1]
    elif geom.type == mujoco.mjtGeom.mjGEOM_SPHERE:
        vol = 4.0 / 3.0 * np.pi * size[0] ** 3
    else:
        vol = 0.0
    return vol, np.asarray(geom.pos, dtype=float)


@lru_cache(maxsize=None)
def task_palette(task_name: str) -> TaskPalette:
    """Object albedos and reference points of a simulator task (pipeline.sim.tasks)."""
    task = get_task(task_name)
    spec = mujoco.MjSpec()
    task.build(spec)
    infos = []
    for obj in task.objects:
        albedos: list[tuple[float, float, float]] = []
        volume, moment = 0.0, np.zeros(3)
        shapes = []
        all_lo, all_hi = np.full(3, np.inf), np.full(3, -np.inf)
        top_area, top_moment = 0.0, np.zeros(2)
        lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
        for body in spec.bodies:
            if body.name != obj:
                continue
            for geom in body.geoms:
                rgb = tuple(float(c) for c in geom.rgba[:3])
                if _saturation(rgb) < MIN_SATURATION:
                    continue
                if rgb not in albedos:
                    albedos.append(rgb)
                shapes.append(geom.type)
                half = np.asarray(geom.size, dtype=float)
                if geom.type == mujoco.mjtGeom.mjGEOM_CYLINDER:
                    half = np.array([half[0], half[0], half[1]])
                all_lo = np.minimum(all_lo, np.asarray(geom.pos) - half)
                all_hi = np.maximum(all_hi, np.asarray(geom.pos) + half)
                ref_geoms = REFERENCE_GEOMS.get((task_name, obj))
                if ref_geoms is not None and geom.name not in ref_geoms:
                    continue
                vol, centre = _geom_volume_and_centre(geom)
                volume += vol
                moment += vol * centre
                half = np.asarray(geom.size, dtype=float)
                if geom.type == mujoco.mjtGeom.mjGEOM_CYLINDER:
                    half = np.array([half[0], half[0], half[1]])
                lo, hi = np.minimum(lo, centre - half), np.maximum(hi, centre + half)
                area = np.pi * half[0] ** 2 if geom.type == mujoco.mjtGeom.mjGEOM_CYLINDER else 4 * half[0] * half[1]
                top_area += area
                top_moment += area * centre[:2]
        if not albedos:
            raise ValueError(f"task {task_name!r}: object {obj!r} has no chromatic geom to segment by colour")
        ref = moment / volume if volume > 0 else np.zeros(3)
        if top_area > 0:  # x, y: centroid of the top-view footprint (what the plane-weighted estimate sees)
            ref[:2] = top_moment / top_area
        extent = all_hi - all_lo if (task_name, obj) not in REFERENCE_GEOMS else hi - lo
        axis = int(np.argmin(extent))
        flat = bool(extent[axis] <= FLAT_RATIO * extent.max())
        convex = len(shapes) == 1 and shapes[0] in (mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_CYLINDER,
                                                    mujoco.mjtGeom.mjGEOM_SPHERE)
        face_half = None
        normal = REFERENCE_FACES.get((task_name, obj))
        if normal is not None:  # centre of the reference box's outer face with this outward normal
            n = np.asarray(normal, dtype=float)
            axis = int(np.argmax(np.abs(n)))  # body axes are base axes up to sign (upright, yaw 0 or 180)
            ref = (lo + hi) / 2.0 + n * (hi - lo) / 2.0
            face_half = tuple(float(v) for v in (hi - lo) / 2.0)
            flat, convex = True, False
        part = _part_info(task_name, obj, spec, albedos)
        infos.append(ObjectInfo(obj, tuple(albedos), tuple(float(v) for v in ref), flat, axis, bool(convex),
                                face_half, *part))
    return TaskPalette(task_name, tuple(infos), dict(BACKGROUND_ALBEDOS))


def _part_info(task_name: str, obj: str, spec, albedos: list) -> tuple:
    """(part name, part albedos, part reference point, on plane) of a PART_GEOMS object, else
    (None, (), None, False)."""
    entry = PART_GEOMS.get((task_name, obj))
    if entry is None:
        return None, (), None, False
    part, geom_names, on_plane = entry
    part_rgb, other_rgb, volume, moment = [], [], 0.0, np.zeros(3)
    for body in spec.bodies:
        if body.name != obj:
            continue
        for geom in body.geoms:
            rgb = tuple(float(c) for c in geom.rgba[:3])
            if geom.name in geom_names:
                if rgb not in part_rgb:
                    part_rgb.append(rgb)
                vol, centre = _geom_volume_and_centre(geom)
                volume += vol
                moment += vol * centre
            elif _saturation(rgb) >= MIN_SATURATION:
                other_rgb.append(rgb)
    if volume <= 0 or not part_rgb:
        raise ValueError(f"task {task_name!r}: object {obj!r} has no part geoms {geom_names}")
    if any(rgb in other_rgb or _saturation(rgb) < MIN_SATURATION for rgb in part_rgb):
        raise ValueError(f"task {task_name!r}: the {part} of {obj!r} needs a chromatic colour of its own")
    assert all(rgb in albedos for rgb in part_rgb)
    return part, tuple(part_rgb), tuple(float(v) for v in moment / volume), bool(on_plane)
