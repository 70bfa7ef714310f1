"""`xdiff` command line. Each command module registers its own commands via `register(main)`.

The command modules import the whole pipeline (torch, MuJoCo, OpenCV: about 10 s), so they are loaded only for the
command that is run: click's lazily loaded subcommands (a group whose `get_command` imports the module that
registers a name). `xdiff --help` lists every command from the table below without importing any of them; a test
keeps its help lines equal to the commands' own.
"""

from __future__ import annotations

import importlib

import click

# top-level command -> (the command modules that register it or its subcommands, its one-line help)
LAZY_COMMANDS: dict[str, tuple[tuple[str, ...], str]] = {
    "bench": (("bench_commands",), "Benchmarks and the paper comparison."),
    "eval": (("geometry_commands", "segmentation_commands"),
             "Check pipeline stages against the simulator's ground truth."),
    "export": (("interop_commands",), "Export pipeline data to other tools' formats."),
    "geometry": (("geometry_commands",), "Geometry front end: calibration, triangulation, retargeting."),
    "import": (("interop_commands",), "Import other tools' datasets into the raw format (docs/data-format.md)."),
    "perception": (("segmentation_commands",), "Segmentation and embodiment-agnostic observations."),
    "serve": (("serve_commands",),
              "Serve POLICY for the cameras of RIG: images + robot state in, action chunks out (msgpack-numpy)."),
    "sim": (("sim_commands",), "The simulated Panda world: sample data and ground truth."),
    "train": (("train_commands",),
              "Train a policy from the stored fan-in (training_chunks, kstar_annotations) of one task."),
    "view": (("interop_commands",), "Write a Rerun recording of DEMO (cameras, keypoints, 3D hand, TCP path, "
                                    "gripper, objects, k*), or with --rollout POLICY_DIR of simulated rollouts..."),
}


class LazyGroup(click.Group):
    """A click group that imports a command's module when the command is looked up, not at start-up."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._loaded: set[str] = set()

    def load(self, name: str) -> None:
        for module in LAZY_COMMANDS.get(name, ((), ""))[0]:
            if module not in self._loaded:
                self._loaded.add(module)
                importlib.import_module(f"pipeline.cli.{module}").register(self)

    def load_all(self) -> None:
        for name in LAZY_COMMANDS:
            self.load(name)

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(set(super().list_commands(ctx)) | set(LAZY_COMMANDS))

    def get_command(self, ctx: click.Context, name: str):
        self.load(name)
        return super().get_command(ctx, name)

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        rows = [(name, LAZY_COMMANDS[name][1]) for name in self.list_commands(ctx)]
        with formatter.section("Commands"):
            formatter.write_dl(rows)


@click.group(cls=LazyGroup)
def main() -> None:
    """X-Diffusion pipeline tools."""


@main.group("eval")
def eval_group() -> None:
    """Check pipeline stages against the simulator's ground truth."""


@main.group("bench")
def bench_group() -> None:
    """Benchmarks and the paper comparison."""
