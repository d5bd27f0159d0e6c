"""`cat-studio export DIR --format lerobot --out OUT`: a folder of episodes as a LeRobotDataset v3.0.

Reads the episode files one at a time (`*.h5` under DIR, recursively, sorted by path; or DIR itself
when it is one file) and streams them into the dataset, so memory holds one episode whatever the
dataset's size. Each file gets the validation `cat-studio inspect` gives it (`read_episode`); crash
leftovers (`*.h5.partial`, `*.corrupt`) are listed too. A LeRobot dataset has one robot, rate
and feature set, so the export takes the layout (hand, control rate, datasets and their row shapes)
that most files share, found first from the files' attributes and shapes alone; an episode of
another layout (another hand, no goal pose where the others have one, ...) cannot join it. Files
that are invalid or cannot join are skipped and listed with the reason, the rest exported (exit
status 1); `--strict` refuses instead (exit status 2, nothing written). The mapping onto
LeRobot's features is in `crp/lerobot.py` and recordings/README.md ("Export to LeRobot").

The dataset is written to `OUT.partial` and renamed to OUT when complete, so OUT is never half
written. Lives in `crp` because it reads only the episode schema (`crp.episode`) and writes a
dataset for training, the stage after the recorder; nothing here needs scenes, sim or the studio.
"""

from __future__ import annotations

import json
import shutil
import sys
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import h5py
import tyro

from crp.episode import ASSIST_KEY, SOFTWARE_VERSION, read_episode
from crp.lerobot import (
    CODEBASE_VERSION,
    DEFAULT_CHUNK_SIZE,
    DEFAULT_DATA_FILE_SIZE_IN_MB,
    LeRobotFormatError,
    LeRobotWriter,
    episode_layout,
    is_lerobot_dataset,
)
from hands.errors import CatStudioError

LEFTOVER = "crash leftover; run crp.recorder.recover on its folder"


@dataclass(frozen=True)
class Config:
    """Export a folder of episodes as a dataset of another format (LeRobotDataset v3.0)."""

    path: Annotated[Path, tyro.conf.Positional]  # folder of episodes, or one episode file
    format: Literal["lerobot"]  # dataset format to write
    out: Path  # dataset folder to create (must not exist, unless --overwrite)
    include_sim: bool = False  # also export the privileged /sim datasets (as sim.<name> features)
    strict: bool = False  # refuse (write nothing) when any file is invalid or cannot join the dataset
    dtype: Literal["float32", "float64"] = (
        "float32"  # float type of the exported values; float64 keeps them bit-exact
    )
    overwrite: bool = False  # replace OUT if it is a LeRobot dataset already
    chunks_size: int = DEFAULT_CHUNK_SIZE  # LeRobot's files per chunk folder
    data_file_size_mb: int = DEFAULT_DATA_FILE_SIZE_IN_MB  # LeRobot's size limit of one data file, MB
    json: bool = False  # print one JSON object instead of text


class ExportError(CatStudioError):
    """An export that cannot be done: bad paths, no valid episode, or --strict with skipped files."""


def episode_files(path: Path) -> list[Path]:
    """Episode files under `path` (recursively) and crash leftovers, sorted; or [path] for a file."""
    path = Path(path)
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise ExportError(f"{path}: no such file or folder")
    found = set(path.rglob("*.h5")) | set(path.rglob("*.h5.partial")) | set(path.rglob("*.corrupt"))
    return sorted(p for p in found if p.is_file())


def _check_paths(src: Path, out: Path, overwrite: bool) -> None:
    src, out = src.resolve(), out.resolve()
    if out == src or src.is_relative_to(out):
        raise ExportError(f"--out {out} would contain the episodes it exports ({src}); choose another folder")
    if out.exists() and not (out.is_dir() and not any(out.iterdir())):
        if not overwrite:
            raise ExportError(f"{out} exists; choose another --out, or pass --overwrite to replace it")
        if not is_lerobot_dataset(out):
            raise ExportError(f"{out} is not a LeRobot dataset (no meta/info.json); refusing to replace it")


def _fingerprint(path: Path, include_sim: bool) -> tuple | None:
    """(hand, control_hz, ((dataset, trailing shape), ...)) of an episode file: what decides whether
    episodes can share one LeRobot dataset. Reads attributes and shapes only; None if unreadable
    (the full validation reports why). `/assist` is left out: it is exported per episode (as
    `cat_studio/assist_segments`), so files from before it join the others."""

    def keep(name: str, obj) -> bool:
        if not isinstance(obj, h5py.Dataset) or name == ASSIST_KEY:
            return False
        return include_sim or not name.startswith("sim/")

    try:
        with h5py.File(path, "r") as f:
            shapes: list = []
            f.visititems(lambda name, obj: shapes.append((name, obj.shape[1:])) if keep(name, obj) else None)
            return str(f.attrs.get("hand")), float(f.attrs.get("control_hz", "nan")), tuple(sorted(shapes))
    except (OSError, ValueError, TypeError):
        return None


def _most_common(prints: dict[Path, tuple | None]) -> tuple | None:
    """The fingerprint most files share (ties: the one whose first file sorts first)."""
    counts = Counter(fp for fp in prints.values() if fp is not None)
    return max(counts, key=lambda fp: counts[fp], default=None)  # Counter keeps first-seen order


