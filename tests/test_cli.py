"""The `cat-studio` dispatcher: subcommands, help, unknown commands, and how it reports bad input
(exit status 2 and one line at parse time, 1 and one line for a project error while running)."""

import subprocess
import sys

import pytest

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


def _fake_command(monkeypatch, main, validate=None):
    """Register a command module the way another engineer's would be: a Config and a main."""
    import types
    from dataclasses import dataclass

    @dataclass(frozen=True)
    class Config:
        rate: float = 1.0
        name: str = "x"

    if validate is not None:
        Config.validate = validate
    module = types.ModuleType("fake_command")
    module.Config, module.main = Config, main
    monkeypatch.setitem(sys.modules, "fake_command", module)
    monkeypatch.setitem(cli.COMMANDS, "fake", ("fake_command", "a command added later"))


def test_a_command_without_validate_still_refuses_non_finite_numbers(monkeypatch, capsys):
    ran = []
    _fake_command(monkeypatch, lambda cfg: ran.append(cfg))
    for bad in ("nan", "inf", "-inf"):
        assert cli.main(["fake", "--rate", bad]) == 2
        assert capsys.readouterr().err.strip() == f"cat-studio fake: --rate {bad}: expected a finite number"
    assert cli.main(["fake", "--rate", "2.5"]) == 0 and ran[-1].rate == 2.5


def test_validate_runs_before_the_command_and_its_refusal_is_one_line(monkeypatch, capsys):
    from hands.argcheck import ConfigError

    def validate(cfg):
        if cfg.name != "x":
            raise ConfigError(f"--name {cfg.name!r}: expected 'x'\n(really)")

    ran = []
    _fake_command(monkeypatch, lambda cfg: ran.append(cfg), validate)
    assert cli.main(["fake", "--name", "y"]) == 2 and not ran
    assert capsys.readouterr().err == "cat-studio fake: --name 'y': expected 'x' (really)\n"


def test_a_project_error_while_running_is_one_line_and_exit_status_1(monkeypatch, capsys):
    from hands.errors import CatStudioError

    def main(cfg):
        raise CatStudioError("the hand went away")

    _fake_command(monkeypatch, main)
    assert cli.main(["fake"]) == 1
    assert capsys.readouterr().err == "cat-studio fake: the hand went away\n"


def test_a_bug_keeps_its_traceback(monkeypatch):
    def main(cfg):
        raise ZeroDivisionError("a bug, not bad input")

    _fake_command(monkeypatch, main)
    with pytest.raises(ZeroDivisionError):
        cli.main(["fake"])


def test_help_and_parse_errors_return_instead_of_exiting(capsys):
    assert cli.main(["collect", "--help"]) == 0
    assert "--episodes" in capsys.readouterr().out
    assert cli.main(["collect", "--episodes", "many"]) == 2


def test_the_listed_commands_validate_their_configs():
    import importlib

    for name in ("studio", "calibrate", "collect", "inspect", "train", "eval", "emulate", "keypoints"):
        config = importlib.import_module(cli.COMMANDS[name][0]).Config
        assert callable(getattr(config, "validate", None)), f"{name}: Config has no validate()"


def test_a_busy_http_port_is_an_error_and_port_zero_is_not(capsys):
    import socket

    from app.studio import Config
    from hands.argcheck import ConfigError

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(ConfigError, match=rf"--http-port {port}: port {port} on 127.0.0.1 is in use"):
            Config(http_port=port, rerun="off").validate()
        Config(http_port=0, rerun="off").validate()  # any free port: nothing to check


@pytest.mark.parametrize("command", ["studio", "collect"])
def test_help_lists_the_valid_tasks_and_objects(command, capsys):
    from scenes import SCENES
    from scenes.objects import OBJECTS

    assert cli.main([command, "--help"]) == 0
    text = " ".join(capsys.readouterr().out.replace("│", " ").split())  # tyro wraps in a box
    assert "sim task scene, one of: " + ", ".join(SCENES) in text
    assert "one of: " + ", ".join(OBJECTS) in text


def test_the_studio_says_it_serves_and_prints_its_url_and_the_rerun_ports():
    from types import SimpleNamespace

    from app.studio import Config, ready_lines

    tel = SimpleNamespace(url="http://127.0.0.1:9090/?url=rerun%2Bhttp", viewer_port=9090)
    studio = SimpleNamespace(
        spec=SimpleNamespace(display_name="LEAP Hand"),
        url="http://127.0.0.1:8080/?token=abc",
        token="abc",
        telemetry=tel,
        keypoint_url=None,
    )
    lines = ready_lines(studio, Config(), opened=False)
    assert lines[0] == "CAT Studio (LEAP Hand, backend sim, 30 Hz) is serving."
    assert lines[1] == "Open this URL in a browser:" and "    http://127.0.0.1:8080/?token=abc" in lines
    rerun = next(x for x in lines if x.startswith("Rerun web viewer"))
    assert "127.0.0.1:9090" in rerun and "gRPC server on 127.0.0.1:9876" in rerun and tel.url in rerun
    assert lines[-1].startswith("Ctrl-C stops the studio")
    assert ready_lines(studio, Config(), opened=True)[1] == "Open this URL in a browser (opening it now):"


def test_pyproject_uses_the_spdx_license_string_and_a_setuptools_that_reads_it():
    tomllib = pytest.importorskip("tomllib")  # Python 3.11+
    from pathlib import Path

    data = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())
    assert data["project"]["license"] == "MIT"  # the table form ({text = ...}) is deprecated
    assert "setuptools>=77" in data["build-system"]["requires"]  # the first that takes the string
