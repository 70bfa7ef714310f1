"""`xdiff eval geometry` and `xdiff geometry calibrate`."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import click

from pipeline.geometry.calibration import CalibrationConfig, calibrate_and_write
from pipeline.geometry.geometry_eval import GeometryConfig, evaluate_geometry


def register(main: click.Group) -> None:
    eval_group = main.commands["eval"]

    @eval_group.command("geometry")
    @click.option("--raw", "raw", type=click.Path(exists=True, file_okay=False, path_type=Path), required=True)
    @click.option("--truth", "truth", type=click.Path(exists=True, file_okay=False, path_type=Path), required=True)
    @click.option("--out", "out", type=click.Path(file_okay=False, path_type=Path), default=None,
                  help="Also write the stage outputs (rig.json, keypoints, 3D points, trajectories) here.")
    @click.option("--no-feasibility", is_flag=True, help="Skip the MuJoCo feasibility replay.")
    def eval_geometry(raw: Path, truth: Path, out: Path | None, no_feasibility: bool) -> None:
        """Run the geometry front end on generated data and score it against the ground truth."""
        config = replace(GeometryConfig(), run_feasibility=not no_feasibility)
        report = evaluate_geometry(raw, truth, config, out=out)
        for line in report.lines():
            click.echo(line)
        raise SystemExit(0 if report.ok else 1)

    @main.group("geometry")
    def geometry_group() -> None:
        """Geometry front end: calibration, triangulation, retargeting."""

    @geometry_group.command("calibrate")
    @click.option("--raw", "raw", type=click.Path(exists=True, file_okay=False, path_type=Path), required=True)
    @click.option("--session", required=True)
    @click.option("--out", "out", type=click.Path(dir_okay=False, path_type=Path), required=True)
    def calibrate(raw: Path, session: str, out: Path) -> None:
        """Calibrate one session and write its rig JSON."""
        result = calibrate_and_write(raw, session, out, CalibrationConfig(show_progress=True))
        for name, cam in result.rig.cameras.items():
            click.echo(f"{name}: rms_px={cam.rms_px:.3f} num_boards={cam.num_boards} "
                       f"joint_rms={result.joint_refinement.get(name)}")
