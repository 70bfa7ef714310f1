"""Matplotlib figures of each stage's output, for the Dagster metadata and reports (returned, not saved).

Each has a title, axis labels with units and a legend where it draws more than one series; the sizes are for
about 100 dpi (assets_defs.stages.common.figure_metadata renders them at least 600 px wide)."""

from __future__ import annotations

from typing import Mapping, Optional

import matplotlib

from pipeline.perception.observation_store import decode_png

matplotlib.use("Agg", force=False)
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402


def reprojection_bars(result, limit_px: float):
    """Board and anchor reprojection RMS per camera of a CalibrationResult."""
    cams = list(result.per_camera)
    fig, ax = plt.subplots(figsize=(7, 3.8))
    x = range(len(cams))
    ax.bar([i - 0.2 for i in x], [result.per_camera[c].camera.rms_px for c in cams], 0.4, label="boards")
    ax.bar([i + 0.2 for i in x], [result.per_camera[c].anchor_rms_px for c in cams], 0.4, label="anchor")
    ax.axhline(limit_px, color="r", ls="--", lw=1, label=f"limit ({limit_px:g} px)")
    ax.set_xticks(list(x), cams)
    ax.set_xlabel("camera")
    ax.set_ylabel("reprojection RMS (px)")
    ax.set_title("Calibration reprojection error per camera")
    ax.legend(fontsize=8)
    return fig


def reprojection_over_time(points: pd.DataFrame):
    """Median reprojection error of the triangulated hand keypoints per video frame."""
    fig, ax = plt.subplots(figsize=(7, 3.8))
    per_frame = points.groupby("frame")["reproj_err_px"].median()
    ax.plot(per_frame.index, per_frame.to_numpy(), lw=1)
    ax.set_xlabel("frame (video frame index)")
    ax.set_ylabel("median reprojection error (px)")
    ax.set_title("Hand keypoint reprojection error over the demo")
    return fig


def trajectory_3d(trajectory: pd.DataFrame):
    """The TCP path in the base frame; red dots where the gripper is closed."""
    fig = plt.figure(figsize=(7, 5.6))
    ax = fig.add_subplot(projection="3d")
    ax.plot(trajectory["ee_pos_x"], trajectory["ee_pos_y"], trajectory["ee_pos_z"], lw=1, label="TCP path")
    closed = trajectory["gripper"] > 0.5
    ax.scatter(trajectory.loc[closed, "ee_pos_x"], trajectory.loc[closed, "ee_pos_y"],
               trajectory.loc[closed, "ee_pos_z"], s=4, c="r", label="gripper closed")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.set_title("TCP path in the robot base frame")
    ax.legend(fontsize=8, loc="upper left")
    return fig


def masked_image_strip(observations: pd.DataFrame, demo: str):
    """The middle frame's masked image of every camera, contrast-stretched to its content."""
    cams = sorted(observations["camera"].unique())
    frames = observations["frame"]
    mid = int(frames.max()) // 2
    fig, axes = plt.subplots(1, len(cams), figsize=(max(7.0, 3.5 * len(cams)), 3.8), squeeze=False)
    for ax, cam in zip(axes[0], cams):
        row = observations[(observations["camera"] == cam) & (frames == mid)].iloc[0]
        image = decode_png(row["png"], demo=demo, frame=mid).astype(float)
        top = max(float(image.max()), 1.0)
        ax.imshow((image / top * 255).astype(np.uint8))
        ax.set_title(f"{cam}, frame {mid}", fontsize=9)
        ax.axis("off")
    fig.suptitle("Masked object images (what the image policies see), middle frame")
    return fig


def curves(x, ys: Mapping[str, np.ndarray], xlabel: str, ylabel: str, hline: Optional[float] = None,
           title: str = "", hline_label: str = ""):
    """One line per series of ys (a legend when there are several, or a reference line)."""
    fig, ax = plt.subplots(figsize=(7, 3.8))
    for label, y in ys.items():
        ax.plot(x, y, lw=1, label=label)
    if hline is not None:
        ax.axhline(hline, color="r", ls="--", lw=1, label=hline_label or f"reference {hline:g}")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    if len(ys) + (hline is not None) > 1:
        ax.legend(fontsize=8)
    return fig


def kstar_histogram(kstar: np.ndarray, num_train_timesteps: int):
    """k* of every human chunk; the last bin (k* = K) holds the chunks never usable."""
    fig, ax = plt.subplots(figsize=(7, 3.8))
    ax.hist(kstar, bins=np.arange(0, num_train_timesteps + 2) - 0.5)
    ax.set_xlabel(f"k* (diffusion step; {num_train_timesteps} = never usable)")
    ax.set_ylabel("human chunks (count)")
    ax.set_title("k* of the task's human chunks")
    return fig


def reliability_curve(reliability: Mapping, title: str = "Classifier reliability on held-out chunks"):
    """Binned predicted p(robot) against the observed robot share (pipeline.learning.calibration.reliability): one
    line per group of k, the diagonal where a calibrated classifier lies."""
    fig, ax = plt.subplots(figsize=(7.5, 5))
    ax.plot([0, 1], [0, 1], color="grey", ls=":", lw=1, label="perfectly calibrated")
    for name, group in reliability.get("groups", {}).items():
        pairs = [(p, o) for p, o in zip(group["predicted"], group["observed"]) if p is not None and o is not None]
        if not pairs:
            continue
        predicted, observed = zip(*pairs)
        ax.plot(predicted, observed, marker="o", ms=3, lw=1.4 if name.endswith("all k") else 0.8,
                ls="--" if name.startswith(("uncalibrated", "Platt")) else "-", label=name)
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_xlabel("predicted p(robot) (probability, bin mean)")
    ax.set_ylabel("observed robot share (fraction, classes balanced)")
    ax.set_title(f"{title} ({reliability.get('robot_chunks', 0)} robot, {reliability.get('human_chunks', 0)} human)")
    ax.legend(fontsize=8, loc="upper left")
    return fig
