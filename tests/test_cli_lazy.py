"""`xdiff`: commands load lazily, and the help `xdiff --help` prints without loading them is their own."""

import subprocess
import sys

import click
from click.testing import CliRunner

from pipeline.cli import LAZY_COMMANDS, main


def test_the_help_lists_every_command_without_importing_the_pipeline():
    code = ("import sys; from click.testing import CliRunner; from pipeline.cli import main; "
            "out = CliRunner().invoke(main, ['--help']).output; "
            "print(sorted(m for m in ('torch', 'mujoco', 'cv2', 'pipeline.learning') if m in sys.modules)); "
            "print(out)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    loaded, help_text = out.split("\n", 1)
    assert loaded == "[]"
    for name in LAZY_COMMANDS:
        assert f"  {name} " in help_text


def test_the_static_table_is_what_the_command_modules_register():
    main.load_all()
    ctx = click.Context(main)
    registered = set(click.Group.list_commands(main, ctx))
    assert registered == set(LAZY_COMMANDS)
    for name, (_, short_help) in LAZY_COMMANDS.items():
        assert main.commands[name].get_short_help_str(limit=150) == short_help, name


def test_a_subcommand_runs_through_the_lazy_group():
    result = CliRunner().invoke(main, ["sim", "--help"])
    assert result.exit_code == 0 and "generate" in result.output
