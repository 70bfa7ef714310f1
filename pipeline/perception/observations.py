"""Embodiment-agnostic observations: masked images with an end-effector overlay, and object keypoints.

Masked image: each task object in a fixed colour on black, then the end-effector keypoints (two
fingertips, the TCP centre and a wrist point 10 cm back along the approach axis) projected through the
calibrated camera and drawn as a skeleton. The overlay depends only on (ee pose, gripper width,
camera), so a robot frame and a human frame with the same unified end-effector state get identical
pixels wherever the objects match.

Object keypoints: the centroid of each object's mask in every camera, triangulated (DLT) into the
robot base frame, with a perspective correction for slab-like objects (see object_state). The point
estimated is palette.ObjectInfo.reference_point on the object (documented in docs/perception.md).
Objects whose orientation a task needs (palette.PART_GEOMS: pan handle, mug handle, bottle cap) get a
second keypoint, their coloured part's centroid triangulated the same way; the direction from the
object keypoint to the part keypoint is the object's orientation (`part_direction`).

State columns (`state_columns`, `ObjectState.row`): obj_<object>_{x,y,z} for every object, then
obj_<object>_<part>_{x,y,z} for every object with a part (e.g. obj_pan_handle_x, obj_bottle_cap_z).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.errors import DataError
from pipeline.geometry.rig import Rig
from pipeline.geometry.triangulation import TriangulationConfig, triangulate_views
from pipeline.perception.segmentation import Segmentation
from pipeline.sim.palette import task_palette

IMAGE_SIZE = 96
# Fixed colours (RGB) for object slot i (task-object order) and for the end-effector overlay.
OBJECT_COLORS = ((40, 110, 255), (255, 200, 0), (200, 40, 220), (0, 200, 80), (255, 80, 40))
EE_LINE_COLOR = (255, 255, 255)
EE_TIP_COLORS = ((255, 0, 0), (0, 255, 0))
EE_CENTRE_COLOR = (255, 255, 255)
WRIST_OFFSET = np.array([0.0, 0.0, -0.10])  # gripper frame, as the learning core's keypoint state
MIN_MASK_PIXELS = 4


def ee_keypoints(ee_pos: np.ndarray, ee_quat_wxyz: np.ndarray, gripper_width: float) -> np.ndarray:
    """(4, 3) base-frame points: fingertip a, fingertip b, TCP centre, wrist."""
    w, x, y, z = np.asarray(ee_quat_wxyz, dtype=float)
    R = Rotation.from_quat([x, y, z, w]).as_matrix()
    pos = np.asarray(ee_pos, dtype=float)
    half = 0.5 * float(np.clip(gripper_width, 0.0, 0.08))
    return np.stack([pos + half * R[:, 1], pos - half * R[:, 1], pos, pos + R @ WRIST_OFFSET])


def _as_masks(masks) -> np.ndarray:
    if isinstance(masks, Segmentation):
        return masks.masks
    arr = np.asarray(masks)
    if arr.ndim != 3:
        raise DataError(f"expected (n_objects, H, W) masks, got shape {arr.shape}", field="masks")
    return arr.astype(bool)


def masked_image(masks, ee_pose: tuple[np.ndarray, np.ndarray] | None, gripper_width: float, rig: Rig,
                 camera: str, size: int = IMAGE_SIZE, roi: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """(size, size, 3) uint8: objects in fixed colours on black, end-effector keypoints on top.

    masks: a Segmentation or (n_objects, H, W) bool at the camera's resolution.
    ee_pose: (ee_pos (3,), ee_quat_wxyz (4,)) in the base frame, or None for no overlay.
    roi: optional (x0, y0, x1, y1) crop of the camera image (e.g. the workspace) before resizing.
    """
    if camera not in rig.cameras:
        raise DataError(f"camera {camera!r} is not in the rig", field="camera")
    m = _as_masks(masks)
    h, w = m.shape[1:]
    x0, y0, x1, y1 = (0, 0, w, h) if roi is None else (int(v) for v in roi)
    if not (0 <= x0 < x1 <= w and 0 <= y0 < y1 <= h):
        raise DataError(f"roi {roi} is not inside the {w}x{h} image", field="roi")
    full = np.zeros((y1 - y0, x1 - x0, 3), dtype=np.uint8)
    for i, mask in enumerate(m):
        full[mask[y0:y1, x0:x1]] = OBJECT_COLORS[i % len(OBJECT_COLORS)]
    img = cv2.resize(full, (size, size), interpolation=cv2.INTER_AREA)
    if ee_pose is not None:
        draw_ee_overlay(img, ee_pose, gripper_width, rig, camera, (x1 - x0, y1 - y0), offset=(x0, y0))
    return img


def resize_for_policy(image: np.ndarray, size: int) -> np.ndarray:
    """A masked image as stored (S, S, 3) -> the (size, size, 3) one the image-state policy sees (cv2.INTER_AREA).
    The training fan-in (image_chunks.stack_cameras) and the rollout observer (pipeline.runtime.observer) both draw at
    the stored size and resize here, so the end-effector overlay's lines look the same to the policy in both."""
    if image.shape[:2] == (size, size):
        return image
    return cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA)


