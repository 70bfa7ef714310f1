"""`xdiff bench paper`: the paper comparison (pipeline/eval, docs/evaluation.md)."""

from __future__ import annotations

import json
import shlex
import sys
from pathlib import Path

import click

from pipeline.eval.bench import BenchConfig, run_paper_bench
from pipeline.eval.curves import run_learning_curves, write_curve_report
from pipeline.eval.report import write_report


def _csv(value: str | None) -> list[str] | None:
    return [v.strip() for v in value.split(",") if v.strip()] if value else None


BENCH_VERSION_OPTION = click.option(
    "--bench-version", type=click.Choice(["4", "5"]), default="4", show_default=True, callback=lambda c, p, v: int(v),
    help="4: the v4 bench (results: docs/history/v4/); 5: docs/evaluation.md 'Bench v5' (v5 human demos, gripper "
         "hysteresis, measured finger width, expert-replay calibration, test seed 300506280; data under CACHE/v5)")


@click.command("paper")
@click.option("--tasks", default=None, help="comma-separated tasks (default: every implemented paper task)")
@click.option("--methods", default=None, help="comma-separated methods (default: all seven)")
@click.option("--seeds", default=3, show_default=True, type=int, help="training seeds 0..N-1")
@click.option("--method-seeds", default=None, metavar="METHOD=N,...",
              help="fewer seeds for some methods, e.g. pointpolicy=1,demodiffusion=1 (others get --seeds)")
@click.option("--rollouts", default=50, show_default=True, type=int, help="rollouts per task, method and seed")
@click.option("--robot-demos", default=5, show_default=True, type=int)
@click.option("--human-demos", default=100, show_default=True, type=int)
@click.option("--preset", default="paper", show_default=True, help="pipeline.config preset")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
              help="dotted config override, JSON value: --set policy.num_steps=16000 --set policy.kstar_sampling='\"masked\"'")
@click.option("--split", type=click.Choice(["dev", "test"]), default="dev", show_default=True,
              help="evaluation starts: dev (every choice is made here) or the held-out test starts (final report)")
@click.option("--calibration/--no-calibration", default=True, show_default=True,
              help="expert ceiling, robot-only on its narrow starts, oracle on wide robot demos")
@click.option("--track-smooth-window", default=None, type=int,
              help="Motion Tracks: actions over which a plan's lifted gripper points are smoothed (default: "
                   "RolloutConfig's; 1 lifts each action alone)")
@click.option("--workers", default=0, type=int, help="sim generation processes (0: up to 4)")
@click.option("--jobs", default=1, show_default=True, type=int,
              help="(task, method, seed) jobs trained and evaluated in parallel processes")
@click.option("--threads", default=1, show_default=True, type=int, help="torch threads")
@click.option("--cache", "cache_dir", default="data/bench", show_default=True,
              help="data, policies and per-(task, method, seed) results; a rerun resumes from it")
@click.option("--ledger", "ledger_dir", default="docs/bench", show_default=True,
              help="committed per-job outcomes and summaries (small JSON); a rerun on a fresh clone resumes from "
                   "them; '' to switch off")
@click.option("--out", "out_dir", default="docs", show_default=True, help="where results.md/.json/.png go")
@click.option("--notes", default=None, type=click.Path(exists=True, dir_okay=False),
              help="markdown file appended to results.md as its analysis section")
