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

import rerun as rr
import rerun.blueprint as rrb
from rerun.chunk import RrdReader

from pipeline.errors import DataError
from pipeline.eval.starts import initial_state
from pipeline.geometry.rig import Rig, rig_from_json
from pipeline.geometry.triangulation import points_array
from pipeline.interop import sources
from pipeline.io import atomic, layout
from pipeline.learning.methods import METHOD_TABLE
from pipeline.learning.policy import DiffusionPolicy
from pipeline.perception.observations import object_state
from pipeline.perception.segmentation import make_segmenter
from pipeline.perception.video import camera_source, iter_frames
from pipeline.runtime.config import RolloutConfig, rollout_config_for
from pipeline.runtime.episode import Episode, policy_planner, run_episode
from pipeline.runtime.observer import PolicyObserver, quat_wxyz
from pipeline.schema import EE_POS, EE_QUAT, GRIPPER, GRIPPER_WIDTH
from pipeline.serve.server import infer_task
from pipeline.sim.generate import rig_truth
from pipeline.sim.render import CameraRenderer
from pipeline.sim.robot_model import HOME_Q
from pipeline.sim.scene import SimWorld
from pipeline.sim.tasks import TASK_NAMES, get_task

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


def _rr():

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
    frame_iters = {cam: source() for cam, source in view.frames.items()}
    for t in range(view.num_frames):
        _set_time(rec, t, view.fps)
        segs = {}
        for cam, it in frame_iters.items():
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

    embodiment = _embodiment_of(raw, demo)
    meta = layout.read_meta(raw, embodiment, demo)
    rig = sources.session_rig(raw, meta.calibration, outputs)
    ddir = layout.demo_dir(raw, embodiment, demo)

    def frames_of(cam: str) -> FrameSource:
        folder = layout.camera_dir(ddir, cam, demo)
        return lambda: (f for _, f in iter_frames(folder, demo=demo, num_frames=meta.num_frames))

    frames = {}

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

        segmenter = make_segmenter(meta.task)
    return DemoView(demo_id=demo, embodiment=embodiment, task=meta.task, fps=meta.fps, num_frames=meta.num_frames,
                    trajectory=traj, rig=rig, frames=frames, keypoints_2d=kp2d, points_3d=points,
                    object_state=sources.object_points(outputs, embodiment, demo), segmenter=segmenter, kstar=kstar)


def _embodiment_of(raw: str | Path, demo: str) -> str:

    found = [e for e in layout.EMBODIMENTS if demo in layout.list_demos(raw, e)]
    if not found:
        raise DataError("demo not found under human/ or robot/", path=raw, demo=demo, field="demo_id")
    return found[0]


# --- Simulated rollouts -------------------------------------------------------------------------------

@dataclass
class RolloutStep:
    """One frame of a simulated rollout (after the frame's action was executed; frame 0: the start)."""

    frame: int
    tcp_pos: np.ndarray  # (3,) base frame, measured
    tcp_quat_wxyz: np.ndarray  # (4,)
    gripper_width: float
    target_pos: Optional[np.ndarray] = None  # (3,) the TCP target commanded for this frame
    gripper_closed: Optional[bool] = None  # the gripper command for this frame
    plan: Optional[np.ndarray] = None  # (H, 3) TCP positions of the chunk planned at this frame (re-plans only)
    plan_closed: Optional[np.ndarray] = None  # (H,) gripper commands of that chunk
    images: Mapping[str, np.ndarray] = field(default_factory=dict)  # camera -> RGB
    objects: Mapping[str, np.ndarray] = field(default_factory=dict)  # perceived object points (hold-last), (3,)
    objects_true: Mapping[str, np.ndarray] = field(default_factory=dict)  # simulator truth (body origins), (3,)
    observed: bool = False  # the policy observed this frame


@dataclass
class RecordedRollout:
    """A rollout's per-frame record and its outcome (`pipeline.runtime.episode.RolloutResult`)."""

    start: int
    steps: list[RolloutStep]
    result: object
    task: str
    method: str

    @property
    def outcome(self) -> str:
        return "success" if self.result.success else f"failed: {self.result.failure_mode}"


