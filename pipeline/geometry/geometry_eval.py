"""`xdiff eval geometry`: run calibration -> ingestion -> triangulation -> retargeting -> feasibility on
generated data and compare every stage with the simulator's ground truth (data/truth)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from pipeline.errors import DataError
from pipeline.geometry.calibration import CalibrationConfig, calibrate_session
from pipeline.geometry.feasibility import FeasibilityConfig, agreement, replay_trajectory
from pipeline.geometry.keypoints import IngestConfig, ingest_demo
from pipeline.geometry.retarget import RetargetConfig, RobotConfig, matrix_from_rot6d, retarget_hand, robot_trajectory
from pipeline.geometry.rig import Rig, load_rig, rotation_angle_deg
from pipeline.geometry.triangulation import TriangulationConfig, points_array, triangulate_demo
from pipeline.io import atomic
from pipeline.io.layout import list_demos, read_meta, read_robot_episode, truth_dir
from pipeline.io.names import child
from pipeline.schema import EE_POS, EE_QUAT, EE_ROT6D, GRIPPER, NUM_HAND_JOINTS

TARGETS = {
    "calibration_rms_px": 0.3, "focal_error_pct": 0.5, "extrinsics_mm": 2.0, "extrinsics_deg": 0.2,
    "triangulation_median_mm": 5.0, "retarget_position_cm": 1.0, "retarget_orientation_deg": 10.0,
    "gripper_correct_pct": 95.0, "feasibility_agreement_pct": 90.0,
}
HIGHER_IS_BETTER = {"gripper_correct_pct", "feasibility_agreement_pct"}


@dataclass(frozen=True)
class GeometryConfig:
    calibration: CalibrationConfig = CalibrationConfig()
    ingest: IngestConfig = IngestConfig()
    triangulation: TriangulationConfig = TriangulationConfig()
    retarget: RetargetConfig = RetargetConfig()
    robot: RobotConfig = RobotConfig()
    feasibility: FeasibilityConfig = FeasibilityConfig()
    run_feasibility: bool = True
    show_progress: bool = True


@dataclass
class GeometryReport:
    figures: dict[str, float] = field(default_factory=dict)
    per_camera: dict[str, dict[str, float]] = field(default_factory=dict)
    per_demo: dict[str, dict[str, Any]] = field(default_factory=dict)
    errors: dict[str, str] = field(default_factory=dict)  # demo or session -> DataError text

    @property
    def ok(self) -> bool:
        checks = []
        for key, target in TARGETS.items():
            value = self.figures.get(key, float("nan"))
            checks.append(value >= target if key in HIGHER_IS_BETTER else value <= target)
        return bool(all(checks)) and not self.errors

    def lines(self) -> list[str]:
        f = self.figures
        g = lambda k: f.get(k, float("nan"))
        out = [
            f"calibration rms_px={g('calibration_rms_px'):.3f} (target <= 0.3)",
            f"calibration focal_err_pct={g('focal_error_pct'):.3f} (target <= 0.5)",
            f"calibration extrinsics_mm={g('extrinsics_mm'):.2f} extrinsics_deg={g('extrinsics_deg'):.3f} "
            f"(target <= 2 mm, <= 0.2 deg)",
            f"triangulation median_mm={g('triangulation_median_mm'):.2f} p90_mm={g('triangulation_p90_mm'):.2f} "
            f"(target median <= 5)",
            f"retargeting position_cm={g('retarget_position_cm'):.2f} orientation_deg="
            f"{g('retarget_orientation_deg'):.2f} (target <= 1 cm, <= 10 deg)",
            f"retargeting gripper_pct={g('gripper_correct_pct'):.1f} (target >= 95)",
            f"feasibility agreement_pct={g('feasibility_agreement_pct'):.1f} (target >= 90)",
        ]
        for name, text in sorted(self.errors.items()):
            out.append(f"error {name}: {text}")
        out.append(f"geometry_ok={'true' if self.ok else 'false'}")
        return out


def compare_rigs(estimate: Rig, truth: Rig) -> dict[str, dict[str, float]]:
    out = {}
    for name, cam in estimate.cameras.items():
        true = truth.cameras[name]
        out[name] = {
            "rms_px": float(cam.rms_px) if cam.rms_px is not None else float("nan"),
            "focal_error_pct": float(100 * max(abs(cam.K[0, 0] / true.K[0, 0] - 1), abs(cam.K[1, 1] / true.K[1, 1] - 1))),
            "extrinsics_mm": float(1000 * np.linalg.norm(cam.center_base - true.center_base)),
            "extrinsics_deg": float(rotation_angle_deg(cam.R, true.R)),
        }
    return out


def _truth_keypoints(path: Path, demo: str) -> np.ndarray:
    if not path.is_file():
        raise DataError("truth file is missing", path=path, demo=demo)
    table = pd.read_parquet(path)
    cols = next((c for c in (["x", "y", "z"], ["pos_x", "pos_y", "pos_z"]) if set(c) <= set(table.columns)), None)
    if cols is None:
        raise DataError("no x, y, z columns", path=path, demo=demo, field="x")
    F = int(table["frame"].max()) + 1
    out = np.full((F, NUM_HAND_JOINTS, 3), np.nan)
    out[table["frame"].to_numpy(int), table["joint"].to_numpy(int)] = table[cols].to_numpy(float)
    return out


def _feasibility_truth(obj: dict[str, Any]) -> bool:
    for key in ("feasible", "success"):
        if isinstance(obj.get(key), bool):
            return obj[key]
    replay = obj.get("replay") or {}
    if isinstance(replay.get("success"), bool):
        return replay["success"]
    raise KeyError("feasible")


def _read_plain_json(path: Path, demo: str) -> dict[str, Any]:
    if not path.is_file():
        raise DataError("truth file is missing", path=path, demo=demo)
    return json.loads(path.read_text())


def evaluate_geometry(raw: str | Path, truth: str | Path, config: GeometryConfig = GeometryConfig(),
                      out: str | Path | None = None) -> GeometryReport:
    """Run every geometry stage on `raw` and score it against `truth`. Writes stage outputs to `out`."""
    raw, truth = Path(raw), Path(truth)
    report = GeometryReport()
    rigs: dict[str, Rig] = {}
    cam_figures: list[dict[str, float]] = []
    sessions = sorted(p.name for p in (raw / "calibration").iterdir() if p.is_dir()) if (raw / "calibration").is_dir() else []
    for session in sessions:
        try:
            result = calibrate_session(raw, session, config.calibration)
        except DataError as exc:
            report.errors[f"calibration/{session}"] = str(exc)
            continue
        rigs[session] = result.rig
        if out is not None:
            atomic.write_json(child(Path(out) / "calibration", session, field="session") / "rig.json",
                              result.rig.to_json())
        true_rig = load_rig(child(truth / "calibration", session, field="session") / "rig.json")
        for cam, figs in compare_rigs(result.rig, true_rig).items():
            report.per_camera[f"{session}/{cam}"] = figs
            cam_figures.append(figs)
    if cam_figures:
        for key in ("rms_px", "focal_error_pct", "extrinsics_mm", "extrinsics_deg"):
            report.figures["calibration_rms_px" if key == "rms_px" else key] = max(f[key] for f in cam_figures)

    tri_errors, pos_errors, rot_errors, grip_hits = [], [], [], []
    predicted, labels = {}, {}
    demos = list_demos(raw, "human")
    for demo in tqdm(demos, desc="human demos", disable=not config.show_progress):
        try:
            meta = read_meta(raw, "human", demo)
            if meta.calibration not in rigs:
                raise DataError(f"calibration {meta.calibration!r} is not available", demo=demo, field="calibration")
            rig = rigs[meta.calibration]
            sizes = {n: (c.width, c.height) for n, c in rig.cameras.items()}
            keypoints = ingest_demo(raw, demo, sizes, config.ingest, meta=meta)
            points = triangulate_demo(keypoints, rig, config.triangulation, num_frames=meta.num_frames)
            trajectory = retarget_hand(points, demo=demo, task=meta.task, config=config.retarget)
        except DataError as exc:
            report.errors[demo] = str(exc)
            continue
        if out is not None:
            atomic.write_parquet(child(Path(out) / "human", demo, field="demo_id") / "keypoints.parquet", keypoints)
            atomic.write_parquet(child(Path(out) / "human", demo, field="demo_id") / "points3d.parquet", points)
            atomic.write_parquet(child(Path(out) / "human", demo, field="demo_id") / "trajectory.parquet", trajectory)
        tdir = truth_dir(truth, "human", demo)
        true_kp = _truth_keypoints(tdir / "keypoints3d.parquet", demo)
        est_kp = points_array(points)
        n = min(len(true_kp), len(est_kp))
        err = np.linalg.norm(est_kp[:n] - true_kp[:n], axis=-1).ravel()
        tri_errors.append(err[np.isfinite(err)])
        true_traj = pd.read_parquet(tdir / "trajectory.parquet").set_index("frame")
        est = trajectory.set_index("frame").reindex(true_traj.index)
        ok = est[EE_POS].notna().all(axis=1).to_numpy()
        pos_errors.append(np.linalg.norm(est[EE_POS].to_numpy()[ok] - true_traj[EE_POS].to_numpy()[ok], axis=1))

        R_true = Rotation.from_quat(true_traj[EE_QUAT].to_numpy()[ok][:, [1, 2, 3, 0]]).as_matrix()
        rot_errors.append(rotation_angle_deg(matrix_from_rot6d(est[EE_ROT6D].to_numpy()[ok]), R_true))
        grip_hits.append(est[GRIPPER].to_numpy()[ok] == (true_traj[GRIPPER].to_numpy()[ok] > 0.5))
        report.per_demo[demo] = {"triangulation_median_mm": float(1000 * np.nanmedian(err)),
                                 "position_median_cm": float(100 * np.median(pos_errors[-1])),
                                 "orientation_median_deg": float(np.median(rot_errors[-1]))}
        if config.run_feasibility:
            try:
                feas_truth = _read_plain_json(tdir / "feasibility.json", demo)
                state = meta.raw.get("scene")  # the operator's object layout, from meta.json (optional)
                result = replay_trajectory(trajectory, meta.task, state, config.feasibility)
                labels[demo] = _feasibility_truth(feas_truth)
                if not result.skipped:  # skipped replays (no scene) are left out of the agreement
                    predicted[demo] = result.feasible
                report.per_demo[demo].update(feasible=result.feasible, failure_reason=result.failure_reason,
                                             tracking_error_mean_m=result.tracking_error_mean_m,
                                             truth_feasible=labels[demo], feasibility_skipped=result.skip_reason)
                if out is not None:
                    atomic.write_json(child(Path(out) / "human", demo, field="demo_id") / "feasibility.json",
                                      result.to_dict())
            except (DataError, KeyError) as exc:
                report.errors[f"feasibility/{demo}"] = str(exc)
    if tri_errors:
        all_err = np.concatenate(tri_errors)
        report.figures["triangulation_median_mm"] = float(1000 * np.median(all_err))
        report.figures["triangulation_p90_mm"] = float(1000 * np.percentile(all_err, 90))
        report.figures["retarget_position_cm"] = float(100 * np.median(np.concatenate(pos_errors)))
        report.figures["retarget_orientation_deg"] = float(np.median(np.concatenate(rot_errors)))
        report.figures["retarget_orientation_p90_deg"] = float(np.percentile(np.concatenate(rot_errors), 90))
        report.figures["gripper_correct_pct"] = float(100 * np.mean(np.concatenate(grip_hits)))
    if predicted:
        report.figures["feasibility_agreement_pct"] = 100 * agreement(predicted, labels)

    # Robot episodes: the same schema through logged poses, checked against FK and the truth.
    for demo in list_demos(raw, "robot"):
        try:
            meta = read_meta(raw, "robot", demo)
            episode = read_robot_episode(raw, demo, meta)
            trajectory = robot_trajectory(episode, meta, config.robot)
        except DataError as exc:
            report.errors[demo] = str(exc)
            continue
        if out is not None:
            atomic.write_parquet(child(Path(out) / "robot", demo, field="demo_id") / "trajectory.parquet", trajectory)
        path = truth_dir(truth, "robot", demo) / "trajectory.parquet"
        if path.is_file():
            true_traj = pd.read_parquet(path)
            n = min(len(true_traj), len(trajectory))
            err = np.linalg.norm(trajectory[EE_POS].to_numpy()[:n] - true_traj[EE_POS].to_numpy()[:n], axis=1)
            report.per_demo[demo] = {"position_max_mm": float(1000 * err.max())}
    return report
