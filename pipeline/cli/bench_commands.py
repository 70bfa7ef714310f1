"""`xdiff bench paper`: the paper comparison (pipeline/eval, docs/evaluation.md)."""

from __future__ import annotations

import shlex
import sys

import click


def _csv(value: str | None) -> list[str] | None:
    return [v.strip() for v in value.split(",") if v.strip()] if value else None


@click.command("paper")
@click.option("--tasks", default=None, help="comma-separated tasks (default: every implemented paper task)")
@click.option("--methods", default=None, help="comma-separated methods (default: all seven)")
@click.option("--seeds", default=3, show_default=True, type=int, help="training seeds 0..N-1")
@click.option("--rollouts", default=50, show_default=True, type=int, help="rollouts per task, method and seed")
@click.option("--robot-demos", default=5, show_default=True, type=int)
@click.option("--human-demos", default=100, show_default=True, type=int)
@click.option("--steps", "train_steps", default=None, type=int, help="policy training steps (default: BenchConfig)")
@click.option("--classifier-steps", default=None, type=int, help="classifier steps (default: BenchConfig)")
@click.option("--batch-size", default=None, type=int)
@click.option("--lr", default=None, type=float, help="policy peak learning rate (default: BenchConfig)")
@click.option("--down-dims", default=None, help="U-Net widths, e.g. 64,128,256")
@click.option("--kstar-sampling", type=click.Choice(["valid_pairs", "masked"]), default=None,
              help="xdiffusion batches: only (chunk, k >= k*) pairs, or uniform draws masked (default: BenchConfig)")
@click.option("--workers", default=0, type=int, help="sim generation processes (0: up to 4)")
@click.option("--jobs", default=1, show_default=True, type=int,
              help="(task, method, seed) jobs trained and evaluated in parallel processes")
@click.option("--threads", default=1, show_default=True, type=int, help="torch threads")
@click.option("--cache", "cache_dir", default="data/bench", show_default=True,
              help="data, policies and per-(task, method, seed) results; a rerun resumes from it")
@click.option("--out", "out_dir", default="docs", show_default=True, help="where results.md/.json/.png go")
@click.option("--notes", default=None, type=click.Path(exists=True, dir_okay=False),
              help="markdown file appended to results.md as its analysis section")
def paper_command(tasks, methods, seeds, rollouts, robot_demos, human_demos, train_steps, classifier_steps,
                  batch_size, lr, down_dims, kstar_sampling, workers, jobs, threads, cache_dir, out_dir, notes) -> None:
    """Train and evaluate every method on every task; write docs/results.md, .json and figures."""
    from pathlib import Path

    from pipeline.eval.bench import BenchConfig, run_paper_bench
    from pipeline.eval.report import write_report

    cfg = BenchConfig(seeds=seeds, rollouts=rollouts, robot_demos=robot_demos, human_demos=human_demos,
                      workers=workers, jobs=jobs, num_threads=threads, cache_dir=cache_dir)
    if tasks:
        cfg.tasks = _csv(tasks)
    if methods:
        cfg.methods = _csv(methods)
    if train_steps is not None:
        cfg.train_steps = train_steps
    if classifier_steps is not None:
        cfg.classifier_steps = classifier_steps
    if batch_size is not None:
        cfg.batch_size = batch_size
    if lr is not None:
        cfg.lr = lr
    if kstar_sampling:
        cfg.kstar_sampling = kstar_sampling
    if down_dims:
        cfg.down_dims = [int(v) for v in _csv(down_dims)]
    command = "xdiff " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    results = run_paper_bench(cfg, command=command, log=lambda m: click.echo(m, err=True))
    paths = write_report(results, out_dir, notes=Path(notes).read_text() if notes else "")
    click.echo(f"wrote {paths['md']} and {paths['json']}")
    click.echo(f"wall_seconds={results['wall_seconds']:.0f}")


def register(main: click.Group) -> None:
    main.commands["bench"].add_command(paper_command)
