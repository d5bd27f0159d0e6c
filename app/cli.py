"""`cat-studio` command line: one subcommand per entry point.

Each subcommand lives in its own module, which exposes a frozen dataclass
`Config` (parsed by tyro) and `main(cfg) -> int | None`. Only the chosen
module is imported, so `cat-studio --help` stays fast and a command that
needs no torch never imports it.

Bad input never ends in a traceback. Exit status 2: tyro refuses what does
not parse (a box naming the flag), then `hands.argcheck.validate_config`
checks every field (no NaN or infinity anywhere, then the Config's own
`validate()`: ranges, ports, paths, names) before the command does anything,
and a refusal is one line, `cat-studio CMD: --flag VALUE: expected ...`.
Exit status 1: a project error (`CatStudioError`) raised while the command
runs, also printed as one line. Anything else is a bug and keeps its
traceback. A command module added later gets the same treatment through
COMMANDS: the finite-float check always, its `validate()` if it defines one.
"""

from __future__ import annotations

import importlib
import sys

# name -> (module, one-line description)
COMMANDS: dict[str, tuple[str, str]] = {
    "studio": ("app.studio", "serve the browser teleoperation studio (prints the URL to open)"),
    "calibrate": ("eval.calibrate", "current+position -> fingertip force regression (paper Fig. 3)"),
    "collect": ("eval.collect", "record scripted demonstrations in sim to HDF5"),
    "inspect": ("app.inspect_cmd", "validate and summarise a folder of episodes"),
    "export": ("crp.export", "write a folder of episodes as a LeRobotDataset v3.0"),
    "replay": ("app.replay_cmd", "open a recorded take in the studio and play it back"),
    "rerun": ("app.rerun_cmd", "re-run a recorded take in sim under other assist modes, side by side"),
    "recover": ("app.recover_cmd", "recover or discard the takes a crash left unfinished in a folder"),
    "train": ("crp.train", "train a CRP model on recorded episodes"),
    "average": ("crp.average", "average the weights of saved epochs of one training run"),
    "select": ("eval.grasp_select", "choose a teleop grasp checkpoint by closed-loop rollouts"),
    "eval": ("eval.runner", "reproduce the paper's experiments in sim and write a report"),
    "emulate": ("hands.emulators.cli", "run a LEAP (Dynamixel) or Dex3 (DDS) hardware emulator"),
    "keypoints": ("teleop.keypoint_client", "stream hand keypoints to the studio over WebSocket"),
}


def _usage() -> str:
    width = max(map(len, COMMANDS))
    lines = ["usage: cat-studio COMMAND [--help] [OPTIONS]", "", "commands:"]
    lines += [f"  {name:<{width}}  {desc}" for name, (_, desc) in COMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    import tyro

    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"cat-studio: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    from hands.argcheck import ConfigError, validate_config
    from hands.errors import CatStudioError

    module = importlib.import_module(COMMANDS[name][0])
    try:
        cfg = tyro.cli(module.Config, args=rest, prog=f"cat-studio {name}", description=COMMANDS[name][1])
    except SystemExit as exc:  # --help (0) or tyro's refusal, already printed (2)
        return exc.code if isinstance(exc.code, int) else 2
    try:
        validate_config(cfg)
    except ConfigError as exc:
        print(f"cat-studio {name}: {_one_line(exc)}", file=sys.stderr)
        return 2
    try:
        result = module.main(cfg)
    except CatStudioError as exc:
        print(f"cat-studio {name}: {_one_line(exc)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"cat-studio {name}: interrupted", file=sys.stderr)
        return 130
    return int(result or 0)


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


if __name__ == "__main__":
    sys.exit(main())
