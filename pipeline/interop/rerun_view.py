"""Rerun recordings of a demo or a simulated rollout (`rerun-sdk`; open the .rrd with `rerun FILE`).

Entity tree (robot base frame = Rerun world, z up, metres):
    world/cameras/<cam>                 Transform3D (base from camera) + Pinhole (K, resolution, OpenCV RDF)
    world/cameras/<cam>/image           the camera frame (JPEG-compressed)
    world/cameras/<cam>/image/keypoints 2D hand keypoints with the hand skeleton (human demos)
    world/cameras/<cam>/image/masks     object segmentation (class ids = task objects)
    world/hand                          triangulated 3D hand keypoints as a skeleton (human demos)
    world/tcp                           TCP pose (axes) per frame; world/tcp_path the whole path
    world/objects                       triangulated object points, labelled by object
    plots/gripper/{closed,width}        gripper state; plots/kstar the k* of the chunk starting here
Timelines: `frame` (sequence) and `time` (seconds). A rollout logs the same TCP/image entities plus
world/action (the commanded TCP target) and plots/action/<dim>.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Mapping, Optional, Sequence

import numpy as np
import pandas as pd

from pipeline.errors import DataError
from pipeline.geometry.rig import Rig
from pipeline.schema import EE_POS, EE_QUAT, GRIPPER, GRIPPER_WIDTH

HAND_CLASS = 100
HAND_BONES = [(0, 1), (1, 2), (2, 3), (3, 4), (0, 5), (5, 6), (6, 7), (7, 8), (0, 9), (9, 10), (10, 11),
              (11, 12), (0, 13), (13, 14), (14, 15), (15, 16), (0, 17), (17, 18), (18, 19), (19, 20),
              (5, 9), (9, 13), (13, 17)]
JOINT_NAMES = ["wrist", "thumb_cmc", "thumb_mcp", "thumb_ip", "thumb_tip", "index_mcp", "index_pip", "index_dip",
               "index_tip", "middle_mcp", "middle_pip", "middle_dip", "middle_tip", "ring_mcp", "ring_pip",
               "ring_dip", "ring_tip", "pinky_mcp", "pinky_pip", "pinky_dip", "pinky_tip"]
FrameSource = Callable[[], Iterator[np.ndarray]]  # yields RGB frames 0..T-1 of one camera


@dataclass
class DemoView:
    """Everything `log_demo` shows; any part may be missing (None / empty)."""

    demo_id: str
    embodiment: str
    task: str
    fps: float
    num_frames: int
    trajectory: Optional[pd.DataFrame] = None  # unified schema
    rig: Optional[Rig] = None
    frames: Mapping[str, FrameSource] = field(default_factory=dict)
    keypoints_2d: Optional[pd.DataFrame] = None  # schema.KEYPOINT_COLUMNS
    points_3d: Optional[pd.DataFrame] = None  # triangulation.POINT_COLUMNS
    object_state: Optional[pd.DataFrame] = None  # frame, obj_<name>_{x,y,z,valid}
    segmenter: Optional[object] = None  # pipeline.perception.segmentation.Segmenter: masks + object points
    kstar: Mapping[int, int] = field(default_factory=dict)  # chunk start frame -> k*
    jpeg_quality: int = 85


@dataclass
class RolloutStep:
    """One control step of a simulated rollout."""

    tcp_pos: np.ndarray  # (3,) base frame
    tcp_quat_wxyz: np.ndarray  # (4,)
    gripper_width: float
    action: np.ndarray  # (7,) commanded q (pos, rotvec, gripper) or (H, 7) the predicted chunk
    images: Mapping[str, np.ndarray] = field(default_factory=dict)  # camera -> RGB


def _rr():
    import rerun as rr

    return rr


OBJECT_COLORS = [(230, 80, 80), (80, 160, 230), (90, 200, 110), (200, 120, 220), (240, 170, 60), (60, 200, 200)]


def _annotations(objects: Sequence[str]):
    rr = _rr()
    classes = [rr.ClassDescription(info=rr.AnnotationInfo(id=HAND_CLASS, label="hand", color=(255, 200, 60)),
                                   keypoint_annotations=[rr.AnnotationInfo(id=j, label=n)
                                                         for j, n in enumerate(JOINT_NAMES)],
                                   keypoint_connections=HAND_BONES)]
    classes.append(rr.ClassDescription(info=rr.AnnotationInfo(id=0, label="background", color=(0, 0, 0, 0))))
    for i, name in enumerate(objects, start=1):
        classes.append(rr.ClassDescription(info=rr.AnnotationInfo(
            id=i, label=name, color=OBJECT_COLORS[(i - 1) % len(OBJECT_COLORS)])))
    return rr.AnnotationContext(classes)


def _set_time(rec, frame: int, fps: float) -> None:
    rec.set_time("frame", sequence=int(frame))
    rec.set_time("time", duration=float(frame) / float(fps))


def log_rig(rec, rig: Rig, cameras: Optional[Sequence[str]] = None) -> None:
    """Static camera poses (base from camera) and pinholes."""
    rr = _rr()
    for name in cameras or list(rig.cameras):
        if name not in rig.cameras:
            raise DataError(f"camera {name!r} is not in rig {rig.session}", field="cameras")
        cam = rig.cameras[name]
        rec.log(f"world/cameras/{name}", rr.Transform3D(translation=cam.center_base, mat3x3=cam.R.T), static=True)
        rec.log(f"world/cameras/{name}", rr.Pinhole(image_from_camera=cam.K, resolution=[cam.width, cam.height],
                                                    camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.1),
                static=True)


def _object_points(table: Optional[pd.DataFrame]) -> dict[int, tuple[list[str], np.ndarray]]:
    """frame -> (object labels, (n, 3) points) of the valid object points."""
    if table is None or table.empty:
        return {}
    names = sorted({c[len("obj_"):-len("_x")] for c in table.columns if c.startswith("obj_") and c.endswith("_x")})
    out = {}
    frames = table["frame"].to_numpy(int)
    for n_frame, f in enumerate(frames):
        labels, pts = [], []
        for n in names:
            p = table[[f"obj_{n}_x", f"obj_{n}_y", f"obj_{n}_z"]].to_numpy(float)[n_frame]
            valid = table[f"obj_{n}_valid"].to_numpy(bool)[n_frame] if f"obj_{n}_valid" in table else True
            if valid and np.isfinite(p).all():
                labels.append(n)
                pts.append(p)
        out[int(f)] = (labels, np.array(pts, float).reshape(-1, 3))
    return out


def _hand_points(points: Optional[pd.DataFrame]) -> Optional[np.ndarray]:
    if points is None or points.empty:
        return None
    from pipeline.geometry.triangulation import points_array

    return points_array(points)


def _keypoints_by_camera_frame(kp: Optional[pd.DataFrame]) -> dict[tuple[str, int], pd.DataFrame]:
    if kp is None or kp.empty:
        return {}
    return {(str(c), int(f)): g for (c, f), g in kp.groupby(["camera", "frame"])}


def _log_tcp(rec, prefix: str, pos: np.ndarray, quat_wxyz: np.ndarray, width: float, closed: Optional[float]) -> None:
    rr = _rr()
    if not (np.isfinite(pos).all() and np.isfinite(quat_wxyz).all()):
        rec.log(prefix, rr.Clear(recursive=True))
        return
    q = np.asarray(quat_wxyz, float)
    rec.log(prefix, rr.Transform3D(translation=pos, quaternion=rr.Quaternion(xyzw=[q[1], q[2], q[3], q[0]])),
            rr.TransformAxes3D(axis_length=0.05))
    half = max(float(width), 0.0) / 2 if np.isfinite(width) else 0.0
    color = (230, 60, 60) if closed is not None and closed > 0.5 else (60, 200, 90)
    rec.log(f"{prefix}/fingers", rr.Points3D([[0.0, half, 0.0], [0.0, -half, 0.0]], radii=0.006, colors=[color]))


def log_demo(rec, view: DemoView) -> dict[str, int]:
    """Log one demo into the recording `rec`; returns how many items of each kind were logged."""
    rr = _rr()
    counts: dict[str, int] = {}

    def bump(key: str, n: int = 1) -> None:
        counts[key] = counts.get(key, 0) + n

    objects = tuple(getattr(view.segmenter, "objects", ())) if view.segmenter is not None else ()
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log("/", _annotations(objects), static=True)
    rec.log("info", rr.TextDocument(f"{view.demo_id}: {view.embodiment} demo of {view.task}, "
                                    f"{view.num_frames} frames at {view.fps:g} fps"), static=True)
    if view.rig is not None:
        log_rig(rec, view.rig, list(view.frames) or None)
    traj = view.trajectory.set_index("frame").sort_index() if view.trajectory is not None else None
    if traj is not None:
        pos = traj[EE_POS].to_numpy(float)
        strips = [pos[a:b] for a, b in _finite_runs(np.isfinite(pos).all(axis=1)) if b - a > 1]
        rec.log("world/tcp_path", rr.LineStrips3D(strips, radii=0.002, colors=[(90, 140, 255)]), static=True)
        rec.log("plots/gripper/closed", rr.SeriesLines(names="closed"), static=True)
        rec.log("plots/gripper/width", rr.SeriesLines(names="width (m)"), static=True)
    if view.kstar:
        rec.log("plots/kstar", rr.SeriesPoints(names="k*", markers="circle"), static=True)
    hand = _hand_points(view.points_3d)
    kp2d = _keypoints_by_camera_frame(view.keypoints_2d)
    stored_objects = _object_points(view.object_state)
    sources = {cam: source() for cam, source in view.frames.items()}
    for t in range(view.num_frames):
        _set_time(rec, t, view.fps)
        segs = {}
        for cam, it in sources.items():
            rgb = next(it, None)
            if rgb is None:
                raise DataError(f"camera {cam} ran out of frames at {t}", demo=view.demo_id, field=f"frame {t}")
            rec.log(f"world/cameras/{cam}/image", rr.Image(rgb).compress(jpeg_quality=view.jpeg_quality))
            bump("images")
            if view.segmenter is not None:
                seg = view.segmenter.segment(rgb)
                segs[cam] = seg
                rec.log(f"world/cameras/{cam}/image/masks", rr.SegmentationImage(seg.label_map()))
                bump("masks")
            rows = kp2d.get((cam, t))
            if rows is not None:
                seen = rows[rows["confidence"] > 0]
                rec.log(f"world/cameras/{cam}/image/keypoints",
                        rr.Points2D(seen[["u", "v"]].to_numpy(float), keypoint_ids=seen["joint"].to_numpy(int),
                                    class_ids=HAND_CLASS, radii=2.0))
                bump("keypoints_2d")
            elif kp2d:
                rec.log(f"world/cameras/{cam}/image/keypoints", rr.Clear(recursive=False))
        if hand is not None and t < len(hand):
            ok = np.isfinite(hand[t]).all(axis=1)
            if ok.any():
                rec.log("world/hand", rr.Points3D(hand[t][ok], keypoint_ids=np.flatnonzero(ok), class_ids=HAND_CLASS,
                                                  radii=0.004))
                bump("hand_3d")
            else:
                rec.log("world/hand", rr.Clear(recursive=False))
        if traj is not None and t in traj.index:
            row = traj.loc[t]
            _log_tcp(rec, "world/tcp", row[EE_POS].to_numpy(float), row[EE_QUAT].to_numpy(float),
                     float(row[GRIPPER_WIDTH]), float(row[GRIPPER]))
            if np.isfinite(row[GRIPPER]):
                rec.log("plots/gripper/closed", rr.Scalars(float(row[GRIPPER])))
            if np.isfinite(row[GRIPPER_WIDTH]):
                rec.log("plots/gripper/width", rr.Scalars(float(row[GRIPPER_WIDTH])))
            bump("tcp")
        labels, pts = stored_objects.get(t, ([], np.zeros((0, 3))))
        if not stored_objects and segs and view.rig is not None:
            from pipeline.perception.observations import object_state

            state = object_state(segs, view.rig)
            keep = state.valid & np.isfinite(state.position).all(axis=1)
            labels, pts = [o for o, k in zip(state.objects, keep) if k], state.position[keep]
        if len(labels):
            class_ids = [objects.index(n) + 1 if n in objects else 0 for n in labels]
            rec.log("world/objects", rr.Points3D(pts, labels=labels, class_ids=class_ids, radii=0.012))
            bump("objects")
        if t in view.kstar:
            rec.log("plots/kstar", rr.Scalars(float(view.kstar[t])))
            bump("kstar")
    return counts


def _finite_runs(mask: np.ndarray) -> list[tuple[int, int]]:
    edges = np.flatnonzero(np.diff(np.concatenate([[0], np.asarray(mask).astype(np.int8), [0]])))
    return list(zip(edges[::2], edges[1::2]))


def new_recording(name: str):
    rr = _rr()
    return rr.RecordingStream("xdiff", recording_id=name)


def write_demo_recording(view: DemoView, out: str | Path) -> dict[str, int]:
    """Write `view` as an .rrd file (atomically); returns the logged counts."""
    from pipeline.io import atomic

    rec = new_recording(view.demo_id)
    out = Path(out)
    with atomic.atomic_path(out) as tmp:
        rec.save(str(tmp))
        counts = log_demo(rec, view)
        rec.flush()
        rec.disconnect()
    return counts


# --- From raw data (or stored pipeline outputs) ----------------------------------------------------

def demo_view_from_raw(raw: str | Path, demo: str, outputs: Optional[str | Path] = None, *,
                       segment: bool = True) -> DemoView:
    """Assemble a DemoView: stored outputs where present, else calibrate -> ingest -> triangulate -> retarget."""
    from pipeline.interop import sources
    from pipeline.io import layout
    from pipeline.perception.video import iter_frames

    embodiment = _embodiment_of(raw, demo)
    meta = layout.read_meta(raw, embodiment, demo)
    rig = sources.session_rig(raw, meta.calibration, outputs)
    ddir = layout.demo_dir(raw, embodiment, demo)

    def frames_of(cam: str) -> FrameSource:
        folder = layout.camera_dir(ddir, cam, demo)
        return lambda: (f for _, f in iter_frames(folder, demo=demo, num_frames=meta.num_frames))

    frames = {}
    from pipeline.perception.video import camera_source

    for cam in meta.cameras:
        try:
            camera_source(layout.camera_dir(ddir, cam, demo), demo=demo)
            frames[cam] = frames_of(cam)
        except DataError:
            continue  # a demo without video still shows its geometry
    kp2d = points = None
    if embodiment == "human":
        geo = sources.human_geometry(raw, demo, rig, outputs, meta=meta)
        kp2d, points, traj = geo.keypoints_2d, geo.points_3d, geo.trajectory
        kstar = {f: k for (d, f), k in sources.kstar_mapping(outputs, meta.task).items() if d == demo}
    else:
        traj = sources.demo_trajectory(raw, embodiment, demo, outputs, meta=meta)
        kstar = {}
    segmenter = None
    if segment and frames:
        from pipeline.perception.segmentation import make_segmenter

        segmenter = make_segmenter(meta.task)
    return DemoView(demo_id=demo, embodiment=embodiment, task=meta.task, fps=meta.fps, num_frames=meta.num_frames,
                    trajectory=traj, rig=rig, frames=frames, keypoints_2d=kp2d, points_3d=points,
                    object_state=sources.object_points(outputs, embodiment, demo), segmenter=segmenter, kstar=kstar)


def _embodiment_of(raw: str | Path, demo: str) -> str:
    from pipeline.io import layout

    found = [e for e in layout.EMBODIMENTS if demo in layout.list_demos(raw, e)]
    if not found:
        raise DataError("demo not found under human/ or robot/", path=raw, demo=demo, field="demo_id")
    return found[0]


# --- Simulated rollouts -------------------------------------------------------------------------------

def log_rollout(rec, steps: Sequence[RolloutStep], *, fps: float, rig: Optional[Rig] = None,
                name: str = "rollout", success: Optional[bool] = None) -> dict[str, int]:
    """Log a rollout: TCP pose per step, the commanded action (point or predicted chunk), images."""
    rr = _rr()
    counts = {"steps": 0, "images": 0}
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    text = f"{name}: {len(steps)} steps at {fps:g} Hz" + ("" if success is None else f", success={success}")
    rec.log("info", rr.TextDocument(text), static=True)
    if rig is not None:
        cams = sorted({c for s in steps for c in s.images}) or None
        log_rig(rec, rig, cams)
    path = np.array([s.tcp_pos for s in steps], float).reshape(-1, 3)
    if len(path) > 1:
        rec.log("world/tcp_path", rr.LineStrips3D([path], radii=0.002, colors=[(90, 140, 255)]), static=True)
    for t, step in enumerate(steps):
        _set_time(rec, t, fps)
        action = np.atleast_2d(np.asarray(step.action, float))
        _log_tcp(rec, "world/tcp", np.asarray(step.tcp_pos, float), np.asarray(step.tcp_quat_wxyz, float),
                 float(step.gripper_width), float(action[0, -1]) if action.shape[1] >= 7 else None)
        if action.shape[1] >= 3:
            rec.log("world/action", rr.LineStrips3D([action[:, :3]], radii=0.003, colors=[(255, 140, 0)])
                    if len(action) > 1 else rr.Points3D(action[:, :3], radii=0.008, colors=[(255, 140, 0)]))
        for d, value in enumerate(action[0]):
            rec.log(f"plots/action/{d}", rr.Scalars(float(value)))
        for cam, rgb in step.images.items():
            rec.log(f"world/cameras/{cam}/image", rr.Image(rgb).compress(jpeg_quality=85))
            counts["images"] += 1
        counts["steps"] += 1
    return counts


def write_rollout_recording(steps: Sequence[RolloutStep], out: str | Path, *, fps: float,
                            rig: Optional[Rig] = None, name: str = "rollout",
                            success: Optional[bool] = None) -> dict[str, int]:
    from pipeline.io import atomic

    rec = new_recording(name)
    with atomic.atomic_path(Path(out)) as tmp:
        rec.save(str(tmp))
        counts = log_rollout(rec, steps, fps=fps, rig=rig, name=name, success=success)
        rec.flush()
        rec.disconnect()
    return counts


def entity_paths(rrd: str | Path) -> dict[str, set[str]]:
    """Entity path -> timelines, read back with Rerun's own RRD reader."""
    from rerun.chunk import RrdReader

    out: dict[str, set[str]] = {}
    for chunk in RrdReader(str(rrd)).stream():
        out.setdefault(chunk.entity_path, set()).update(chunk.timeline_names)
    return out
