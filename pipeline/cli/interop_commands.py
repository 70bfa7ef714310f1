"""`xdiff export lerobot`, `xdiff import lerobot`, `xdiff view`: LeRobot v3.0 datasets and Rerun recordings."""

from __future__ import annotations

import os
from pathlib import Path

import click

from pipeline.errors import DataError


def _default(env: str, fallback: str) -> Path:
    return Path(os.environ.get(env, fallback))


def register(main: click.Group) -> None:
    main.add_command(export_group)
    main.add_command(import_group)
    main.add_command(view_command)


@click.group("export")
def export_group() -> None:
    """Export pipeline data to other tools' formats."""


@click.group("import")
def import_group() -> None:
    """Import other tools' datasets into the raw format (docs/data-format.md)."""


@export_group.command("lerobot")
@click.option("--task", required=True, help="Task name, e.g. push_plate.")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="Dataset folder to write (LeRobot v3.0 layout).")
@click.option("--raw", type=click.Path(file_okay=False, path_type=Path),
              default=lambda: _default("XDIFF_RAW_ROOT", "data/raw"), show_default="data/raw")
@click.option("--outputs", type=click.Path(file_okay=False, path_type=Path),
              default=lambda: _default("XDIFF_OUTPUTS_ROOT", "data/outputs"), show_default="data/outputs",
              help="Pipeline outputs (trajectories, k*); missing ones are recomputed from --raw.")
@click.option("--vcodec", default="libsvtav1", show_default=True, help="Video codec (LeRobot's default: AV1).")
@click.option("--description", default=None, help="Task string stored in the dataset (default: the task name).")
@click.option("--overwrite", is_flag=True, help="Replace OUT if it holds a dataset.")
def export_lerobot_command(task: str, out: Path, raw: Path, outputs: Path, vcodec: str, description: str | None,
                           overwrite: bool) -> None:
    """Robot demos and retargeted human demos of TASK as one LeRobot v3.0 dataset."""
    from pipeline.interop.lerobot_dataset import ExportConfig, export_lerobot
    from pipeline.interop.sources import pipeline_episodes

    try:
        episodes, kstar, errors = pipeline_episodes(task, raw, outputs if outputs.is_dir() else None)
        for demo, message in errors.items():
            click.echo(f"skipped {demo}: {message}", err=True)
        summary = export_lerobot(episodes, out, task=task, kstar=kstar,
                                 config=ExportConfig(vcodec=vcodec, task_description=description, overwrite=overwrite))
    except DataError as exc:
        raise click.ClickException(str(exc)) from exc
    robots = sum(ep.embodiment == "robot" for ep in episodes)
    click.echo(f"wrote {summary.path}: {summary.episodes} episodes ({robots} robot, {summary.episodes - robots} human), "
               f"{summary.frames} frames, k* for {len(kstar)} chunks, {summary.total_bytes / 1e6:.2f} MB "
               f"in {summary.seconds:.1f} s")


@import_group.command("lerobot")
@click.argument("dataset", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--out", type=click.Path(file_okay=False, path_type=Path),
              default=lambda: _default("XDIFF_RAW_ROOT", "data/raw"), show_default="data/raw", help="Raw tree.")
@click.option("--calibration", default=None, help="Calibration session, when the dataset records none.")
@click.option("--task", default=None, help="Task name, when the dataset's task string is not one.")
@click.option("--joints", default="observation.joint_pos", show_default=True,
              help="Feature (or feature:name) with the 7 arm joint positions.")
@click.option("--gripper-width", default="observation.gripper_width", show_default=True)
@click.option("--gripper-closed", default="observation.state:gripper", show_default=True,
              help="Feature[:name] whose value > 0.5 means closed.")
@click.option("--png", is_flag=True, help="Write camera frames as PNG files instead of video.mp4.")
@click.option("--overwrite", is_flag=True, help="Replace demos that already exist.")
def import_lerobot_command(dataset: Path, out: Path, calibration, task, joints, gripper_width, gripper_closed,
                           png: bool, overwrite: bool) -> None:
    """Panda episodes of a LeRobot v3.0 DATASET as robot demos in the raw format."""
    from pipeline.interop.lerobot_dataset import ImportSpec, import_lerobot

    spec = ImportSpec(joints=joints, gripper_width=gripper_width, gripper_closed=gripper_closed,
                      calibration=calibration, task=task, video_form="png" if png else "mp4", overwrite=overwrite)
    try:
        summary = import_lerobot(dataset, out, spec)
    except DataError as exc:
        raise click.ClickException(str(exc)) from exc
    for label, message in summary.skipped.items():
        click.echo(f"skipped {label}: {message}", err=True)
    click.echo(f"imported {len(summary.imported)} robot demos into {out} in {summary.seconds:.1f} s")
    if summary.skipped and not summary.imported:
        raise SystemExit(1)


@click.command("view")
@click.argument("demo")
@click.option("--raw", type=click.Path(file_okay=False, path_type=Path),
              default=lambda: _default("XDIFF_RAW_ROOT", "data/raw"), show_default="data/raw")
@click.option("--outputs", type=click.Path(file_okay=False, path_type=Path),
              default=lambda: _default("XDIFF_OUTPUTS_ROOT", "data/outputs"), show_default="data/outputs")
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Recording to write (default: DEMO.rrd); open it with `rerun FILE`.")
@click.option("--no-masks", is_flag=True, help="Skip segmentation (masks and recomputed object points).")
@click.option("--spawn", is_flag=True, help="Also open the Rerun viewer on the file.")
def view_command(demo: str, raw: Path, outputs: Path, out: Path | None, no_masks: bool, spawn: bool) -> None:
    """Write a Rerun recording of DEMO: cameras, keypoints, 3D hand, TCP path, gripper, objects, k*."""
    from pipeline.interop.rerun_view import demo_view_from_raw, write_demo_recording

    out = out or Path(f"{demo}.rrd")
    try:
        view = demo_view_from_raw(raw, demo, outputs if outputs.is_dir() else None, segment=not no_masks)
        counts = write_demo_recording(view, out)
    except DataError as exc:
        raise click.ClickException(str(exc)) from exc
    click.echo(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB): " + ", ".join(f"{k}={v}" for k, v in counts.items()))
    if spawn:
        import subprocess
        import sys

        subprocess.Popen([sys.executable, "-m", "rerun", str(out)])
