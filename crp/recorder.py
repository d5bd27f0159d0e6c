"""Crash-safe demo recorder: the control loop hands frames over, a writer thread writes them.

Why a thread and a queue: the control loop runs at 30 Hz and must never wait
on disk. `add_frame` only appends the frame to the take's unbounded in-memory
inbox (no I/O on the caller's thread, and no wake-up of the writer: waking a
thread per frame invites the OS to preempt the control loop in favour of the
writer on a busy machine); the writer wakes on its own once per flush interval,
drains the inbox and writes the batch. Control messages (start, stop, barrier,
close) go through a queue that does wake it. `stop` only enqueues the
close-and-rename, so the operator never waits for a save.

The recorder holds no layout of its own: frames (`crp.episode.Frame`, built with
`crp.episode.make_frame`) are stacked by `crp.episode.columns` on the writer thread and written
by `crp.episode.EpisodeWriter` in a separate writer process (`crp.writer_process`): a failed HDF5
write (full disk) leaves HDF5 in a state that crashes whichever process touches that file again,
so no h5py object of a recording ever lives in the caller's process. On disk an episode is
`<name>.h5.partial` until the writer renames it atomically to `<name>.h5` after
`stop(keep=True)`. The writer appends in batches and flushes the HDF5 file after each batch, at
least every `flush_interval` s; after a crash (even SIGKILL) the partial file is readable up to
its last flush, and `recover(out_dir)` turns it into `<name>.recovered.h5` (or moves an
unreadable one aside as `<name>.corrupt`).

Errors (unwritable folder, full disk, a malformed frame, a writer process that died) never
escape from the writer thread into the void: the recording stops, the error is kept in
`Recorder.error`, passed to `on_error`, and raised as `RecorderError` by the next
`add_frame`/`stop` call. `start` clears it. A failed take is lost: its partial file stays on disk
(what it holds up to the failure may or may not be readable) for `recover` to rescue or move
aside, and the next take gets a fresh writer process.
"""

from __future__ import annotations

import errno
import os
import queue
import threading
import time
import warnings
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

from crp.episode import EpisodeError, EpisodeMeta, Frame, check_note, check_tags, check_writable, columns
from crp.writer_process import WriterError, WriterProcess, file_in_use
from hands.errors import CatStudioError

PARTIAL = ".h5.partial"


class RecorderError(CatStudioError):
    """Recording failed (folder not writable, disk full, bad frame); the message says which file and why."""


@dataclass
class _Take:
    """The writer thread's view of one episode in progress."""

    partial: Path
    final: Path
    meta: EpisodeMeta
    opened: bool = False  # the writer process has the file open
    n_frames: int = 0  # frames on disk (flushed)
    inbox: deque = field(default_factory=deque)  # frames handed over by the caller, not yet taken
    pending: list = field(default_factory=list)
    last_flush: float = 0.0
    failed: bool = False