def record_rollout(policy, world, renderer, rig, state: dict, *, rollout: int = 0, seed: int = 0,
                   state_kind: str = "lowdim", cfg=None, every_frame: bool = True) -> RecordedRollout:
    """`run_rollout`, frame by frame, keeping what the viewer shows.

    It runs the runtime's one episode loop (`pipeline.runtime.episode.run_episodes`) with run_rollout's planner
    and records each frame from the loop's hooks, so the policy sees the same frames and noise seeds and the
    outcome is the same (tested). every_frame: also render the frames the policy does not observe (images
    only; rendering does not touch the physics).
    """
    cfg = cfg or RolloutConfig()
    observer = PolicyObserver(policy, world, renderer, rig, cfg, state_kind)
    ep = Episode(policy, world, observer, state, rollout=rollout, seed=seed, cfg=cfg, record=False)
    task = world.task
    steps: list[RolloutStep] = []

    def snapshot(frames: Mapping[str, np.ndarray], observed: bool) -> RolloutStep:
        tcp = world.tcp_pose()
        step = RolloutStep(frame=ep.frame, tcp_pos=tcp[:3, 3].copy(), tcp_quat_wxyz=np.asarray(quat_wxyz(tcp[:3, :3])),
                           gripper_width=float(world.gripper_width()), target_pos=ep.target[:3, 3].copy(),
                           gripper_closed=bool(ep.gripper_closed), images=dict(frames),
                           objects={k: v.copy() for k, v in observer.perceiver.last.items()},
                           objects_true={o: T[:3, 3].copy() for o, T in task.object_poses(world).items()},
                           observed=observed)
        steps.append(step)
        return step

    def on_plan(_, frames: Mapping[str, np.ndarray]) -> None:
        step = steps[-1]  # the frame the plan starts from
        step.images, step.observed = dict(frames), True
        step.objects = {k: v.copy() for k, v in observer.perceiver.last.items()}
        step.plan = np.array([T[:3, 3] for T, _ in ep.targets], float)
        step.plan_closed = np.array([c for _, c in ep.targets], bool)

    def on_step(_, frames: Optional[Mapping[str, np.ndarray]]) -> None:
        if frames is not None:
            snapshot(frames, True)
        else:
            snapshot(observer.render() if every_frame else {}, False)

    snapshot({}, False)  # frame 0 is a re-plan frame: its images come with the plan
    result = run_episode(ep, policy_planner(policy), on_plan=on_plan, on_step=on_step)
    return RecordedRollout(start=int(rollout), steps=steps, result=result, task=task.name,
                           method=str(getattr(getattr(policy, "cfg", None), "method", "policy")))


def rollout_prefix(start: int) -> str:
    return f"rollouts/start_{int(start):03d}"


