"""`xdiff sim ...`: generate sample data and check the robot expert."""

from __future__ import annotations

import sys
from pathlib import Path

import click
import numpy as np
from tqdm import tqdm

from pipeline.sim.episodes import run_robot_expert
from pipeline.sim.generate import GenerateConfig, GenerationError, generate
from pipeline.sim.sample import SAMPLE_HUMAN_DEMOS, SAMPLE_ROBOT_DEMOS, SAMPLE_SEED, SAMPLE_TASKS, generate_sample
from pipeline.sim.scene import SimWorld
from pipeline.sim.tasks import get_task


def register(main: click.Group) -> None:
    main.add_command(sim)


@click.group()
def sim() -> None:
    """The simulated Panda world: sample data and ground truth."""


@sim.command("generate")
@click.option("--task", required=True, help="Task name, e.g. push_plate.")
@click.option("--robot-demos", type=int, default=5, show_default=True)
@click.option("--human-demos", type=int, default=100, show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="Output folder; writes OUT/raw (user format) and OUT/truth (ground truth).")
@click.option("--overwrite", is_flag=True, help="Replace this task's demos if OUT already holds some.")
@click.option("--workers", type=int, default=0, help="Worker processes (0 = CPU count).")
@click.option("--no-video", is_flag=True, help="Skip rendering videos and masks (keypoints only).")
def generate_command(task: str, robot_demos: int, human_demos: int, seed: int, out: Path, overwrite: bool,
                     workers: int, no_video: bool) -> None:
    """Generate TASK's robot (narrow distribution) and human (wide distribution) demos."""
    try:
        summary = generate(GenerateConfig(task=task, robot_demos=robot_demos, human_demos=human_demos, seed=seed,
                                          out=out, overwrite=overwrite, workers=workers,
                                          render_video=not no_video))
    except GenerationError as exc:
        raise click.ClickException(str(exc)) from exc
    except ValueError as exc:
        raise click.ClickException(str(exc)) from exc
    print_summary(summary)


def print_summary(summary) -> None:
    if summary.empty:
        click.echo("no demos generated")
        return
    humans = summary[summary.kind == "human"]
    click.echo(f"robot demos: {int((summary.kind == 'robot').sum())}   human demos: {len(humans)}   "
               f"frames: {int(summary.frames.sum())}")
    if len(humans):
        infeasible = 1.0 - humans.feasible.mean()
        click.echo(f"human infeasible by replay: {infeasible:.0%}")
        counts = humans.groupby(["strategy", "feasible"]).size().rename("demos").reset_index()
        click.echo(counts.to_string(index=False))
        reasons = humans.failure_reason.dropna().value_counts()
        if len(reasons):
            click.echo("failure reasons: " + ", ".join(f"{k}={v}" for k, v in reasons.items()))


@sim.command("sample")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=Path("data"), show_default=True)
@click.option("--workers", type=int, default=0, help="Worker processes (0 = CPU count).")
def sample_command(out: Path, workers: int) -> None:
    """Generate the built-in sample data set (fixed seed and size) unless it is already there."""
    click.echo(f"sample data: tasks={','.join(SAMPLE_TASKS)} robot_demos={SAMPLE_ROBOT_DEMOS} "
               f"human_demos={SAMPLE_HUMAN_DEMOS} seed={SAMPLE_SEED} -> {out}")
    summary = generate_sample(out, workers=workers)
    if summary.empty:
        click.echo("sample data already complete")
    for task, part in (summary.groupby("task") if not summary.empty else []):
        click.echo(f"--- {task}")
        print_summary(part)


@sim.command("expert-check")
@click.option("--task", required=True)
@click.option("--episodes", type=int, default=50, show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--distribution", type=click.Choice(["wide", "narrow"]), default="wide", show_default=True)
def expert_check(task: str, episodes: int, seed: int, distribution: str) -> None:
    """Run the scripted expert on seeded initial states; the last line is success_rate=X."""
    if episodes <= 0:
        raise click.ClickException(f"--episodes must be positive (got {episodes})")
    try:
        world = SimWorld(get_task(task))
    except ValueError as exc:
        raise click.ClickException(str(exc)) from exc
    successes = 0
    for ep in tqdm(range(episodes), desc=f"expert {task}", unit="ep", file=sys.stderr):
        rng = np.random.default_rng([seed, ep])
        state = world.task.sample_state(rng, distribution)
        successes += int(run_robot_expert(world, state, rng).success)
    click.echo(f"task={task} episodes={episodes} successes={successes}")
    click.echo(f"success_rate={successes / episodes:.2f}")
