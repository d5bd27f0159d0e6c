"""`cat-studio inspect PATH [--json]`: validate every episode file and summarise the dataset.

Looks at `*.h5` under PATH (a folder, recursively, or one file); crash
leftovers (`*.h5.partial`, `*.corrupt`) are listed as invalid so they are
not missed. Every file goes through the one validation of an episode file
(`crp.episode.read_episode`, via `crp.episode_scan`); each invalid one is
listed with its reason (`INVALID path: reason`) and the rest are still
summarised. `--json` writes strict JSON (no NaN or Infinity).
A folder with `meta/info.json` is a LeRobot dataset (`cat-studio
export`): its metadata is checked and summarised instead (`crp.lerobot_summary`).
The exit status is 1 when any file is invalid.
"""

from __future__ import annotations

import itertools
import json
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import numpy as np
import tyro

from crp.episode_scan import InvalidEpisode, scan_episodes
from crp.recorder import PARTIAL
from hands.errors import CatStudioError

CORRUPT = ".corrupt"  # crp.recorder.recover moves an unreadable partial aside under this suffix


@dataclass(frozen=True)
class Config:
    """Validate and summarise a folder of episodes."""

    path: Annotated[Path, tyro.conf.Positional]  # folder of episodes, or one file
    json: bool = False  # print one JSON object instead of text

    def validate(self) -> None:
        from hands import argcheck as a

        a.existing_path(self, "path", name="PATH")


def _files(path: Path) -> list[Path]:
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise CatStudioError(f"{path}: no such file or folder")
    found = set(path.rglob("*.h5")) | set(path.rglob(f"*{PARTIAL}")) | set(path.rglob(f"*{CORRUPT}"))
    return sorted(p for p in found if p.is_file())


def _leftover(path: Path) -> InvalidEpisode | None:
    if path.name.endswith((PARTIAL, CORRUPT)):
        return InvalidEpisode(
            path, "crash leftover; recover or discard it (crp.recorder.recover on its folder)"
        )
    return None


def summarise(path: Path) -> dict:
    """{"episodes", "frames", "duration_s", "success_rate", "tasks", "hands", "schema_versions",
    "absent_channels", "current_range", "invalid"}.

    schema_versions: {version: episodes}; absent_channels: {dataset: episodes that marked it as not
    measured (a real hand has no wrist)}; current_range: {hand: {joint: [min, max]}} of the raw
    current in the hand's unit.
    success_rate: share of episodes whose metrics carry a success flag (None if none do).
    tags: {tag: episodes}; takes: [{"file", "frames", "success", "modes", "tags", "note"}] for the
    episodes that switched assist mode or checkpoint, or carry tags or a note; "modes" is
    [[from_frame, from_time_s, mode, checkpoint], ...], the runs of `/assist`.
    A LeRobot folder gives `crp.lerobot_summary.summarise_lerobot`'s summary (these keys and "format", ...).
    invalid: [{"file", "error" (the whole message, naming the file), "reason" (without the path)}].
    """
    if (Path(path) / "meta" / "info.json").is_file():
        from crp.lerobot_summary import summarise_lerobot  # pyarrow, only for exported folders

        return summarise_lerobot(Path(path))
    invalid, frames, duration, successes = [], 0, 0.0, []
    tasks, hands, versions, absent, tags = Counter(), Counter(), Counter(), Counter(), Counter()
    takes = []
    ranges: dict[str, dict] = {}
    episodes = 0
    files = _files(Path(path))
    leftovers = [bad for bad in map(_leftover, files) if bad is not None]
    candidates = [f for f in files if _leftover(f) is None]
    for ep in itertools.chain(leftovers, scan_episodes(candidates)):  # one episode in memory at a time
        if isinstance(ep, InvalidEpisode):
            invalid.append({"file": str(ep.path), "error": f"{ep.path}: {ep.reason}", "reason": ep.reason})
            continue
        episodes += 1
        frames += ep.n_frames
        duration += ep.duration
        tasks[ep.meta.task] += 1
        hands[ep.meta.hand] += 1
        versions[str(ep.meta.schema_version)] += 1  # str: JSON object keys
        absent.update(ep.meta.absent_channels)
        if ep.meta.success is not None:
            successes.append(ep.meta.success)
        tags.update(ep.meta.tags)
        segments = ep.assist_segments()
        if len(segments) > 1 or ep.meta.tags or ep.meta.note:
            t0 = float(ep.time[0])
            takes.append(
                {
                    "file": str(ep.path),
                    "frames": ep.n_frames,
                    "success": ep.meta.success,
                    "modes": [
                        [g.start, float(ep.time[g.start] - t0), g.mode, g.checkpoint] for g in segments
                    ],
                    "tags": list(ep.meta.tags),
                    "note": ep.meta.note,
                }
            )
        if ep.n_frames:
            lo, hi = ep.current.min(axis=0), ep.current.max(axis=0)
            per = ranges.setdefault(ep.meta.hand, {j: [np.inf, -np.inf] for j in ep.meta.joint_names})
            for j, a, b in zip(ep.meta.joint_names, lo, hi):
                per[j] = [min(per[j][0], float(a)), max(per[j][1], float(b))]
    return {
        "path": str(path),
        "episodes": episodes,
        "frames": frames,
        "duration_s": round(duration, 3),
        "success_rate": (sum(successes) / len(successes)) if successes else None,
        "tasks": dict(tasks),
        "hands": dict(hands),
        "schema_versions": dict(versions),
        "absent_channels": dict(absent),
        "current_range": ranges,
        "tags": dict(tags),
        "takes": takes,
        "invalid": invalid,
    }


