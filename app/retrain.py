"""The studio's Retrain: `cat-studio train` on the kept takes a filter selects, in a background process.

The studio never waits on it: `start` launches the process (the UI calls it off its callback
thread, since it validates the takes first), `cancel` only sends SIGTERM, and the UI refresh thread
calls `poll` a few times a second for a `RetrainStatus` (app.retrain_progress reads the run's
files). However a run ends (done, cancelled, failed) its `best.pt`, the lowest held-out loss
saved so far, is offered if there is one: crp.train writes it atomically, so a process ended at
any instant leaves either the previous best or the new one, never half a file.

States: idle -> starting -> running [-> cancelling] -> done | cancelled | failed.
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from app.retrain_progress import LOG, PROGRESS, Progress, exit_text, read_error, read_progress
from app.retrain_takes import TakeFilter, TakeIndex
from crp.episode_scan import InvalidEpisode, scan_episodes
from hands.errors import CatStudioError
from hands.spec import HandSpec
from teleop.assist import CRP_CURRENT, MODE_USES_CURRENT

ROOT = Path(__file__).resolve().parents[1]  # the project: `python -m app.cli` runs from here
BEST = "best.pt"
KILL_AFTER_S = 5.0  # a process still alive this long after SIGTERM gets SIGKILL

IDLE, STARTING, RUNNING, CANCELLING = "idle", "starting", "running", "cancelling"
DONE, CANCELLED, FAILED = "done", "cancelled", "failed"
ACTIVE = (STARTING, RUNNING, CANCELLING)


class RetrainError(CatStudioError):
    """Retraining could not start (nothing to train on, an invalid episode, already running)."""


@dataclass(frozen=True)
class Offer:
    """A checkpoint a run saved: `epoch` counts from 1, `eval_ref` its held-out loss."""

    path: Path
    epoch: int
    eval_ref: float

    @property
    def label(self) -> str:
        return f"Use checkpoint from epoch {self.epoch} (held-out loss {self.eval_ref:.4g})"


@dataclass(frozen=True)
class RetrainStatus:
    state: str
    message: str
    progress: Progress | None = None  # once the run folder exists
    offer: Offer | None = None

    @property
    def active(self) -> bool:
        return self.state in ACTIVE


class RetrainManager:
    """One retraining job at a time.

    root:   folder for runs (one sub-folder per run);
    mode:   the CRP mode the new checkpoint is for (decides the layout);
    epochs: training epochs (the `quick` preset otherwise);
    threads: torch threads of the training process (it must not starve the control loop);
    extra_args: more `cat-studio train` flags (e.g. a smaller model in tests).
    """

    def __init__(
        self,
        spec: HandSpec,
        root: Path,
        mode: str = CRP_CURRENT,
        epochs: int = 30,
        threads: int = 1,
        extra_args: tuple[str, ...] = (),
    ):
        if mode not in MODE_USES_CURRENT:
            raise RetrainError(f"retrain mode must be one of {list(MODE_USES_CURRENT)}, got {mode!r}")
        self.spec = spec
        self.root = Path(root)
        self.mode = mode
        self.epochs = epochs
        self.threads = threads
        self.extra_args = tuple(extra_args)
        self.takes = TakeIndex(spec.name)  # what the filter looks at, per kept file
        self.proc: subprocess.Popen | None = None
        self.run_dir: Path | None = None
        self.n_takes = 0
        self._lock = threading.Lock()
        self._state = IDLE
        self._ended = ""  # the message of the run that ended
        self._offer: Offer | None = None
        self._refusal = ""  # why the last start was refused ("" once one starts)
        self._cancel_wanted = False
        self._term_at: float | None = None
        self._log = None

    def command(self, episodes: list[Path], out: Path) -> list[str]:
        layout = "teleop" if MODE_USES_CURRENT[self.mode] else "teleop_no_current"
        args = [sys.executable, "-m", "app.cli", "train", "--data", *map(str, episodes)]
        args += ["--layout", layout, "--out", str(out), "--preset", "quick", "--epochs", str(self.epochs)]
        args += ["--progress-file", str(out / PROGRESS)]
        return args + ["--threads", str(self.threads), "--no-progress", *self.extra_args]

    # --- starting ---------------------------------------------------------------------------
    def start(self, episodes: list[Path], take_filter: TakeFilter | None = None) -> Path:
        """Train on the `episodes` that `take_filter` selects (None: every one). Validates them
        first (seconds for many takes: call it off the UI's callback thread); RetrainError if
        nothing is selected, a kept take is invalid, or a run is already going."""
        with self._lock:
            if self._state in ACTIVE:
                raise RetrainError("a retraining run is already going")
            before, self._state, self._cancel_wanted = self._state, STARTING, False
        try:
            run_dir = self._launch(list(episodes), take_filter or TakeFilter())
        except BaseException as exc:
            with self._lock:
                self._state, self._refusal = before, str(exc)
            raise
        return run_dir

    def _launch(self, episodes: list[Path], take_filter: TakeFilter) -> Path:
        chosen = self.takes.select(episodes, take_filter)  # a take deleted since it was kept: gone
        if not chosen.total:
            raise RetrainError("no kept episodes in this session to train on; record and keep some first")
        # what `cat-studio train` validates too, here so the operator sees why before a run starts
        invalid = [InvalidEpisode(t.path, t.error) for t in chosen.unreadable]
        if not chosen.selected and not invalid:
            raise RetrainError(
                f"the filter selects none of the {chosen.total} kept takes ({take_filter.describe()}); "
                "widen it to train"
            )
        invalid += [
            e for e in scan_episodes(chosen.selected, hand=self.spec.name) if isinstance(e, InvalidEpisode)
        ]
        if invalid:
            raise RetrainError(
                f"{len(invalid)} of {chosen.total} kept episodes are invalid, so nothing was trained: "
                + "; ".join(f"{bad.path.name}: {bad.reason}" for bad in invalid)
            )
        stamp = time.strftime("%Y%m%d-%H%M%S")
        run_dir, k = self.root.resolve() / stamp, 1
        while run_dir.exists():  # two runs within a second: never mix their files
            k += 1
            run_dir = self.root.resolve() / f"{stamp}-{k}"
        run_dir.mkdir(parents=True)
        with self._lock:
            if self._cancel_wanted:  # cancelled while the takes were checked
                raise RetrainError("cancelled before training started")
            self.run_dir, self.n_takes, self._offer, self._refusal = run_dir, len(chosen.selected), None, ""
            self._log = open(run_dir / LOG, "w")  # noqa: SIM115 (closed when the run ends)
            self.proc = subprocess.Popen(
                self.command(list(chosen.selected), run_dir),
                stdout=self._log,
                stderr=subprocess.STDOUT,
                cwd=ROOT,
            )
            self._state, self._term_at = RUNNING, None
        return run_dir

    # --- while it runs and when it ends ----------------------------------------------------------
    def poll(self) -> RetrainStatus:
        """The job now (cheap: a few small file reads). Ends the run's bookkeeping once the process
        has exited, and escalates a cancel to SIGKILL after KILL_AFTER_S."""
        with self._lock:
            state = self._state
            if state == STARTING:
                return RetrainStatus(state, "checking the selected takes...")
            if state not in (RUNNING, CANCELLING):
                message = self._ended or (f"not started: {self._refusal}" if self._refusal else "")
                if self._refusal and self._ended:
                    message = f"not started: {self._refusal}\n\n(last run) {self._ended}"
                progress = read_progress(self.run_dir, self.epochs) if self.run_dir else None
                return RetrainStatus(state, message, progress, self._offer)
            progress = read_progress(self.run_dir, self.epochs)
            rc = self.proc.poll()
            if rc is None:
                if state == CANCELLING:
                    if time.monotonic() - self._term_at > KILL_AFTER_S:
                        self.proc.kill()
                    return RetrainStatus(state, "cancelling...", progress)
                return RetrainStatus(state, f"training on {self.n_takes} takes · {progress.line()}", progress)
            return self._end(rc, progress)

    def _end(self, rc: int, progress: Progress) -> RetrainStatus:
        if self._log is not None:
            self._log.close()
            self._log = None
        for tmp in self.run_dir.glob("*.tmp"):  # a write the end cut short
            tmp.unlink(missing_ok=True)
        self._offer = self._read_offer()
        at = f"after {progress.done} of {self.epochs} epochs"
        if rc == 0 and self._offer is not None:
            self._state, self._ended = DONE, f"done: {self.run_dir / BEST} ({at})"
        elif self._state == CANCELLING:
            self._state, self._ended = CANCELLED, f"cancelled {at}"
        else:
            why = " · ".join(read_error(self.run_dir)) or "(it printed nothing)"
            self._state, self._ended = FAILED, f"training failed ({exit_text(rc)}) {at}: {why}"
        if self._state != DONE:
            o = self._offer
            best = None if o is None else f"epoch {o.epoch}, held-out loss {o.eval_ref:.4g}"
            self._ended += (
                f"; the best checkpoint so far is offered: {best}" if best else "; no checkpoint was saved"
            )
        return RetrainStatus(self._state, self._ended, progress, self._offer)

    def _read_offer(self) -> Offer | None:
        from crp.checkpoint import load_checkpoint
        from crp.errors import CheckpointError

        path = self.run_dir / BEST
        if not path.is_file():
            return None
        try:
            ckpt = load_checkpoint(path, expect_hand=self.spec)
        except CheckpointError:
            return None
        return Offer(path, ckpt.epoch + 1, float(ckpt.metrics["eval_ref"]))

    def cancel(self) -> None:
        """Ask the run to stop (SIGTERM) and return at once; `poll` reports when it has."""
        with self._lock:
            if self._state == STARTING:
                self._cancel_wanted = True
            elif self._state == RUNNING and self.proc.poll() is None:
                self.proc.terminate()
                self._state, self._term_at = CANCELLING, time.monotonic()

    def close(self, timeout: float = KILL_AFTER_S) -> None:
        """Stop a run and wait for its process (the studio's exit)."""
        self.cancel()
        if self.proc is not None and self.proc.poll() is None:
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.poll()

    # --- the simple view (tests, scripts) ---------------------------------------------------
    @property
    def running(self) -> bool:
        return self.poll().active

    @property
    def finished(self) -> bool:
        return self.poll().state in (DONE, CANCELLED, FAILED)

    @property
    def checkpoint(self) -> Path | None:
        """The offered checkpoint of the run that ended, if any."""
        offer = self.poll().offer
        return None if offer is None else offer.path

    @property
    def progress(self) -> float:
        """0..1, the epoch under way included."""
        p = self.poll().progress
        return 0.0 if p is None else p.fraction

    @property
    def message(self) -> str:
        return self.poll().message
