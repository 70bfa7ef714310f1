"""`xdiff train`: train one method's policy on one task from the output store, on 1..N processes (torchrun)."""

from __future__ import annotations

import os

import click

from pipeline.cli.bench_commands import parse_overrides
from pipeline.config import load_config
from pipeline.io.store import OutputStore
from pipeline.learning.distributed import train_method_from_store


@click.command("train")
@click.option("--method", required=True, help="a method of the method table (pipeline.learning.methods)")
@click.option("--task", required=True, help="task partition whose training_chunks are in the store")
@click.option("--nproc", default=1, show_default=True, type=int,
              help="training processes on this machine (torchrun + DistributedDataParallel; 1: in this process)")
@click.option("--outputs", default=None, help="output store root (default: $XDIFF_OUTPUTS_ROOT or data/outputs)")
@click.option("--preset", default="main_job", show_default=True, help="pipeline.config preset")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE", help="dotted config override, JSON value")
@click.option("--seed", default=None, type=int, help="training seed (default: the preset's)")
@click.option("--out", "out_dir", default=None,
              help="policy folder (default: <outputs>/cli/policy_<method>/<task>, never the asset's own folder)")
def train_command(method, task, nproc, outputs, preset, overrides, seed, out_dir) -> None:
    """Train a policy from the stored fan-in (training_chunks, kstar_annotations) of one task."""
    root = outputs or os.environ.get("XDIFF_OUTPUTS_ROOT", "data/outputs")
    cfg = load_config(preset, parse_overrides(overrides))
    store = OutputStore(root)
    result = train_method_from_store(store, cfg, method, task, nproc=nproc, seed=seed)
    folder = out_dir or store.folder(f"cli/policy_{method}", task)
    result.policy.save(folder)
    losses = [v[-1] for v in result.losses.values()]
    click.echo(f"nproc={nproc} steps={result.steps} final_loss={sum(losses) / len(losses):.5f} "
               f"step_s={sum(result.step_seconds) / max(len(result.step_seconds), 1):.4f}")
    click.echo(f"policy={folder}")


def register(main) -> None:
    main.add_command(train_command)
