"""The `cat-studio` dispatcher: subcommands, help, unknown commands."""

import subprocess
import sys

from app import cli


def test_help_lists_every_command(capsys):
    assert cli.main(["--help"]) == 0
    out = capsys.readouterr().out
    for name in cli.COMMANDS:
        assert name in out


def test_unknown_command_is_an_error(capsys):
    assert cli.main(["frobnicate"]) == 2
    assert "unknown command 'frobnicate'" in capsys.readouterr().err


def test_every_command_module_has_config_and_main():
    import importlib

    for name, (module_name, _) in cli.COMMANDS.items():
        module = importlib.import_module(module_name)
        assert hasattr(module, "Config"), f"{module_name} ({name}) lacks Config"
        assert callable(module.main), f"{module_name} ({name}) lacks main"


def test_console_script_help_runs_fast_path():
    out = subprocess.run(
        [sys.executable, "-m", "app.cli", "--help"], capture_output=True, text=True, check=True
    ).stdout
    assert "calibrate" in out
