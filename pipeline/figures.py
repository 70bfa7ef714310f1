"""Matplotlib figures of each stage's output, for the Dagster metadata and reports (returned, not saved)."""

from __future__ import annotations

from typing import Mapping, Optional

import matplotlib

matplotlib.use("Agg", force=False)
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402


def reprojection_bars(result, limit_px: float):
    """Board and anchor reprojection RMS per camera of a CalibrationResult."""
    cams = list(result.per_camera)
    fig, ax = plt.subplots(figsize=(4, 2.5))
    x = range(len(cams))
    ax.bar([i - 0.2 for i in x], [result.per_camera[c].camera.rms_px for c in cams], 0.4, label="boards")
    ax.bar([i + 0.2 for i in x], [result.per_camera[c].anchor_rms_px for c in cams], 0.4, label="anchor")
    ax.axhline(limit_px, color="r", ls="--", lw=1)
    ax.set_xticks(list(x), cams)
    ax.set_ylabel("reprojection RMS (px)")
    ax.legend(fontsize=7)
    return fig


def reprojection_over_time(points: pd.DataFrame):
    fig, ax = plt.subplots(figsize=(4, 2.5))
    per_frame = points.groupby("frame")["reproj_err_px"].median()
    ax.plot(per_frame.index, per_frame.to_numpy(), lw=1)
    ax.set_xlabel("frame")
    ax.set_ylabel("median reprojection error (px)")
    return fig


def trajectory_3d(trajectory: pd.DataFrame):
    """The TCP path in the base frame; red dots where the gripper is closed."""
    fig = plt.figure(figsize=(3.2, 3.2))
    ax = fig.add_subplot(projection="3d")
    ax.plot(trajectory["ee_pos_x"], trajectory["ee_pos_y"], trajectory["ee_pos_z"], lw=1)
    closed = trajectory["gripper"] > 0.5
    ax.scatter(trajectory.loc[closed, "ee_pos_x"], trajectory.loc[closed, "ee_pos_y"],
               trajectory.loc[closed, "ee_pos_z"], s=3, c="r")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_zlabel("z")
    return fig


def masked_image_strip(observations: pd.DataFrame, demo: str):
    """The middle frame's masked image of every camera, contrast-stretched to its content."""
    from pipeline.perception.observation_store import decode_png

    cams = sorted(observations["camera"].unique())
    frames = observations["frame"]
    mid = int(frames.max()) // 2
    fig, axes = plt.subplots(1, len(cams), figsize=(2.2 * len(cams), 2.4), squeeze=False)
    for ax, cam in zip(axes[0], cams):
        row = observations[(observations["camera"] == cam) & (frames == mid)].iloc[0]
        image = decode_png(row["png"], demo=demo, frame=mid).astype(float)
        top = max(float(image.max()), 1.0)
        ax.imshow((image / top * 255).astype(np.uint8))
        ax.set_title(f"{cam} frame {mid}", fontsize=7)
        ax.axis("off")
    return fig


def curves(x, ys: Mapping[str, np.ndarray], xlabel: str, ylabel: str, hline: Optional[float] = None):
    fig, ax = plt.subplots(figsize=(4, 2.5))
    for label, y in ys.items():
        ax.plot(x, y, lw=1, label=label)
    if hline is not None:
        ax.axhline(hline, color="r", ls="--", lw=1)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if len(ys) > 1:
        ax.legend(fontsize=7)
    return fig


def kstar_histogram(kstar: np.ndarray, num_train_timesteps: int):
    fig, ax = plt.subplots(figsize=(4, 2.5))
    ax.hist(kstar, bins=np.arange(0, num_train_timesteps + 2) - 0.5)
    ax.set_xlabel("k*")
    ax.set_ylabel("human chunks")
    return fig
