"""The `pcnl-twin` command: its subcommand registry and the shared progress bar."""

from __future__ import annotations

import importlib
import io
import subprocess
import sys

import pytest

from twin.cli import SUBCOMMANDS, main
from twin.cli.progress import ProgressBar


@pytest.mark.parametrize("name", sorted(SUBCOMMANDS))
def test_every_registered_subcommand_module_gives_add_arguments_and_run(name):
    module = importlib.import_module(SUBCOMMANDS[name][0])
    assert callable(module.add_arguments) and callable(module.run)


@pytest.mark.parametrize("argv", [["--help"], ["twin-node", "--help"], ["rehearse", "--help"]])
def test_help_exits_zero_and_describes_the_command(argv, capsys):
    with pytest.raises(SystemExit) as stop:
        main(argv)
    assert stop.value.code == 0
    assert "usage: pcnl-twin" in capsys.readouterr().out


def test_an_unknown_subcommand_is_refused_with_usage(capsys):
    with pytest.raises(SystemExit) as stop:
        main(["no-such-command"])
    assert stop.value.code == 2
    assert "invalid choice" in capsys.readouterr().err


def test_python_dash_m_twin_cli_runs_the_command():
    done = subprocess.run([sys.executable, "-m", "twin.cli", "--help"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and "twin-node" in done.stdout


def test_progress_bar_reaches_100_percent_and_closes_its_line():
    buf = io.StringIO()
    bar = ProgressBar("workspace", unit="point", stream=buf)
    for done in range(11):
        bar(done, 10)
    text = buf.getvalue()
    assert "100%" in text and "10/10" in text and text.endswith("\n")


def test_progress_bar_draws_nothing_until_called():
    buf = io.StringIO()
    with ProgressBar("baking", stream=buf):
        pass
    assert buf.getvalue() == ""