class Recorder:
    """Records episodes into `out_dir`, one HDF5 file each.

    flush_interval: s, longest time a frame stays only in memory (<= 1 s).
    on_error:       called (from the writer thread) with the RecorderError when recording fails.
    """

    def __init__(
        self,
        out_dir: str | Path,
        *,
        flush_interval: float = 0.5,
        on_error: Callable[[RecorderError], None] | None = None,
    ):
        if not 0 < flush_interval <= 1.0:
            raise ValueError(f"flush_interval must be in (0, 1] s, got {flush_interval}")
        self.out_dir = Path(out_dir)
        self.flush_interval = flush_interval
        self.on_error = on_error
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._error: RecorderError | None = None
        self._active: Path | None = None  # final path of the take in progress
        self._inbox: deque | None = None  # the active take's frame inbox
        self._seq = 0
        self._reserved: set[Path] = set()
        self._closed = False
        self._writer = WriterProcess()  # started by the writer thread on the first take
        self._thread = threading.Thread(target=self._run, name="cat-recorder", daemon=True)
        self._thread.start()

    # --- caller side (control loop) -------------------------------------------------
    @property
    def error(self) -> RecorderError | None:
        """The error that stopped the current recording, if any."""
        return self._error

    @property
    def active(self) -> Path | None:
        """Final path of the episode started and not yet stopped (even if it failed)."""
        return self._active

    @property
    def recording(self) -> bool:
        return self._active is not None and self._error is None

    def start(self, meta: EpisodeMeta, name: str | None = None) -> Path:
        """Begin an episode; returns the path the finished file will have (`<name>.h5`).

        Checks the folder is writable here (a clear error now beats a lost take);
        the file itself is created by the writer thread.
        """
        if self._closed:
            raise RecorderError("start() on a closed Recorder")
        if self._active is not None:
            raise RecorderError(f"start() while {self._active.name} is still recording; call stop() first")
        try:
            self.out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise RecorderError(f"cannot create recording folder {self.out_dir}: {exc}") from None
        if not os.access(self.out_dir, os.W_OK | os.X_OK):
            raise RecorderError(f"recording folder {self.out_dir} is not writable")
        try:
            check_writable(meta)
        except EpisodeError as exc:
            raise RecorderError(f"cannot record into {self.out_dir}: {exc}") from None
        final = self._unique_path(name or self._default_name(meta))
        self._error = None
        self._active = final
        take = _Take(partial=_partial_of(final), final=final, meta=meta.stamped())
        self._inbox = take.inbox
        self._queue.put(("start", take))
        return final

    def add_frame(self, frame: Frame) -> None:
        """Hand one frame to the writer (never touches the disk, never wakes the writer).

        Raises RecorderError if recording failed."""
        if self._error is not None:
            raise self._error
        inbox = self._inbox  # read once: stop() may run on another thread
        if inbox is None:
            raise RecorderError("add_frame() while not recording; call start() first")
        inbox.append(frame)  # deque.append is atomic: the writer drains from the other end

    def stop(
        self, keep: bool = True, metrics: dict | None = None, *, tags: tuple[str, ...] = (), note: str = ""
    ) -> Path | None:
        """End the episode without waiting for the disk.

        keep=True: the writer finishes the file (with `metrics` as its metrics attribute, the
        operator's `tags` and `note`) and renames it to the returned path; `wait()` to be sure it
        is there. Tags or a note the file cannot hold raise RecorderError before anything is
        stopped (the take goes on recording).
        Raises RecorderError if the recording had failed (the take is then left as a partial).
        keep=False: the take is deleted, a failed one too (its partial frees the disk); returns None.
        """
        if self._active is None:
            raise RecorderError("stop() while not recording")
        try:
            extra = {"tags": check_tags(tags, "tags"), "note": check_note(note, "note")}
        except EpisodeError as exc:
            raise RecorderError(f"{self._active.name}: {exc}") from None
        final, self._active, self._inbox = self._active, None, None
        self._queue.put(("stop", keep, metrics, extra))
        if not keep:
            self._reserved.discard(final)
            return None
        if self._error is not None:
            raise self._error
        return final

    def wait(self, timeout: float | None = None) -> None:
        """Block until everything queued so far is on disk (for tests and shutdown)."""
        done = threading.Event()
        self._queue.put(("barrier", done))
        if not done.wait(timeout):
            raise RecorderError(f"recorder writer did not catch up within {timeout} s")

    def close(self) -> None:
        """Finish all writes and end the writer thread. An episode still recording is flushed and
        left as `<name>.h5.partial` (with a warning) for `recover()`, never silently dropped."""
        if self._closed:
            return
        if self._active is not None:
            warnings.warn(
                f"Recorder closed while recording {self._active.name}; left as a partial file", stacklevel=2
            )
            self._queue.put(("abandon",))
            self._active, self._inbox = None, None
        self._closed = True
        self._queue.put(("close",))
        self._thread.join()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _default_name(self, meta: EpisodeMeta) -> str:
        self._seq += 1
        stamp = datetime.now(timezone.utc).strftime("%Y%m%d-%H%M%S")
        parts = [meta.task or "episode", meta.object, stamp, f"{self._seq:03d}"]
        return "_".join(p for p in parts if p)

    def _unique_path(self, name: str) -> Path:
        if name.endswith(".h5"):
            name = name[:-3]
        if "/" in name or not name:
            raise RecorderError(f"episode name {name!r} must be a plain file name")
        path, k = self.out_dir / f"{name}.h5", 1
        # names handed out earlier count as taken: their files may not exist yet (the writer is async)
        while path in self._reserved or path.exists() or _partial_of(path).exists():
            k += 1
            path = self.out_dir / f"{name}-{k}.h5"
        self._reserved.add(path)
        return path

    # --- writer thread ----------------------------------------------------------------
    def _run(self) -> None:
        try:
            self._writer.start()  # warm: the child is ready before the first take's first flush
        except WriterError:
            pass  # the first take's "open" tries again and reports the error then
        take: _Take | None = None
        while True:
            timeout = None
            if take is not None and not take.failed:  # wake once per flush interval to drain the inbox
                timeout = max(0.0, take.last_flush + self.flush_interval - time.monotonic())
            try:
                msg = self._queue.get(timeout=timeout)
            except queue.Empty:
                msg = None
            try:
                if msg is None:
                    if take is not None and not take.failed:
                        self._write_pending(take)
                elif msg[0] == "start":
                    take = msg[1]
                    take.last_flush = time.monotonic()
                    self._writer.call("open", take.partial, take.meta)
                    take.opened = True
                elif msg[0] == "stop":
                    if take is not None:
                        self._finish(take, keep=msg[1], metrics=msg[2], extra=msg[3])
                    take = None
                elif msg[0] == "abandon":
                    if take is not None and not take.failed:
                        self._write_pending(take)
                        self._writer.call("abandon")
                    take = None
                elif msg[0] == "barrier":
                    try:
                        if take is not None and not take.failed:
                            self._write_pending(take)
                    except Exception as exc:  # noqa: BLE001 - reported before the waiter wakes
                        self._fail(take, exc)
                    msg[1].set()  # a waiter is released even when the write failed
                elif msg[0] == "close":
                    self._writer.close()
                    return
            except Exception as exc:  # noqa: BLE001 - every failure must reach the caller
                self._fail(take, exc)

    def _write_pending(self, take: _Take) -> None:
        while take.inbox:
            take.pending.append(take.inbox.popleft())
        if take.pending:
            batch, take.pending = take.pending, []
            take.n_frames = self._writer.call("append", columns(batch))  # appended and flushed
        take.last_flush = time.monotonic()

    def _finish(self, take: _Take, keep: bool, metrics: dict | None, extra: dict) -> None:
        if take.failed:  # the error was reported; the writer process is gone or has closed the file
            if not keep:
                take.partial.unlink(missing_ok=True)
            return  # kept: the partial stays on disk for recover()
        if not keep:
            self._writer.call("discard")
            return
        self._write_pending(take)
        if take.n_frames == 0:
            self._writer.call("discard")  # an empty file is no episode: nothing to recover either
            raise RecorderError(f"{take.final.name}: stop(keep=True) with no frames recorded; nothing saved")
        self._writer.call("finish", metrics, take.final, extra)

    def _fail(self, take: _Take | None, exc: Exception) -> None:
        where = take.partial if take is not None else self.out_dir
        if isinstance(exc, RecorderError):
            err = exc
        else:
            err = RecorderError(f"recording to {where} failed: {_reason(exc)}{_left_behind(take)}")
        if take is not None:
            take.failed = True
            take.pending = []
            take.inbox.clear()
            if take.opened and self._writer.alive:
                try:  # a refused batch leaves the child alive with the file open: close it, keep it
                    self._writer.call("abandon")
                except WriterError:
                    pass  # the child is gone; the kernel closed the file
        self._error = err
        if self.on_error is not None:
            try:
                self.on_error(err)
            except Exception as cb_exc:  # noqa: BLE001 - a broken callback must not kill the writer
                warnings.warn(f"Recorder on_error callback raised {cb_exc!r}", stacklevel=2)