@BENCH_VERSION_OPTION
def paper_command(tasks, methods, seeds, method_seeds, rollouts, robot_demos, human_demos, preset, overrides, split,
                  calibration, track_smooth_window, workers, jobs, threads, cache_dir, ledger_dir, out_dir,
                  notes, bench_version) -> None:
    """Train and evaluate every method on every task; write docs/results.md, .json and figures."""
    cfg = BenchConfig(seeds=seeds, method_seeds=parse_method_seeds(method_seeds), rollouts=rollouts,
                      robot_demos=robot_demos, human_demos=human_demos, workers=workers, jobs=jobs,
                      num_threads=threads, cache_dir=cache_dir, ledger_dir=ledger_dir, preset=preset,
                      overrides=parse_overrides(overrides), split=split, calibration=calibration,
                      bench_version=bench_version)
    if track_smooth_window is not None:
        cfg.track_smooth_window = int(track_smooth_window)
    if tasks:
        cfg.tasks = _csv(tasks)
    if methods:
        cfg.methods = _csv(methods)
    command = "xdiff " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    results = run_paper_bench(cfg, command=command, log=lambda m: click.echo(m, err=True))
    paths = write_report(results, out_dir, notes=Path(notes).read_text() if notes else "")
    click.echo(f"wrote {paths['md']} and {paths['json']}")
    click.echo(f"wall_seconds={results['wall_seconds']:.0f}")


def parse_method_seeds(value: str | None) -> dict[str, int]:
    """"pointpolicy=1,demodiffusion=1" -> {"pointpolicy": 1, "demodiffusion": 1}."""
    out = {}
    for pair in _csv(value) or []:
        method, _, n = pair.partition("=")
        if not n.strip().isdigit() or int(n) < 1:
            raise click.BadParameter(f"expected METHOD=N with N >= 1, got {pair!r}", param_hint="--method-seeds")
        out[method.strip()] = int(n)
    return out


def parse_overrides(pairs) -> dict:
    """KEY=VALUE pairs -> {KEY: value}; the value is JSON where it parses (numbers, lists), else a string."""
    out = {}
    for pair in pairs:
        if "=" not in pair:
            raise click.BadParameter(f"expected KEY=VALUE, got {pair!r}", param_hint="--set")
        key, value = pair.split("=", 1)
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


@click.command("curve")
@click.option("--tasks", required=True, help="comma-separated tasks")
@click.option("--methods", required=True, help="comma-separated methods that train a policy")
@click.option("--steps", default="1500,3000,4500", show_default=True,
              help="snapshot steps below the preset's budget (the budget itself is always the last point)")
@click.option("--seeds", default=1, show_default=True, type=int, help="training seeds 0..N-1")
@click.option("--rollouts", default=40, show_default=True, type=int, help="dev rollouts per snapshot")
@click.option("--preset", default="paper", show_default=True, help="pipeline.config preset")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE", help="dotted config override (JSON value)")
@click.option("--workers", default=0, type=int, help="sim generation processes (0: up to 4)")
@click.option("--jobs", default=1, show_default=True, type=int, help="curves trained in parallel processes")
@click.option("--cache", "cache_dir", default="data/bench", show_default=True)
@click.option("--ledger", "ledger_dir", default="docs/bench", show_default=True)
@click.option("--out", "out_dir", default="docs/dev", show_default=True, help="where curves.md/.json/.png go")
@BENCH_VERSION_OPTION
def curve_command(tasks, methods, steps, seeds, rollouts, preset, overrides, workers, jobs, cache_dir, ledger_dir,
                  out_dir, bench_version) -> None:
    """Learning curves on the dev starts: one training run per (task, method, seed) with EMA snapshots, each
    snapshot rolled out from the same dev starts as the bench (never the test starts)."""
    cfg = BenchConfig(tasks=_csv(tasks), methods=_csv(methods), seeds=seeds, rollouts=rollouts, preset=preset,
                      overrides=parse_overrides(overrides), workers=workers, jobs=jobs, cache_dir=cache_dir,
                      ledger_dir=ledger_dir, split="dev", bench_version=bench_version)
    command = "xdiff " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    results = run_learning_curves(cfg, [int(s) for s in _csv(steps)], log=lambda m: click.echo(m, err=True))
    paths = write_curve_report(results, out_dir, command=command)
    click.echo(f"wrote {paths['md']}")


def register(main: click.Group) -> None:
    main.commands["bench"].add_command(paper_command)
    main.commands["bench"].add_command(curve_command)
