"""`xdiff` command line. Each sub-module registers its own commands via `register(main)`."""

from __future__ import annotations

import importlib

import click


@click.group()
def main() -> None:
    """X-Diffusion pipeline tools."""


@main.group("eval")
def eval_group() -> None:
    """Check pipeline stages against the simulator's ground truth."""


@main.group("bench")
def bench_group() -> None:
    """Benchmarks and the paper comparison."""


# Command modules, each owned by one stage. Missing modules are simply not registered.
_COMMAND_MODULES = [
    "pipeline.cli.sim_commands",
    "pipeline.cli.demo_command",
    "pipeline.cli.geometry_commands",
    "pipeline.cli.learning_commands",
    "pipeline.cli.segmentation_commands",
    "pipeline.cli.bench_commands",
]

for _name in _COMMAND_MODULES:
    try:
        _module = importlib.import_module(_name)
    except ModuleNotFoundError as exc:
        if exc.name != _name:
            raise
        continue
    _module.register(main)