def _reason(exc: Exception) -> str:
    if isinstance(exc, WriterError) and exc.disk_full:  # h5py's own text adds only noise here
        return f"the disk is full ({errno.errorcode[exc.errno]}: {os.strerror(exc.errno)})"
    text = str(exc) if isinstance(exc, (WriterError, EpisodeError)) else repr(exc)
    return " ".join(text.split())  # HDF5 messages carry line breaks


def _left_behind(take: _Take | None) -> str:
    if take is None or not take.opened:
        return ""
    return (
        f". The take is lost; {take.partial.name} stays in {take.partial.parent} "
        f"({take.n_frames} frames were flushed before the failure; it may be unreadable): "
        f"`cat-studio recover {take.partial.parent}` rescues or moves it aside, `--discard` deletes it"
    )


def _partial_of(final: Path) -> Path:
    return final.with_name(final.stem + PARTIAL)


class PartialInUseError(RecorderError):
    """A partial file is still open in another process (a recorder writing it): left alone."""


def recover_partial(partial: Path, writer: WriterProcess) -> Path:
    """Rescue one `<name>.h5.partial` through `writer`; returns its new path.

    Readable: `<name>.recovered.h5` (attribute recovered=True, frames up to its last flush).
    Unreadable: moved aside to `<name>.corrupt` with a warning. Raises PartialInUseError if another
    process still has it open, RecorderError if the writer process failed on it.
    """
    partial = Path(partial)
    if not partial.name.endswith(PARTIAL):
        raise RecorderError(f"{partial}: not a partial episode (*{PARTIAL})")
    if file_in_use(partial):
        raise PartialInUseError(f"{partial} is open in another process (a recorder still writing it?)")
    stem = partial.name[: -len(PARTIAL)]
    try:
        frames = writer.call("recover", partial)
    except WriterError as exc:
        raise RecorderError(f"{partial}: recovery failed: {exc}") from None
    if frames is None:
        target = partial.with_name(f"{stem}.corrupt")
        warnings.warn(f"{partial}: unreadable partial episode moved aside to {target.name}", stacklevel=2)
    else:
        target = partial.with_name(f"{stem}.recovered.h5")
    os.replace(partial, target)
    return target


def recover(out_dir: str | Path, wait_s: float = 0.0) -> list[Path]:
    """Rescue the partial files a crash left in `out_dir`; returns the new paths (`recover_partial`).

    A partial still open in another process (a live recorder, or the writer process of one that
    was just killed, which closes its file as it ends) is waited for up to `wait_s` s, then left
    alone with a warning. The reading and marking happen in a writer process of their own, so a
    broken file cannot crash the caller.
    """
    partials = sorted(Path(out_dir).glob(f"*{PARTIAL}"))
    if not partials:
        return []
    writer, out = WriterProcess(), []
    try:
        for partial in partials:
            deadline = time.monotonic() + wait_s
            while file_in_use(partial) and time.monotonic() < deadline:
                time.sleep(0.05)
            try:
                out.append(recover_partial(partial, writer))
            except PartialInUseError as exc:
                warnings.warn(f"{exc}; left as it is", stacklevel=2)
    finally:
        writer.close()
    return out


__all__ = ["PARTIAL", "Frame", "PartialInUseError", "Recorder", "RecorderError", "recover", "recover_partial"]
