"""`xdiff export lerobot`, `xdiff import lerobot`, `xdiff view`: LeRobot v3.0 datasets and Rerun recordings."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import click

from pipeline.errors import DataError
from pipeline.geometry.rig import load_rig
from pipeline.interop.lerobot_dataset import ExportConfig, ImportSpec, export_lerobot, import_lerobot
from pipeline.interop.rerun_view import (demo_view_from_raw, rollout_starts, write_demo_recording,
                                         write_rollouts_recording)
from pipeline.interop.rollout_picture import write_rollout_picture
from pipeline.interop.sources import pipeline_episodes
from pipeline.sim.episodes import FRAME_RATE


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
@click.argument("demo", required=False)
@click.option("--raw", type=click.Path(file_okay=False, path_type=Path),
              default=lambda: _default("XDIFF_RAW_ROOT", "data/raw"), show_default="data/raw")
@click.option("--outputs", type=click.Path(file_okay=False, path_type=Path),
              default=lambda: _default("XDIFF_OUTPUTS_ROOT", "data/outputs"), show_default="data/outputs")
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Recording to write (default: DEMO.rrd, or rollout-<task>.rrd); open it with `rerun FILE`.")
@click.option("--no-masks", is_flag=True, help="Skip segmentation (masks and recomputed object points).")
@click.option("--spawn", is_flag=True, help="Also open the Rerun viewer on the file.")
@click.option("--rollout", "policy_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Instead of a demo: roll out this stored policy (a DiffusionPolicy folder) in simulation.")
@click.option("--task", default=None, help="--rollout: the task (default: from the policy's state columns).")
@click.option("--starts", default=3, show_default=True, type=click.IntRange(1, 100),
              help="--rollout: how many seeded starts (the bench's starts 0..N-1).")
@click.option("--first-start", default=0, show_default=True, type=click.IntRange(0), help="--rollout: first start.")
@click.option("--bench-seed", default=7, show_default=True, help="--rollout: seed of the starts (7: the dev split).")
@click.option("--seed", default=0, show_default=True, help="--rollout: the policy's sampling seed.")
@click.option("--rig", "rig_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="--rollout: calibrated rig JSON for perception (default: the simulator's true cameras).")
@click.option("--timeout-factor", default=1.4, show_default=True, type=float,
              help="--rollout: rollout length as a multiple of the task's episode time.")
@click.option("--observed-only", is_flag=True, help="--rollout: images only of the frames the policy observed.")
@click.option("--png", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="--rollout: also write a still picture of the recording (cameras with the plans, paths).")
def view_command(demo: str | None, raw: Path, outputs: Path, out: Path | None, no_masks: bool, spawn: bool,
                 policy_dir: Path | None, task: str | None, starts: int, first_start: int, bench_seed: int, seed: int,
                 rig_path: Path | None, timeout_factor: float, observed_only: bool, png: Path | None) -> None:
    """Write a Rerun recording of DEMO (cameras, keypoints, 3D hand, TCP path, gripper, objects, k*), or with
    --rollout POLICY_DIR of simulated rollouts (cameras, planned chunks, executed TCP path, objects, outcome)."""
    if (demo is None) == (policy_dir is None):
        raise click.UsageError("give either DEMO or --rollout POLICY_DIR")
    if policy_dir is not None:
        out = _view_rollouts(policy_dir, out, task=task, starts=range(first_start, first_start + starts),
                       bench_seed=bench_seed, seed=seed, rig_path=rig_path, timeout_factor=timeout_factor,
                       every_frame=not observed_only, png=png)
    else:
        if png is not None:
            raise click.UsageError("--png is for --rollout")

        out = out or Path(f"{demo}.rrd")
        try:
            view = demo_view_from_raw(raw, demo, outputs if outputs.is_dir() else None, segment=not no_masks)
            counts = write_demo_recording(view, out)
        except DataError as exc:
            raise click.ClickException(str(exc)) from exc
        click.echo(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB): "
                   + ", ".join(f"{k}={v}" for k, v in counts.items()))
    if spawn:
        subprocess.Popen([sys.executable, "-m", "rerun", str(out)])


def _view_rollouts(policy_dir: Path, out: Path | None, *, task, starts, bench_seed, seed, rig_path, timeout_factor,
                   every_frame, png) -> Path:
    try:
        rig = None
        if rig_path is not None:
            rig = load_rig(rig_path)
        rollouts, rig, objects = rollout_starts(policy_dir, task=task, starts=list(starts), bench_seed=bench_seed,
                                                seed=seed, rig=rig, timeout_factor=timeout_factor,
                                                every_frame=every_frame, log=click.echo)
        out = out or Path(f"rollout-{rollouts[0].task}.rrd")
        counts = write_rollouts_recording(rollouts, out, fps=FRAME_RATE, rig=rig, objects=objects,
                                          name=f"{rollouts[0].method}-{rollouts[0].task}")
        if png is not None:
            write_rollout_picture(rollouts, rig, png)
    except (DataError, FileNotFoundError) as exc:
        raise click.ClickException(str(exc)) from None
    wins = sum(r.result.success for r in rollouts)
    click.echo(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB): {wins}/{len(rollouts)} successes; "
               + ", ".join(f"{k}={v}" for k, v in counts.items()) + (f"; picture {png}" if png else ""))
    return out
