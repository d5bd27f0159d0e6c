"""`cat-studio replay TAKE.h5`: open the studio on a recorded take and play it back.

The studio starts on the take's hand, task, object and seed (a sim take) with its folder as the
recording folder, and opens the take in the Recordings panel: Play/Pause, the playhead, the live
plots following it, and "Re-run in sim" under another assist mode. A real hand's take opens in a
sim studio of that hand (`--task`, default grasp): the playback draws the hand only, and a re-run
runs in that scene. Everything else is the studio's (`cat-studio studio --help`); Rerun is off
unless asked for.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro

from scenes import OBJECT_HELP, TASK_HELP


@dataclass(frozen=True)
class Config:
    """Open a recorded take in the studio and play it back."""

    path: Annotated[Path, tyro.conf.Positional]
    """the take (.h5)"""
    task: Annotated[str, tyro.conf.arg(help=TASK_HELP + "; for a take without one")] = "grasp"
    object: Annotated[str | None, tyro.conf.arg(help=OBJECT_HELP)] = None
    host: str = "127.0.0.1"
    """bind address of the UI; anything but loopback needs --allow-remote"""
    allow_remote: bool = False
    http_port: int = 8080
    rerun: Literal["serve", "spawn", "off"] = "off"
    """Rerun telemetry of the live loop (not needed to replay)"""
    open_browser: bool = True
    checkpoints: Path | None = None
    """folder searched for CRP checkpoints (default: the shipped ones)"""

    def validate(self) -> None:
        from hands import argcheck as a

        a.existing_file(self, "path", name="PATH")
        a.existing_dir(self, "checkpoints")


def studio_config(cfg: Config):
    """The studio's Config for this take (its hand, scene and folder), validated as `studio` would."""
    from app.studio import CHECKPOINT_DIR
    from app.studio import Config as StudioConfig
    from crp.episode import read_meta
    from eval.rerun import RERUN_DIR
    from hands.argcheck import validate_config

    meta = read_meta(cfg.path)
    hand, _, side = meta.hand.partition("_")
    folder = cfg.path.resolve().parent
    if folder.name == RERUN_DIR:
        folder = folder.parent
    scene = (
        {"task": meta.task, "object": meta.object or None}
        if meta.task
        else {"task": cfg.task, "object": cfg.object}
    )
    out = StudioConfig(
        hand=hand,
        side=side or "left",
        **scene,
        seed=meta.seed,
        out=folder,
        replay=cfg.path.resolve(),
        host=cfg.host,
        allow_remote=cfg.allow_remote,
        http_port=cfg.http_port,
        rerun=cfg.rerun,
        open_browser=cfg.open_browser,
        checkpoints=cfg.checkpoints or CHECKPOINT_DIR,
    )
    validate_config(out)
    return out


def main(cfg: Config) -> int:
    from app import studio

    return studio.main(studio_config(cfg))