def _difference(fp: tuple, chosen: tuple, prints: dict) -> str:
    """Why an episode with fingerprint `fp` cannot join the dataset of the `chosen` fingerprint."""
    readable = [p for p in prints.values() if p is not None]
    share = f"(the dataset takes the layout of {readable.count(chosen)} of {len(readable)} episodes)"
    if fp[0] != chosen[0]:
        return f"hand {fp[0]!r} differs from the dataset's {chosen[0]!r} {share}"
    if fp[1] != chosen[1]:
        return f"control_hz {fp[1]} differs from the dataset's {chosen[1]} {share}"
    mine, theirs = dict(fp[2]), dict(chosen[2])
    parts = {
        "lacks": sorted(set(theirs) - set(mine)),
        "has extra": sorted(set(mine) - set(theirs)),
        "has other row shapes for": sorted(k for k in set(mine) & set(theirs) if mine[k] != theirs[k]),
    }
    return (
        "datasets differ: "
        + ", ".join(f"{what} {keys}" for what, keys in parts.items() if keys)
        + f" {share}"
    )


def export_lerobot(
    src: Path,
    out: Path,
    *,
    include_sim: bool = False,
    strict: bool = False,
    dtype: str = "float32",
    overwrite: bool = False,
    chunks_size: int = DEFAULT_CHUNK_SIZE,
    data_file_size_mb: int = DEFAULT_DATA_FILE_SIZE_IN_MB,
) -> dict:
    """Write the episodes under `src` as a LeRobotDataset v3.0 at `out`.

    Returns {"out", "episodes", "frames", "tasks", "data_files", "skipped": [{"file", "error"}]}.
    Raises ExportError when nothing valid is found, the paths are unusable, or `strict` and some file
    was skipped (then nothing is written).
    """
    src, out = Path(src), Path(out)
    files = episode_files(src)
    _check_paths(src, out, overwrite)
    prints = {f: _fingerprint(f, include_sim) for f in files if f.name.endswith(".h5")}
    chosen = _most_common(prints)
    tmp = out.with_name(out.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)  # a previous export's remains, by this function's naming
    skipped: list[dict] = []
    writer: LeRobotWriter | None = None
    try:
        for f in files:
            reason = f"{f}: {LEFTOVER}" if not f.name.endswith(".h5") else None
            if reason is None:
                try:
                    ep = read_episode(f)
                    layout = episode_layout(ep, dtype=dtype, include_sim=include_sim)
                except CatStudioError as exc:
                    reason = str(exc)
            if reason is None and prints[f] != chosen:
                reason = f"{f}: {_difference(prints[f], chosen, prints)}"
            if reason is None and writer is not None and writer.layout.difference(layout):
                reason = f"{f}: {writer.layout.difference(layout)}"  # e.g. another current_unit attribute
            if reason is not None:
                skipped.append({"file": str(f), "error": reason})
                continue
            if strict and skipped:
                continue  # still validate the rest, to list every problem in the refusal
            if writer is None:
                writer = LeRobotWriter(
                    tmp, layout, chunks_size=chunks_size, data_files_size_in_mb=data_file_size_mb
                )
            writer.add(ep, str(f.relative_to(src)) if src.is_dir() else f.name)
        if strict and skipped:
            listing = "; ".join(f"{s['file']}: {s['error']}" for s in skipped)
            raise ExportError(
                f"--strict: {len(skipped)} of {len(files)} files cannot be exported, nothing written: "
                f"{listing}"
            )
        if writer is None:
            raise ExportError(
                f"{src}: no valid episode to export ({len(files)} files, {len(skipped)} skipped)"
            )
        info = writer.finish(
            {
                "source": str(src.resolve()),
                "software_version": SOFTWARE_VERSION,
                "options": {"dtype": dtype, "include_sim": include_sim},
                "skipped": skipped,
            }
        )
    except BaseException:
        if writer is not None:
            writer.abort()
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if out.exists():
        shutil.rmtree(out)  # checked above: an empty folder or a LeRobot dataset, with --overwrite
    tmp.rename(out)
    return {
        "out": str(out),
        "format": f"lerobot {CODEBASE_VERSION}",
        "episodes": info["total_episodes"],
        "frames": info["total_frames"],
        "tasks": info["total_tasks"],
        "data_files": len(list((out / "data").glob("*/*.parquet"))),
        "skipped": skipped,
    }


def main(cfg: Config) -> int:
    try:
        result = export_lerobot(
            cfg.path,
            cfg.out,
            include_sim=cfg.include_sim,
            strict=cfg.strict,
            dtype=cfg.dtype,
            overwrite=cfg.overwrite,
            chunks_size=cfg.chunks_size,
            data_file_size_mb=cfg.data_file_size_mb,
        )
    except (ExportError, LeRobotFormatError) as exc:
        print(f"cat-studio export: {exc}", file=sys.stderr)
        return 2
    if cfg.json:
        print(json.dumps(result))
    else:
        print(
            f"exported {result['episodes']} episodes ({result['frames']} frames, {result['tasks']} tasks) to "
            f"{result['out']} as LeRobotDataset {CODEBASE_VERSION}, {result['data_files']} data files"
        )
        for s in result["skipped"]:
            named = s["error"].startswith(s["file"])  # read_episode's errors name the file already
            print(f"SKIPPED {s['error'] if named else s['file'] + ': ' + s['error']}")
    return 1 if result["skipped"] else 0


__all__ = ["Config", "ExportError", "episode_files", "export_lerobot", "main"]
