"""`xdiff eval segmentation`: segmentation IoU and object-keypoint error against the simulator's truth.

Per task object: mean IoU over frames where the object is at least half visible (visible pixels /
pixels it shows with the robot and hand removed >= 0.5) and, separately, over occluded frames (0 < fraction < 0.5); the centroid error
(cm) of the triangulated object keypoint against the same body-frame reference point on the true body
pose, judged on frames where the object is unoccluded (>= 90% visible in every camera: a mask
centroid of a half-hidden object moves by up to half its length) and also reported for half-visible
and for all triangulated frames. Truth labels are re-rendered with exact body matching (see truth_render.py).

Orientation (objects with a coloured part, palette.PART_GEOMS): the angle between the measured
object -> part keypoint direction (ObjectState.part_direction) and the true one (the palette's
body-frame reference points on the true body pose), on every frame where both keypoints are
triangulated and, separately, on unoccluded frames; plus the part keypoint's position error.
Target: median <= ORIENTATION_TARGET_DEG per object over all triangulated frames.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from pipeline.errors import DataError
from pipeline.geometry.rig import Rig, load_rig
from pipeline.io import layout
from pipeline.perception.observations import object_state
from pipeline.perception.segmentation import ColorSegmenter, Segmentation
from pipeline.perception.truth_render import TruthRenderer, robot_joints
from pipeline.perception.video import read_frames
from pipeline.sim.palette import task_palette

IOU_TARGET = 0.9
CENTROID_TARGET_CM = 1.0
HALF_VISIBLE = 0.5
UNOCCLUDED = 0.9  # centroid target frames: the object shows >= 90% of itself in every camera
ORIENTATION_TARGET_DEG = 10.0


@dataclass
class SegmentationReport:
    iou_visible: dict[tuple[str, str], list[float]] = field(default_factory=lambda: defaultdict(list))
    iou_occluded: dict[tuple[str, str], list[float]] = field(default_factory=lambda: defaultdict(list))
    centroid_cm: dict[tuple[str, str], list[float]] = field(default_factory=lambda: defaultdict(list))
    centroid_half_cm: dict[tuple[str, str], list[float]] = field(default_factory=lambda: defaultdict(list))
    centroid_all_cm: dict[tuple[str, str], list[float]] = field(default_factory=lambda: defaultdict(list))
    orientation_deg: dict[tuple[str, str], list[float]] = field(default_factory=lambda: defaultdict(list))
    orientation_unoccluded_deg: dict[tuple[str, str], list[float]] = field(default_factory=lambda: defaultdict(list))
    part_cm: dict[tuple[str, str], list[float]] = field(default_factory=lambda: defaultdict(list))
    part_frames: dict[tuple[str, str], int] = field(default_factory=lambda: defaultdict(int))  # frames with an estimate due
    frames: int = 0

    def rows(self) -> pd.DataFrame:
        keys = sorted(set(self.iou_visible) | set(self.iou_occluded) | set(self.centroid_all_cm))
        mean = lambda d, k: float(np.mean(d[k])) if d.get(k) else float("nan")
        median = lambda d, k: float(np.median(d[k])) if d.get(k) else float("nan")
        p90 = lambda d, k: float(np.percentile(d[k], 90)) if d.get(k) else float("nan")
        return pd.DataFrame([{
            "task": t, "object": o,
            "iou_visible": mean(self.iou_visible, (t, o)), "n_visible": len(self.iou_visible.get((t, o), [])),
            "iou_occluded": mean(self.iou_occluded, (t, o)), "n_occluded": len(self.iou_occluded.get((t, o), [])),
            "centroid_cm": mean(self.centroid_cm, (t, o)), "n_centroid": len(self.centroid_cm.get((t, o), [])),
            "centroid_half_cm": mean(self.centroid_half_cm, (t, o)),
            "centroid_all_cm": mean(self.centroid_all_cm, (t, o)),
            "orientation_deg": median(self.orientation_deg, (t, o)),
            "orientation_p90_deg": p90(self.orientation_deg, (t, o)),
            "orientation_unoccluded_deg": median(self.orientation_unoccluded_deg, (t, o)),
            "n_orientation": len(self.orientation_deg.get((t, o), [])),
            "orientation_coverage": (len(self.orientation_deg.get((t, o), [])) / self.part_frames[(t, o)]
                                     if self.part_frames.get((t, o)) else float("nan")),
            "part_cm": median(self.part_cm, (t, o)),
        } for t, o in keys])

    def ok(self) -> bool:
        rows = self.rows()
        if rows.empty:
            return False
        oriented = rows[[bool(self.part_frames.get((t, o))) for t, o in zip(rows["task"], rows["object"])]]
        return bool((rows["iou_visible"] >= IOU_TARGET).all() and (rows["centroid_cm"] <= CENTROID_TARGET_CM).all()
                    and (oriented["orientation_deg"] <= ORIENTATION_TARGET_DEG).all())


def reference_points(task: str, trajectory: pd.DataFrame, demo: str, parts: bool = False) -> dict[str, np.ndarray]:
    """Per object (T, 3): the palette's body-frame reference point on the true body pose; with
    `parts`, also `<object>_<part>` for the part reference point of objects that have one."""
    out = {}
    for obj in task_palette(task).objects:
        cols = [f"obj_{obj.name}_{a}" for a in ("x", "y", "z", "qw", "qx", "qy", "qz")]
        for c in cols:
            if c not in trajectory.columns:
                raise DataError("column is missing from the truth trajectory", demo=demo, field=c)
        v = trajectory[cols].to_numpy(float)
        R = Rotation.from_quat(v[:, [4, 5, 6, 3]]).as_matrix()
        out[obj.name] = v[:, :3] + R @ np.asarray(obj.reference_point)
        if parts and obj.part is not None:
            out[f"{obj.name}_{obj.part}"] = v[:, :3] + R @ np.asarray(obj.part_reference_point)
    return out


def direction_error_deg(measured: np.ndarray, true: np.ndarray) -> float:
    """Angle (degrees) between two 3-vectors."""
    a, b = np.asarray(measured, float), np.asarray(true, float)
    c = float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)))
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def evaluate_segmentation(raw: str | Path, truth: str | Path, *, rig: Rig | None = None, stride: int = 2,
                          tasks: list[str] | None = None, progress: bool = True) -> SegmentationReport:
    raw, truth = Path(raw), Path(truth)
    report = SegmentationReport()
    demos = [(e, d) for e in layout.EMBODIMENTS for d in layout.list_demos(raw, e)]
    if not demos:
        raise DataError("no demos found", path=raw, field="demo_id")
    renderers: dict[str, TruthRenderer] = {}
    segmenters: dict[str, ColorSegmenter] = {}
    rigs: dict[str, Rig] = {}
    for embodiment, demo in tqdm(demos, desc="eval segmentation", unit="demo", disable=not progress):
        meta = layout.read_meta(raw, embodiment, demo)
        if tasks and meta.task not in tasks:
            continue
        if meta.task not in renderers:
            renderers[meta.task] = TruthRenderer(meta.task)
            segmenters[meta.task] = ColorSegmenter.for_task(meta.task)
        cam_rig = rig
        if cam_rig is None:
            if meta.calibration not in rigs:
                rigs[meta.calibration] = load_rig(Path(truth) / "calibration" / meta.calibration / "rig.json")
            cam_rig = rigs[meta.calibration]
        tdir = layout.truth_dir(truth, embodiment, demo)
        trajectory = pd.read_parquet(tdir / "trajectory.parquet")
        episode = layout.read_robot_episode(raw, demo) if embodiment == "robot" else None
        ddir = layout.demo_dir(raw, embodiment, demo)
        frames = {c: read_frames(layout.camera_dir(ddir, c, demo), demo=demo, num_frames=meta.num_frames)
                  for c in meta.cameras}
        refs = reference_points(meta.task, trajectory, demo, parts=True)
        renderer, segmenter = renderers[meta.task], segmenters[meta.task]
        for t in range(0, meta.num_frames, stride):
            q, width = robot_joints(episode, t, demo) if episode is not None else (None, None)
            renderer.set_frame(trajectory.iloc[t], q, width)
            segs: dict[str, Segmentation] = {}
            unoccluded_all = np.ones(len(segmenter.objects), dtype=bool)
            half_visible = np.ones(len(segmenter.objects), dtype=bool)
            for cam in meta.cameras:
                seg = segmenter.segment(frames[cam][t])
                segs[cam] = seg
                labels, unoccluded = renderer.labels(cam), renderer.without_embodiment(cam)
                for i, name in enumerate(seg.objects):
                    true = labels == i + 1
                    area = int((unoccluded == i + 1).sum())
                    frac = true.sum() / area if area else 0.0
                    unoccluded_all[i] &= frac >= UNOCCLUDED
                    half_visible[i] &= frac >= HALF_VISIBLE
                    union = int((true | seg.masks[i]).sum())
                    if area == 0 or union == 0:
                        continue
                    iou = float((true & seg.masks[i]).sum() / union)
                    (report.iou_visible if frac >= HALF_VISIBLE else report.iou_occluded)[(meta.task, name)].append(iou)
            state = object_state(segs, cam_rig)
            for i, name in enumerate(state.objects):
                if state.valid[i]:
                    err = float(np.linalg.norm(state.position[i] - refs[name][t]) * 100.0)
                    report.centroid_all_cm[(meta.task, name)].append(err)
                    if unoccluded_all[i]:
                        report.centroid_cm[(meta.task, name)].append(err)
                    if half_visible[i]:
                        report.centroid_half_cm[(meta.task, name)].append(err)
                part = state.parts[i] if state.parts else None
                if part is None:
                    continue
                key, true_part = (meta.task, name), refs[f"{name}_{part}"][t]
                report.part_frames[key] += 1
                if state.part_valid[i]:
                    report.part_cm[key].append(float(np.linalg.norm(state.part_position[i] - true_part) * 100.0))
                if state.valid[i] and state.part_valid[i]:
                    ang = direction_error_deg(state.part_direction()[i], true_part - refs[name][t])
                    report.orientation_deg[key].append(ang)
                    if unoccluded_all[i]:
                        report.orientation_unoccluded_deg[key].append(ang)
            report.frames += 1
    for r in renderers.values():
        r.close()
    return report