def draw_ee_overlay(img: np.ndarray, ee_pose, gripper_width: float, rig: Rig, camera: str,
                    source_size: tuple[int, int], offset: tuple[int, int] = (0, 0)) -> np.ndarray:
    """Draw the end-effector skeleton in place on an image showing the camera region that starts at
    pixel `offset` and is `source_size` (width, height) large."""
    cam = rig.cameras[camera]
    pos, quat = np.asarray(ee_pose[0], dtype=float), np.asarray(ee_pose[1], dtype=float)
    if not (np.isfinite(pos).all() and np.isfinite(quat).all() and np.linalg.norm(quat) > 0.5
            and np.isfinite(gripper_width)):
        return img  # no pose this frame (a tracking gap): objects only, no overlay
    points = ee_keypoints(pos, quat, gripper_width)
    if (cam.depth(points) <= 0).any():
        return img
    uv = cam.project(points) - np.asarray(offset, dtype=float)
    scale = np.array([img.shape[1] / source_size[0], img.shape[0] / source_size[1]])
    # Pixel centres: OpenCV's integer centres map as (u + 0.5) * scale - 0.5.
    pix = (uv + 0.5) * scale - 0.5
    shift = 4  # sub-pixel drawing, 1/16 px
    ip = [tuple(int(round(v * (1 << shift))) for v in p) for p in pix]
    thickness = max(1, int(round(img.shape[0] / 96)))
    radius = max(1, int(round(2 * img.shape[0] / 96))) << shift
    cv2.line(img, ip[3], ip[2], EE_LINE_COLOR, thickness, cv2.LINE_AA, shift)
    for tip in (0, 1):
        cv2.line(img, ip[2], ip[tip], EE_LINE_COLOR, thickness, cv2.LINE_AA, shift)
        cv2.circle(img, ip[tip], radius, EE_TIP_COLORS[tip], -1, cv2.LINE_AA, shift)
    cv2.circle(img, ip[2], radius, EE_CENTRE_COLOR, -1, cv2.LINE_AA, shift)
    return img


@dataclass
class ObjectState:
    objects: tuple[str, ...]
    position: np.ndarray  # (n_objects, 3) base frame, NaN where not triangulated
    valid: np.ndarray  # (n_objects,) bool
    reproj_px: np.ndarray  # (n_objects,)
    parts: tuple[str | None, ...] = ()  # per object: its part's name (palette.ObjectInfo.part) or None
    part_position: np.ndarray | None = None  # (n_objects, 3) the part keypoints, NaN where none / not seen
    part_valid: np.ndarray | None = None  # (n_objects,) bool

    def part_direction(self) -> np.ndarray:
        """(n_objects, 3) unit vectors from each object keypoint to its part keypoint (NaN where either
        is missing): the object's orientation as far as the task needs it."""
        if self.part_position is None:
            return np.full((len(self.objects), 3), np.nan)
        d = self.part_position - self.position
        with np.errstate(invalid="ignore", divide="ignore"):
            return d / np.linalg.norm(d, axis=1, keepdims=True)

    def row(self) -> dict[str, float]:
        """The state columns (`state_columns`) of this frame; NaN where not measured."""
        out = {}
        for i, name in enumerate(self.objects):
            for k, a in enumerate("xyz"):
                out[f"obj_{name}_{a}"] = float(self.position[i, k])
        for i, (name, part) in enumerate(zip(self.objects, self.parts)):
            if part is not None:
                for k, a in enumerate("xyz"):
                    out[f"obj_{name}_{part}_{a}"] = float(self.part_position[i, k])
        return out