def log_rollout(rec, steps: Sequence[RolloutStep], *, fps: float, rig: Optional[Rig] = None,
                prefix: str = "rollout", objects: Sequence[str] = (), outcome: Optional[str] = None,
                title: str = "rollout") -> dict[str, int]:
    """Log one rollout under `prefix`: cameras, the measured TCP and its path, the commanded target,
    each planned chunk, perceived and true object points, gripper plots and the outcome."""
    rr = _rr()
    counts = {"steps": 0, "images": 0, "plans": 0, "objects": 0}
    world = f"{prefix}/world"
    rec.log(world, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    text = f"{title}: {len(steps)} frames at {fps:g} Hz" + ("" if outcome is None else f"; {outcome}")
    rec.log(f"{prefix}/outcome", rr.TextDocument(text), static=True)
    if rig is not None:
        cams = sorted({c for s in steps for c in s.images}) or None
        for name in cams or list(rig.cameras):
            cam = rig.cameras[name]
            rec.log(f"{world}/cameras/{name}", rr.Transform3D(translation=cam.center_base, mat3x3=cam.R.T),
                    rr.Pinhole(image_from_camera=cam.K, resolution=[cam.width, cam.height],
                               camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.1), static=True)
    path = np.array([s.tcp_pos for s in steps], float).reshape(-1, 3)
    if len(path) > 1:
        rec.log(f"{world}/tcp_path", rr.LineStrips3D([path], radii=0.002, colors=[(90, 140, 255)]), static=True)
    rec.log(f"{prefix}/plots/gripper/width", rr.SeriesLines(names="width (m)"), static=True)
    rec.log(f"{prefix}/plots/gripper/command", rr.SeriesLines(names="closed command"), static=True)
    rec.log(f"{prefix}/plots/object_error_m", rr.SeriesLines(names="perceived - true (m)"), static=True)
    class_of = {n: i for i, n in enumerate(objects, start=1)}
    for step in steps:
        _set_time(rec, step.frame, fps)
        _log_tcp(rec, f"{world}/tcp", np.asarray(step.tcp_pos, float), np.asarray(step.tcp_quat_wxyz, float),
                 float(step.gripper_width), None if step.gripper_closed is None else float(step.gripper_closed))
        rec.log(f"{prefix}/plots/gripper/width", rr.Scalars(float(step.gripper_width)))
        if step.gripper_closed is not None:
            rec.log(f"{prefix}/plots/gripper/command", rr.Scalars(float(step.gripper_closed)))
        if step.target_pos is not None:
            rec.log(f"{world}/target", rr.Points3D([step.target_pos], radii=0.006, colors=[(255, 140, 0)]))
        if step.plan is not None and len(step.plan):
            closed = np.asarray(step.plan_closed if step.plan_closed is not None else np.zeros(len(step.plan)), bool)
            colors = np.where(closed[:, None], [[230, 60, 60]], [[60, 200, 90]]).astype(np.uint8)
            rec.log(f"{world}/plan", rr.LineStrips3D([step.plan], radii=0.0025, colors=[(255, 140, 0)]))
            rec.log(f"{world}/plan/points", rr.Points3D(step.plan, radii=0.005, colors=colors))
            counts["plans"] += 1
        names = [n for n, p in step.objects.items() if np.isfinite(p).all()]
        if names:
            rec.log(f"{world}/objects", rr.Points3D(np.array([step.objects[n] for n in names]), labels=names,
                                                    class_ids=[class_of.get(n.split("_")[0], 0) for n in names],
                                                    radii=0.012))
            counts["objects"] += 1
        if step.objects_true:
            true_names = list(step.objects_true)
            rec.log(f"{world}/objects_true", rr.Points3D(np.array([step.objects_true[n] for n in true_names]),
                                                         labels=[f"{n} (true)" for n in true_names], radii=0.006,
                                                         colors=[(255, 255, 255)]))
            errors = [np.linalg.norm(step.objects[n] - step.objects_true[n]) for n in true_names
                      if n in step.objects and np.isfinite(step.objects[n]).all()]
            if errors:
                rec.log(f"{prefix}/plots/object_error_m", rr.Scalars(float(np.mean(errors))))
        for cam, rgb in step.images.items():
            rec.log(f"{world}/cameras/{cam}/image", rr.Image(rgb).compress(jpeg_quality=85))
            counts["images"] += 1
        counts["steps"] += 1
    return counts


def write_rollout_recording(steps: Sequence[RolloutStep], out: str | Path, *, fps: float, rig: Optional[Rig] = None,
                            objects: Sequence[str] = (), outcome: Optional[str] = None,
                            prefix: str = "rollout") -> dict[str, int]:
    """One rollout's steps as an .rrd file (atomically), under `prefix`."""

    rec = new_recording(prefix)
    with atomic.atomic_path(Path(out)) as tmp:
        rec.save(str(tmp))
        rec.log("/", _annotations(tuple(objects)), static=True)
        counts = log_rollout(rec, steps, fps=fps, rig=rig, prefix=prefix, objects=objects, outcome=outcome)
        rec.flush()
        rec.disconnect()
    return counts


def _rollout_blueprint(rollouts: Sequence[RecordedRollout], cameras: Sequence[str]):
    """One tab per start: the 3D scene, the cameras, the plots and the outcome."""

    tabs = []
    for r in rollouts:
        p = rollout_prefix(r.start)
        tabs.append(rrb.Horizontal(
            rrb.Spatial3DView(origin=f"{p}/world", name="scene"),
            rrb.Vertical(*[rrb.Spatial2DView(origin=f"{p}/world/cameras/{c}/image", name=c) for c in cameras],
                         rrb.TimeSeriesView(origin=f"{p}/plots", name="gripper / objects"),
                         rrb.TextDocumentView(origin=f"{p}/outcome", name="outcome")),
            column_shares=[3, 2], name=f"start {r.start}: {r.outcome}"))
    return rrb.Blueprint(rrb.Tabs(*tabs), collapse_panels=True)


def rollout_summary_markdown(rollouts: Sequence[RecordedRollout]) -> str:
    lines = ["| start | outcome | frames | re-plans | collision | joint-limit steps |", "|---|---|---|---|---|---|"]
    for r in rollouts:
        res = r.result
        plans = sum(s.plan is not None for s in r.steps)
        lines.append(f"| {r.start} | {r.outcome} | {res.frames} | {plans} | {res.collision} | {res.joint_limit_steps} |")
    return "\n".join(lines)


def write_rollouts_recording(rollouts: Sequence[RecordedRollout], out: str | Path, *, fps: float,
                             rig: Optional[Rig] = None, objects: Sequence[str] = (),
                             name: str = "rollouts") -> dict[str, int]:
    """Write the rollouts (one entity subtree and one blueprint tab per start) as an .rrd file, atomically."""

    rr = _rr()
    rec = new_recording(name)
    cameras = sorted({c for r in rollouts for s in r.steps for c in s.images})
    totals: dict[str, int] = {}
    with atomic.atomic_path(Path(out)) as tmp:
        rec.save(str(tmp), default_blueprint=_rollout_blueprint(rollouts, cameras))
        rec.log("/", _annotations(tuple(objects)), static=True)
        first = rollouts[0] if rollouts else None
        title = f"{first.method} policy on {first.task}" if first else name
        rec.log("summary", rr.TextDocument(f"# {title}\n\n" + rollout_summary_markdown(rollouts),
                                           media_type=rr.MediaType.MARKDOWN), static=True)
        for r in rollouts:
            counts = log_rollout(rec, r.steps, fps=fps, rig=rig, prefix=rollout_prefix(r.start), objects=objects,
                                 outcome=r.outcome, title=f"{r.method} on {r.task}, start {r.start}")
            for k, v in counts.items():
                totals[k] = totals.get(k, 0) + v
        rec.flush()
        rec.disconnect()
    return totals


def rollout_starts(policy_dir: str | Path, *, task: Optional[str] = None, starts: Sequence[int] = (0,),
                   bench_seed: int = 7, seed: int = 0, rig: Optional[Rig] = None, timeout_factor: float = 1.4,
                   every_frame: bool = True, log: Callable[[str], None] = lambda _: None
                   ) -> tuple[list[RecordedRollout], Rig, tuple[str, ...]]:
    """Load a stored policy and roll it out from the bench's seeded starts (`initial_state(task, r, bench_seed)`).

    rig: the cameras the policy's perception uses (default: the simulator's true rig). Returns the
    recorded rollouts, the rig and the task's objects."""

    policy = DiffusionPolicy.load(policy_dir)
    task = task or infer_task(policy)
    if task not in TASK_NAMES:
        raise DataError(f"unknown task {task!r} (known: {', '.join(TASK_NAMES)})", path=policy_dir, field="task")
    method = policy.cfg.method
    if method not in METHOD_TABLE:
        raise DataError(f"unknown method {method!r}", path=policy_dir, field="train.method")
    kind = METHOD_TABLE[method].state_kind
    world = SimWorld(get_task(task))
    if rig is None:
        world.reset(HOME_Q, 0.08)
        rig = rig_from_json(rig_truth(world, "sim_truth"))
    missing = [c.name for c in world.cameras if c.name not in rig.cameras]
    if missing:
        raise DataError(f"the rig has no camera {', '.join(missing)}", field="cameras")
    cfg = rollout_config_for(policy, kind, timeout_factor=float(timeout_factor))
    renderer = CameraRenderer(world)
    out = []
    try:
        for r in starts:
            state = initial_state(task, int(r), int(bench_seed), world.task)
            rec = record_rollout(policy, world, renderer, rig, state, rollout=int(r), seed=int(seed) + int(r), state_kind=kind,
                                 cfg=cfg, every_frame=every_frame)
            log(f"start {r}: {rec.outcome} after {rec.result.frames} frames")
            out.append(rec)
    finally:
        renderer.close()
    return out, rig, tuple(world.task.objects)


def entity_paths(rrd: str | Path) -> dict[str, set[str]]:
    """Entity path -> timelines, read back with Rerun's own RRD reader."""

    out: dict[str, set[str]] = {}
    for chunk in RrdReader(str(rrd)).stream():
        out.setdefault(chunk.entity_path, set()).update(chunk.timeline_names)
    return out
