"""`cat-studio rerun TAKE.h5`: re-run a recorded take in sim under other assist modes, side by side.

The take's operator commands go into its sim scene and seed (`eval.rerun`) once per `--mode`;
the table shows the take as recorded and each re-run: peak fingertip force, deformed, lifted and
the scene's other outcomes (simulation ground truth). Each re-run is recorded beside the take in
`reruns/` (or `--out`), so `cat-studio replay` can play it. A real hand's take names no scene:
give `--task` (and `--object`) and read the result as a sim re-run. `--json` prints one JSON
object (the studio's Recordings panel reads it).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import tyro

from crp.episode import ASSIST_MODES, CRP_CURRENT, CRP_NO_CURRENT, RETARGETING
from eval.rerun import AS_RECORDED
from scenes import OBJECT_HELP, TASK_HELP

DEFAULT_MODES = (RETARGETING, CRP_NO_CURRENT, CRP_CURRENT)
MODE_HELP = f"modes to re-run under, each one of: {', '.join(map(repr, (AS_RECORDED, *ASSIST_MODES)))}"


@dataclass(frozen=True)
class Config:
    """Re-run a take in sim under other assist modes and compare the outcomes."""

    path: Annotated[Path, tyro.conf.Positional]
    """the take (.h5)"""
    mode: Annotated[tuple[str, ...], tyro.conf.arg(help=MODE_HELP)] = DEFAULT_MODES
    checkpoint: Path | None = None
    """checkpoint of 'CRP w/ current' (default: the studio's first for this hand)"""
    checkpoint_no_current: Path | None = None
    """checkpoint of 'CRP w/o current' (default: the studio's first for this hand)"""
    task: Annotated[str | None, tyro.conf.arg(help=TASK_HELP + "; only for a take without one")] = None
    object: Annotated[str | None, tyro.conf.arg(help=OBJECT_HELP)] = None
    out: Path | None = None
    """folder for the re-runs' episodes (default: reruns/ beside the take)"""
    no_record: bool = False
    """do not record the re-runs (no peak fingertip force then)"""
    json: bool = False
    """print one JSON object instead of a table"""

    def validate(self) -> None:
        from hands import argcheck as a
        from scenes import SCENES
        from scenes.objects import OBJECTS

        a.existing_file(self, "path", name="PATH")
        if not self.mode:
            raise a.ConfigError("--mode: expected at least one mode")
        a.one_of(self, "mode", (AS_RECORDED, *ASSIST_MODES))
        a.existing_file(self, "checkpoint")
        a.existing_file(self, "checkpoint_no_current")
        a.one_of(self, "task", SCENES)
        a.one_of(self, "object", OBJECTS)
        a.out_dir(self, "out")


def default_checkpoint(mode: str, hand: str) -> Path | None:
    """The studio's default checkpoint of a CRP mode for `hand` (wrist models first: a sim re-run)."""
    from app.studio import CHECKPOINT_DIR, find_checkpoints
    from hands.spec import get_hand

    found = find_checkpoints(CHECKPOINT_DIR, get_hand(hand), has_wrist=True).get(mode, [])
    return found[0] if found else None


def methods(cfg: Config, hand: str) -> list:
    from eval.rerun import Method, RerunError

    chosen = {CRP_CURRENT: cfg.checkpoint, CRP_NO_CURRENT: cfg.checkpoint_no_current}
    out = []
    for mode in cfg.mode:
        ckpt = ""
        if mode in chosen:
            path = chosen[mode] or default_checkpoint(mode, hand)
            if path is None:
                raise RerunError(f"--mode {mode!r}: no checkpoint given and none shipped for hand {hand}")
            ckpt = str(path)
        out.append(Method(mode, ckpt))
    return out


def result_dict(r) -> dict:
    return {
        "label": r.label,
        "rerun": r.rerun,
        "metrics": r.metrics,
        "peak_tip_force_n": r.peak_tip_force_n,
        "frames": r.frames,
        "lead_in_s": r.lead_in_s,
        "path": r.path,
    }


def main(cfg: Config) -> int:
    from eval.rerun import TakeRerun, comparison_table, markdown_table

    take = TakeRerun(cfg.path, task=cfg.task, object=cfg.object, out_dir=cfg.out)
    results = take.compare(methods(cfg, take.ep.meta.hand), record=not cfg.no_record)
    if cfg.json:
        doc = {
            "take": str(cfg.path),
            "note": take.note,
            "results": [result_dict(r) for r in results],
            "table": markdown_table(results),
            "table_by_outcome": markdown_table(results, by_outcome=True),
        }
        print(json.dumps(doc, default=str))
        return 0
    header, rows = comparison_table(results)
    widths = [max(len(h), *(len(row[i]) for row in rows)) for i, h in enumerate(header)]
    print(f"{cfg.path}: recorded vs re-run in sim (simulation ground truth)")
    if take.note:
        print(take.note)
    for row in [header, *rows]:
        print("  ".join(c.ljust(w) for c, w in zip(row, widths)))
    paths = [r.path for r in results[1:] if r.path]
    if paths:
        print(f"re-runs recorded in {Path(paths[0]).parent}")
    return 0