def state_names(task: str) -> tuple[str, ...]:
    """The keypoint names of a task's object state, in column order: every object, then
    `<object>_<part>` for every object with a part (palette.PART_GEOMS)."""
    objects = task_palette(task).objects
    return tuple(o.name for o in objects) + tuple(f"{o.name}_{o.part}" for o in objects if o.part is not None)


def state_columns(task: str) -> list[str]:
    """obj_<name>_{x,y,z} for every `state_names(task)`: the object-state columns of the training
    tables and of rollouts (the learning core picks up every obj_<name>_<x|y|z> column)."""
    return [f"obj_{name}_{a}" for name in state_names(task) for a in "xyz"]


def mask_centroids(masks, min_pixels: int = MIN_MASK_PIXELS) -> tuple[np.ndarray, np.ndarray]:
    """(n_objects, 2) (u, v) centroids and (n_objects,) confidence (1 if the mask is big enough)."""
    m = _as_masks(masks)
    uv = np.full((len(m), 2), np.nan)
    conf = np.zeros(len(m))
    for i, mask in enumerate(m):
        mom = cv2.moments(mask.astype(np.uint8), binaryImage=True)
        if mom["m00"] >= min_pixels:
            uv[i] = (mom["m10"] / mom["m00"], mom["m01"] / mom["m00"])
            conf[i] = 1.0
    return uv, conf


def _backproject(cam, mask: np.ndarray, point: np.ndarray, axis: int, max_pixels: int
                 ) -> tuple[np.ndarray, np.ndarray] | None:
    """Mask pixels back-projected onto the plane through `point` with normal base axis `axis`:
    (N, 3) points and (N,) their footprint areas on that plane."""
    v, u = np.nonzero(mask)
    if len(u) == 0:
        return None
    if len(u) > max_pixels:  # deterministic thinning for big masks
        keep = np.linspace(0, len(u) - 1, max_pixels).astype(int)
        u, v = u[keep], v[keep]
    uv = np.stack([u, v], axis=1).astype(np.float64)
    pts = np.concatenate([uv, uv + [1.0, 0.0], uv + [0.0, 1.0]])
    xy = cam.undistort_normalized(pts)
    rays = np.concatenate([xy, np.ones((len(xy), 1))], axis=1) @ cam.R  # base-frame directions
    centre = cam.center_base
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (point[axis] - centre[axis]) / rays[:, axis]
    if not (np.isfinite(t) & (t > 0)).all():
        return None
    P = centre + t[:, None] * rays
    n = len(uv)
    p0, pu, pv = P[:n], P[n:2 * n], P[2 * n:]
    return p0, np.linalg.norm(np.cross(pu - p0, pv - p0), axis=1)


def _plane_centroid(cam, mask: np.ndarray, point: np.ndarray, axis: int = 2, max_pixels: int = 4000
                    ) -> np.ndarray | None:
    """Image point of the area centroid of the mask back-projected onto the plane through `point`
    whose normal is base axis `axis` (2: horizontal plane).

    Plain pixel centroids over-weight the near part of an object (perspective), and two cameras on
    different sides then disagree, which pushes the triangulated point away from the cameras. Each
    pixel here is weighted by its footprint on the plane instead.
    """
    hit = _backproject(cam, mask, point, axis, max_pixels)
    if hit is None:
        return None
    P, area = hit
    C = (P * area[:, None]).sum(axis=0) / max(area.sum(), 1e-12)
    return cam.project(C[None])[0]


FACE_EDGE_QUANTILE = 0.005  # share of the mask's plane area beyond a face edge (colour bleed, speckle)


def _weighted_quantile(values: np.ndarray, weights: np.ndarray, q: float) -> float:
    order = np.argsort(values)
    cum = np.cumsum(weights[order])
    return float(values[order[min(int(np.searchsorted(cum, q * cum[-1])), len(order) - 1)]])


