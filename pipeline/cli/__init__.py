"""`xdiff` command line. Each command module registers its own commands via `register(main)`."""

from __future__ import annotations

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


from pipeline.cli import (bench_commands, geometry_commands, interop_commands, segmentation_commands,  # noqa: E402
                          serve_commands, sim_commands, train_commands)

for _module in (sim_commands, geometry_commands, segmentation_commands, bench_commands, interop_commands,
                serve_commands, train_commands):
    _module.register(main)
