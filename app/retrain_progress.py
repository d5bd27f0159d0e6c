"""What a `cat-studio train` run reports while it runs and when it ends, read from its folder.

- `metrics.jsonl` (crp.train): one row per finished epoch; the panel shows `train_ref` and
  `eval_ref`, the CRP chunk MSE (normalized units) on the training and the held-out split: the
  same quantity on both, so a held-out curve that turns up while the training one falls is
  overfitting. (`train_loss` adds the annealed KL and current terms, which eval does not have.)
- `progress.json` (`--progress-file`): the epoch under way, samples done of how many.
- `train.log` (the process's stdout and stderr): its last error lines when it fails.

The ETA is the remaining epochs times the mean duration of the last `ETA_EPOCHS` finished epochs;
within the first epoch, the epoch's own pace so far.
"""

from __future__ import annotations

import json
import signal
from dataclasses import dataclass
from pathlib import Path

METRICS = "metrics.jsonl"
PROGRESS = "progress.json"
LOG = "train.log"
ETA_EPOCHS = 3
ERROR_LINES = 3


@dataclass(frozen=True)
class Progress:
    """A run's state as its files tell it. Epochs count from 1 here (crp.train's rows from 0)."""

    epochs: int  # planned
    done: int  # finished epochs
    train_loss: tuple[float, ...]  # (done,) train_ref per finished epoch
    eval_loss: tuple[float, ...]  # (done,) eval_ref per finished epoch
    fraction: float  # 0..1, the epoch under way included
    eta_s: float | None  # None until there is a pace to go by
    started: bool  # the process has begun its first epoch (before: imports, loading the takes)

    @property
    def best(self) -> tuple[int, float] | None:
        """(epoch, held-out loss) of the lowest held-out loss so far, epoch from 1."""
        if not self.eval_loss:
            return None
        k = min(range(len(self.eval_loss)), key=self.eval_loss.__getitem__)
        return k + 1, self.eval_loss[k]

    def line(self) -> str:
        """ "epoch 4/30 · train 0.0123 · held-out 0.0150 · ETA 3 min 20 s"."""
        if not self.started:
            return "loading the takes..."
        epoch = min(self.done + 1, self.epochs)
        parts = [f"epoch {epoch}/{self.epochs}"]
        if self.done:
            parts += [f"train {self.train_loss[-1]:.4g}", f"held-out {self.eval_loss[-1]:.4g}"]
        parts.append(f"ETA {format_duration(self.eta_s)}" if self.eta_s is not None else "ETA: estimating...")
        return " · ".join(parts)


def format_duration(seconds: float) -> str:
    s = max(0, round(seconds))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {s % 3600 // 60:02d} min"


def _rows(run_dir: Path) -> list[dict]:
    path = run_dir / METRICS
    try:
        text = path.read_text()
    except FileNotFoundError:
        return []
    # crp.train replaces the file whole (temp + rename), so every line is complete
    return [json.loads(line) for line in text.splitlines() if line.strip()]


def _epoch_under_way(run_dir: Path) -> dict | None:
    try:
        return json.loads((run_dir / PROGRESS).read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def read_progress(run_dir: Path, epochs: int) -> Progress:
    """The run in `run_dir`, planned for `epochs` epochs."""
    rows = _rows(run_dir)
    now = _epoch_under_way(run_dir)
    done = len(rows)
    part, epoch_s = 0.0, 0.0
    if now is not None and now.get("epoch") == done and now.get("of"):
        part = min(1.0, now["samples"] / now["of"])
        epoch_s = float(now.get("epoch_s", 0.0))
    remaining = max(0.0, epochs - done - part)
    eta = None
    if rows:
        recent = [float(r["seconds"]) for r in rows[-ETA_EPOCHS:]]
        eta = remaining * sum(recent) / len(recent)
    elif part > 0 and epoch_s > 0:
        eta = remaining * epoch_s / part
    return Progress(
        epochs=epochs,
        done=done,
        train_loss=tuple(float(r["train_ref"]) for r in rows),
        eval_loss=tuple(float(r["eval_ref"]) for r in rows),
        fraction=min(1.0, (done + part) / max(1, epochs)),
        eta_s=eta,
        started=bool(rows) or now is not None,
    )


def exit_text(rc: int) -> str:
    """ "exit 1", or "exit -15: stopped by SIGTERM" for a process a signal ended."""
    if rc >= 0:
        return f"exit {rc}"
    try:
        name = signal.Signals(-rc).name
    except ValueError:
        name = f"signal {-rc}"
    hint = " (out of memory?)" if -rc == signal.SIGKILL else ""
    return f"exit {rc}: stopped by {name}{hint}"


def error_lines(log: str, n: int = ERROR_LINES) -> list[str]:
    """The lines of a failed run's log that say why: a traceback's final exception line (and the
    frame it came from), else the last `n` non-empty lines (cat-studio's one-line errors)."""
    lines = [ln.rstrip() for ln in log.splitlines() if ln.strip()]
    tb = max(
        (i for i, ln in enumerate(lines) if ln.startswith("Traceback (most recent call last)")), default=-1
    )
    if tb >= 0:
        frames = [ln.strip() for ln in lines[tb + 1 :] if ln.lstrip().startswith("File ")]
        return ([frames[-1]] if frames else []) + lines[-1:]
    return lines[-n:]


def read_error(run_dir: Path, n: int = ERROR_LINES) -> list[str]:
    try:
        with open(run_dir / LOG, "rb") as f:
            f.seek(0, 2)
            f.seek(max(0, f.tell() - 20_000))  # a long log's tail holds its end
            return error_lines(f.read().decode("utf-8", "replace"), n)
    except FileNotFoundError:
        return []