def _face_centroid(cam, mask: np.ndarray, point: np.ndarray, axis: int, half: tuple[float, float, float],
                   max_pixels: int = 6000) -> np.ndarray | None:
    """Image point of the centre of an object's rectangular outer face that the camera sees: the face
    of an axis-aligned box with half extents `half` whose normal is base axis `axis` (palette
    REFERENCE_FACES: the drawer's front panel, the cabinet's top), from a mask that also shows the
    object's parts behind that face's plane (the drawer's tray above and beside its panel; the
    cabinet's side wall, front edges and inside below its top).

    The mask is back-projected onto the face's plane through `point`. Anything behind that plane lands
    on it displaced towards the camera, so along each in-plane axis the face's edge on the side away
    from the camera is a clean mask edge (for the drawer's front: its lower edge and the far lateral
    edge; for the cabinet's top: its back edge and the far side edge). The face's centre is placed from
    those two edges and its known size; an edge sits where FACE_EDGE_QUANTILE of the mask's plane area
    lies beyond it, measured within the face's extent along the other axis. Triangulating these image
    points from two cameras fixes the plane's depth; object_state repeats this from the new estimate.
    """
    hit = _backproject(cam, mask, point, axis, max_pixels)
    if hit is None:
        return None
    P, area = hit
    if area.sum() <= 0:
        return None
    in_plane = [a for a in range(3) if a != axis]

    def centre(a: int, keep: np.ndarray) -> float:
        if cam.center_base[a] > point[a]:  # camera on the high side: the low edge is clean
            return _weighted_quantile(P[keep, a], area[keep], FACE_EDGE_QUANTILE) + half[a]
        return _weighted_quantile(P[keep, a], area[keep], 1.0 - FACE_EDGE_QUANTILE) - half[a]

    everything = np.ones(len(P), dtype=bool)
    first = {a: centre(a, everything) for a in in_plane}
    C = np.asarray(point, dtype=float).copy()
    for a in in_plane:
        b = in_plane[1] if a == in_plane[0] else in_plane[0]
        band = np.abs(P[:, b] - first[b]) <= half[b]  # within the face's extent along the other axis
        C[a] = centre(a, band) if area[band].sum() > 0 else first[a]
    return cam.project(C[None])[0]


FACE_ITERATIONS = 4  # face keypoints: back-project onto the plane through the last estimate, repeat


def convex_fill(mask: np.ndarray) -> np.ndarray:
    """The mask's convex hull as a mask: restores a convex object's pixels hidden by something in
    front of its interior (a pan standing on a plate, a finger across a fork)."""
    pts = cv2.findNonZero(mask.astype(np.uint8))
    if pts is None or len(pts) < 3:
        return mask.astype(bool)
    out = np.zeros(mask.shape, np.uint8)
    cv2.fillConvexPoly(out, cv2.convexHull(pts), 1)
    return out.astype(bool) | mask.astype(bool)


