"""A still picture of a rollout recording (Rerun has no headless screenshot): the same data the .rrd holds,
drawn with matplotlib.

Per rollout, one row: camera-0 frames at a few re-plan frames with the planned chunk projected into the image
(orange, red where the gripper closes), the executed TCP path so far (blue), perceived object points (crosses)
and the simulator's true object positions (white rings); then the top view (x-y) of the whole rollout.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Sequence

import matplotlib
import matplotlib.pyplot as plt
import numpy as np

from pipeline.geometry.rig import Rig
from pipeline.io import atomic
from pipeline.runtime.observer import rig_at_resolution


def _project(cam, points: np.ndarray) -> np.ndarray:
    points = np.asarray(points, float).reshape(-1, 3)
    if not len(points):
        return np.zeros((0, 2))
    return np.asarray(cam.project(points), float).reshape(-1, 2)


def _key_frames(steps, n: int) -> list:
    planned = [s for s in steps if s.plan is not None and s.images]
    if len(planned) <= n:
        return planned
    return [planned[int(round(i))] for i in np.linspace(0, len(planned) - 1, n)]


def rollout_figure(rollouts: Sequence, rig: Rig, *, frames_per_rollout: int = 3, camera: str | None = None):
    """The matplotlib figure (returned, not saved)."""
    matplotlib.use("Agg", force=False)


    rows = max(len(rollouts), 1)
    cols = frames_per_rollout + 1
    fig, axes = plt.subplots(rows, cols, figsize=(3.1 * cols, 2.5 * rows), squeeze=False,
                             gridspec_kw={"width_ratios": [4 / 3] * frames_per_rollout + [1.0]})
    for row, r in zip(axes, rollouts):
        keys = _key_frames(r.steps, frames_per_rollout)
        cam_name = camera or (sorted(keys[0].images)[0] if keys else sorted(rig.cameras)[0])
        path = np.array([s.tcp_pos for s in r.steps], float)
        for ax in row[:frames_per_rollout]:
            ax.axis("off")
        for ax, step in zip(row, keys):
            rgb = step.images[cam_name]
            cam = rig_at_resolution(rig, rgb.shape[1], rgb.shape[0]).cameras[cam_name]
            ax.imshow(rgb)
            done = path[: step.frame + 1]
            uv = _project(cam, done)
            ax.plot(uv[:, 0], uv[:, 1], "-", color=(0.35, 0.55, 1.0), lw=1.5)
            plan_uv = _project(cam, step.plan)
            ax.plot(plan_uv[:, 0], plan_uv[:, 1], "-", color=(1.0, 0.55, 0.0), lw=1.5)
            closed = np.asarray(step.plan_closed, bool) if step.plan_closed is not None else np.zeros(len(plan_uv), bool)
            ax.scatter(plan_uv[:, 0], plan_uv[:, 1], s=9, c=np.where(closed, "red", "orange"), zorder=3)
            obj = [p for p in step.objects.values() if np.isfinite(p).all()]
            if obj:
                ouv = _project(cam, np.array(obj))
                ax.scatter(ouv[:, 0], ouv[:, 1], marker="x", s=25, c="cyan", lw=1.2, zorder=4)
            if step.objects_true:
                tuv = _project(cam, np.array(list(step.objects_true.values())))
                ax.scatter(tuv[:, 0], tuv[:, 1], s=40, facecolors="none", edgecolors="white", lw=1.0, zorder=4)
            ax.set_xlim(0, rgb.shape[1])
            ax.set_ylim(rgb.shape[0], 0)
            ax.set_title(f"start {r.start}, frame {step.frame} ({cam_name})", fontsize=8)
        top = row[-1]
        top.plot(path[:, 0], path[:, 1], "-", color=(0.35, 0.55, 1.0), lw=1.5, label="executed TCP")
        for i, s in enumerate(x for x in r.steps if x.plan is not None):
            top.plot(s.plan[:, 0], s.plan[:, 1], "-", color=(1.0, 0.55, 0.0), lw=0.8, alpha=0.7,
                     label="planned chunks" if i == 0 else None)
        first, last = r.steps[0], r.steps[-1]
        for name, p in first.objects_true.items():
            q = last.objects_true.get(name, p)
            top.annotate("", xy=(q[0], q[1]), xytext=(p[0], p[1]), arrowprops={"arrowstyle": "->", "color": "0.3"})
            top.scatter([p[0]], [p[1]], s=16, c="0.3")
            top.text(p[0], p[1], f" {name}", fontsize=6, color="0.3")
        top.set_aspect("equal", adjustable="datalim")
        top.set_xlabel("x (m)", fontsize=7)
        top.set_ylabel("y (m)", fontsize=7)
        top.tick_params(labelsize=6)
        top.set_title(f"top view: {r.outcome}", fontsize=8, color="green" if r.result.success else "red")
        top.legend(fontsize=6, loc="best")
    if rollouts:
        wins = sum(r.result.success for r in rollouts)
        fig.suptitle(f"{rollouts[0].method} policy on {rollouts[0].task}: {wins}/{len(rollouts)} successes "
                     "(blue executed TCP, orange planned chunk, cyan x perceived objects, white o true objects)",
                     fontsize=8)
    fig.tight_layout()
    return fig


def write_rollout_picture(rollouts: Sequence, rig: Rig, out: str | Path, *, dpi: int = 110, **kwargs) -> Path:
    """Save `rollout_figure` as a PNG (atomically)."""
    fig = rollout_figure(rollouts, rig, **kwargs)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    atomic.write_bytes(Path(out), buf.getvalue())
    return Path(out)