def _text(s: dict) -> str:
    rate = "n/a" if s["success_rate"] is None else f"{100 * s['success_rate']:.1f} %"
    lines = [
        f"{s['path']}: {s['episodes']} episodes, {s['frames']} frames, {s['duration_s']:.1f} s, "
        f"success {rate}",
        "tasks: " + (", ".join(f"{k or '?'} {v}" for k, v in s["tasks"].items()) or "none"),
    ]
    if s.get("absent_channels"):
        lines.append("not measured: " + ", ".join(f"{k} in {v}" for k, v in s["absent_channels"].items()))
    if "format" in s:
        lines.append(
            f"format: {s['format']}, {s['fps']} fps, {s['data_files']} data files, from {s['source']}"
        )
        lines.append("features: " + ", ".join(f"{k} {tuple(v)}" for k, v in s["features"].items()))
    for hand, per in s["current_range"].items():
        lines.append(f"current range ({hand}):")
        lines += [f"  {j:<16} {lo:10.3f} .. {hi:10.3f}" for j, (lo, hi) in per.items()]
    if s.get("tags"):
        lines.append("tags: " + ", ".join(f"{k} {v}" for k, v in s["tags"].items()))
    for take in s.get("takes", ()):
        success = {None: "unmarked", True: "success", False: "failure"}[take["success"]]
        lines.append(f"{take['file']}: {take['frames']} frames, {success}")
        if len(take["modes"]) > 1:
            lines += [
                f"  {t:7.2f} s (frame {i}): {mode}" + (f" [{ckpt}]" if ckpt else "")
                for i, t, mode, ckpt in take["modes"]
            ]
        if take["tags"]:
            lines.append("  tags: " + ", ".join(take["tags"]))
        if take["note"]:
            lines.append("  note: " + " ".join(take["note"].split()))
    for bad in s["invalid"]:
        lines.append(f"INVALID {bad['file']}: {bad['reason']}")
    return "\n".join(lines)


def main(cfg: Config) -> int:
    s = summarise(cfg.path)
    print(json.dumps(s, allow_nan=False) if cfg.json else _text(s))  # strict JSON: values are finite
    return 1 if s["invalid"] else 0


__all__ = ["Config", "main", "summarise"]