def object_state(masks_by_camera: Mapping[str, Segmentation], rig: Rig, *, max_reproj_px: float = 15.0,
                 perspective_correction: bool = True) -> ObjectState:
    """Triangulate each object's mask centroid from all cameras that see it (two or more).

    With `perspective_correction`, a second pass replaces each view's pixel centroid by the
    footprint-weighted centroid on the horizontal plane through the first estimate (_plane_centroid),
    for flat objects (palette.ObjectInfo.flat; all objects when the masks carry no task). Masks of
    convex objects (palette.ObjectInfo.convex) are replaced by their convex hull first. Face objects
    (palette.ObjectInfo.face_half, palette.REFERENCE_FACES) use _face_centroid instead, repeated
    FACE_ITERATIONS times from each new estimate.
    """
    cams = [c for c in masks_by_camera if c in rig.cameras]
    if len(cams) < 2:
        raise DataError(f"need masks from two calibrated cameras, got {sorted(masks_by_camera)}", field="camera")
    objects = masks_by_camera[cams[0]].objects
    task = getattr(masks_by_camera[cams[0]], "task", None)

    if task is not None:
        flat = [o.flat for o in task_palette(task).objects]
        axes = [o.slab_axis for o in task_palette(task).objects]
        convex = [o.convex for o in task_palette(task).objects]
        faces = [o.face_half for o in task_palette(task).objects]
    else:
        flat, axes, convex = [True] * len(objects), [2] * len(objects), [False] * len(objects)
        faces = [None] * len(objects)
    models = [rig.cameras[c] for c in cams]
    masks = {c: np.stack([convex_fill(m) if convex[i] else m for i, m in enumerate(_as_masks(masks_by_camera[c]))])
             for c in cams}
    uv, conf = zip(*(mask_centroids(masks[c]) for c in cams))
    uv, conf = np.nan_to_num(np.stack(uv), nan=0.0), np.stack(conf)
    config = TriangulationConfig(min_confidence=0.5)
    X, rms, views = triangulate_views(models, uv, conf, config)
    if perspective_correction:
        passes = FACE_ITERATIONS if any(f is not None for f in faces) else 1
        for p in range(passes):
            uv = uv.copy()
            redo = False
            for i in range(len(objects)):
                if not flat[i] or not np.isfinite(X[i]).all() or (p > 0 and faces[i] is None):
                    continue
                redo = True
                for c, cam in enumerate(cams):
                    if conf[c, i] > 0:
                        if faces[i] is not None:
                            corrected = _face_centroid(models[c], masks[cam][i], X[i], axes[i], faces[i])
                        else:
                            corrected = _plane_centroid(models[c], masks[cam][i], X[i], axes[i])
                        if corrected is not None:
                            uv[c, i] = corrected
            if not redo:
                break
            X_new, rms_new, views_new = triangulate_views(models, uv, conf, config)
            if p == 0:
                X, rms, views = X_new, rms_new, views_new
            else:  # later passes only refine the face objects
                for i in range(len(objects)):
                    if faces[i] is not None:
                        X[i], rms[i], views[i] = X_new[i], rms_new[i], views_new[i]
    valid = (views >= 2) & np.isfinite(X).all(axis=1) & (rms <= max_reproj_px)
    X = np.where(valid[:, None], X, np.nan)
    parts, heights = (None,) * len(objects), np.full(len(objects), np.nan)
    if task is not None:
        infos = task_palette(task).objects
        parts = tuple(o.part for o in infos)
        for i, o in enumerate(infos):
            if o.part_on_plane:  # the object stands upright: the part's plane sits at a fixed height on it
                heights[i] = X[i, 2] + o.part_reference_point[2] - o.reference_point[2]
    part_X, part_valid = _part_keypoints(masks_by_camera, cams, models, parts, max_reproj_px, heights)
    return ObjectState(tuple(objects), X, valid, rms, parts, part_X, part_valid)


def _part_keypoints(masks_by_camera: Mapping[str, Segmentation], cams: list[str], models, parts, max_reproj_px: float,
                    plane_heights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Keypoints of the objects' coloured parts ((n, 3), NaN where none; (n,) valid).

    Objects with a finite `plane_heights[i]` (palette.ObjectInfo.part_on_plane: upright objects, the
    part's plane height from the object keypoint) get the area-weighted mean of every camera's part
    mask back-projected onto that horizontal plane: one camera is enough, and cameras that see
    different pieces of the part (the rest hidden by the object) each put theirs where it is, where
    triangulating two different pieces' centroids errs along depth. The others get their part mask
    centroids triangulated (two views or more)."""
    n = len(parts)
    X = np.full((n, 3), np.nan)
    valid = np.zeros(n, dtype=bool)
    want = [i for i, p in enumerate(parts) if p is not None]
    seg_parts = [getattr(masks_by_camera[c], "parts", None) for c in cams]
    if not want or any(sp is None for sp in seg_parts):
        return X, valid
    uv, conf = zip(*(mask_centroids(sp[want]) for sp in seg_parts))
    uv, conf = np.nan_to_num(np.stack(uv), nan=0.0), np.stack(conf)
    Xp, rms, views = triangulate_views(models, uv, conf, TriangulationConfig(min_confidence=0.5))
    ok = (views >= 2) & np.isfinite(Xp).all(axis=1) & (rms <= max_reproj_px)
    Xp = np.where(ok[:, None], Xp, np.nan)
    for k, i in enumerate(want):
        if not np.isfinite(plane_heights[i]):
            continue
        ok[k], Xp[k] = False, np.nan
        point = np.array([0.0, 0.0, plane_heights[i]])
        total, moment = 0.0, np.zeros(3)
        for c, sp in enumerate(seg_parts):
            hit = _backproject(models[c], sp[i], point, 2, 4000) if conf[c, k] > 0 else None
            if hit is not None:
                P, area = hit
                total += area.sum()
                moment += (P * area[:, None]).sum(axis=0)
        if total > 0:
            Xp[k], ok[k] = moment / total, True
    X[want] = Xp
    valid[want] = ok
    return X, valid
