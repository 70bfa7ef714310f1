"""`xdiff eval segmentation` and `xdiff perception observe`."""

from __future__ import annotations

import math
from pathlib import Path

import click
import pandas as pd

from pipeline.geometry.rig import load_rig
from pipeline.io import layout
from pipeline.perception.demo import build_demo_observations, write_demo_observations
from pipeline.perception.segmentation_eval import (CENTROID_TARGET_CM, IOU_TARGET, ORIENTATION_TARGET_DEG,
                                                   evaluate_segmentation)


def _fmt(value: float, digits: int = 3) -> str:
    return "n/a" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.{digits}f}"


def register(main: click.Group) -> None:
    eval_group = main.commands["eval"]

    @eval_group.command("segmentation")
    @click.option("--raw", "raw", type=click.Path(exists=True, file_okay=False, path_type=Path), required=True)
    @click.option("--truth", "truth", type=click.Path(exists=True, file_okay=False, path_type=Path), required=True)
    @click.option("--rig", "rig_path", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
                  help="Calibrated rig for triangulation (default: the truth rig of each demo's session).")
    @click.option("--stride", type=click.IntRange(min=1), default=2, show_default=True,
                  help="Evaluate every n-th frame.")
    @click.option("--task", "tasks", multiple=True, help="Only these tasks (repeatable).")
    def eval_segmentation(raw: Path, truth: Path, rig_path: Path | None, stride: int, tasks: tuple[str, ...]) -> None:
        """Mean IoU per task object (visible / occluded frames) and object-centroid error in cm."""
        rig = load_rig(rig_path) if rig_path else None
        report = evaluate_segmentation(raw, truth, rig=rig, stride=stride, tasks=list(tasks) or None)
        rows = report.rows()
        click.echo(f"frames evaluated: {report.frames} (stride {stride}); rig: {rig_path or 'truth'}")
        click.echo(f"{'task':<14}{'object':<10}{'IoU visible':>12}{'(n)':>6}{'IoU occluded':>14}{'(n)':>6}"
                   f"{'centroid cm':>13}{'(n)':>6}{'half-vis cm':>13}{'all cm':>9}")
        for r in rows.itertuples():
            click.echo(f"{r.task:<14}{r.object:<10}{_fmt(r.iou_visible):>12}{r.n_visible:>6}"
                       f"{_fmt(r.iou_occluded):>14}{r.n_occluded:>6}{_fmt(r.centroid_cm, 2):>13}{r.n_centroid:>6}"
                       f"{_fmt(r.centroid_half_cm, 2):>13}{_fmt(r.centroid_all_cm, 2):>9}")
        oriented = rows[rows["n_orientation"] > 0]
        if len(oriented):
            click.echo(f"{'task':<14}{'object':<10}{'orient. deg':>12}{'p90':>7}{'unocc.':>8}{'(n)':>6}"
                       f"{'coverage':>10}{'part cm':>9}  (orientation: object -> part keypoint direction, medians)")
            for r in oriented.itertuples():
                click.echo(f"{r.task:<14}{r.object:<10}{_fmt(r.orientation_deg, 2):>12}{_fmt(r.orientation_p90_deg, 1):>7}"
                           f"{_fmt(r.orientation_unoccluded_deg, 2):>8}{r.n_orientation:>6}"
                           f"{_fmt(r.orientation_coverage, 3):>10}{_fmt(r.part_cm, 2):>9}")
        click.echo(f"targets: IoU visible >= {IOU_TARGET} per object, centroid <= {CENTROID_TARGET_CM} cm "
                   "(IoU: frames where the object is at least half visible; centroid: frames where it is >= 90% visible "
                   f"in every camera), orientation median <= {ORIENTATION_TARGET_DEG:g} deg (all measured frames)")
        click.echo(f"segmentation_ok={'true' if report.ok() else 'false'}")

    perception = main.commands.get("perception")
    if perception is None:
        @main.group("perception")
        def perception() -> None:
            """Segmentation and embodiment-agnostic observations."""

    @perception.command("observe")
    @click.option("--raw", "raw", type=click.Path(exists=True, file_okay=False, path_type=Path), required=True)
    @click.option("--rig", "rig_path", type=click.Path(exists=True, dir_okay=False, path_type=Path), required=True)
    @click.option("--trajectory", "trajectory_path", type=click.Path(exists=True, path_type=Path), default=None,
                  help="Unified trajectory Parquet (file or folder) for the end-effector overlay.")
    @click.option("--out", "out", type=click.Path(file_okay=False, path_type=Path), required=True)
    @click.option("--size", type=click.IntRange(min=16, max=512), default=96, show_default=True)
    @click.option("--demo", "demos", multiple=True, help="Only these demos (repeatable).")
    def observe(raw: Path, rig_path: Path, trajectory_path: Path | None, out: Path, size: int,
                demos: tuple[str, ...]) -> None:
        """Write <out>/<demo>/observations.parquet (masked PNGs) and object_state.parquet per demo."""
        rig = load_rig(rig_path)
        trajectory = pd.read_parquet(trajectory_path) if trajectory_path else None
        for embodiment in layout.EMBODIMENTS:
            for demo in layout.list_demos(raw, embodiment):
                if demos and demo not in demos:
                    continue
                result = build_demo_observations(raw, embodiment, demo, rig, trajectory=trajectory, size=size,
                                                 progress=True)
                obs_path, state_path = write_demo_observations(out, demo, result)
                click.echo(f"{demo}: {obs_path} {state_path}")
