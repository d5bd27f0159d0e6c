"""The episode writer process: every HDF5 write of a recording happens here, outside the caller.

Why a process: once a write to an HDF5 file fails (ENOSPC on a full disk, EFBIG past a file size
limit), HDF5's in-memory state for that file is broken, and releasing any h5py object of it later
(closing the file, garbage collection, or HDF5's own clean-up at interpreter exit) crashes the
process natively (h5py 3.16 / HDF5 2.0: SIGSEGV in 6 of 6 runs, issue 18; even dropping every
reference in the "right" order, or never releasing them, still crashed at exit). In a child
process such a failure costs only the child: it answers with the error and ends at once through
`os._exit`, which runs no HDF5 clean-up, and the next take starts a fresh child. A native crash of
the child reads as a dead writer, never as a dead studio.

Protocol: the parent (`WriterProcess`, used by the recorder's writer thread, one request at a
time) sends `(op, *args)` over a socket pair wrapped in `multiprocessing.connection.Connection`
and waits for `("ok", value)` or `("error", errno, text, fatal)`:

    open path meta         create the episode file (`crp.episode.EpisodeWriter`)
    append columns         append one batch (`crp.episode.columns`) and flush it; value: frames so far
    finish metrics final extra  write the metrics attribute and `extra`'s tags and note, close,
                           rename to `final` (atomic)
    discard                close and delete the file
    abandon                close and leave the file (a `.partial` for recovery)
    recover path           validate a partial and mark it recovered; value: its frames, or None if
                           it is unreadable (then it is left untouched)
    quit                   end the process

An `EpisodeError` (a malformed batch, refused before it reaches HDF5) is not fatal: the open file
is closed, the child stays. Any other error is fatal: the child replies, then `os._exit`s without
touching h5py again. The child ignores SIGINT and SIGTERM (Ctrl-C in a terminal reaches the whole
process group; the studio's own shutdown then still needs its writer to finish the take), and it
ends when the parent goes away, closing its open file first so the partial holds every batch it
was sent.
"""

from __future__ import annotations

import errno as errno_mod
import os
import re
import signal
import socket
import subprocess
import sys
import time
from multiprocessing.connection import Connection
from pathlib import Path

from hands.errors import CatStudioError

ROOT = Path(__file__).resolve().parents[1]  # the folder holding the crp package
# The child runs this very copy of the package: ROOT goes first on its path (`python -m` would put
# the working directory first, which may hold another checkout).
CHILD = (
    f"import sys; sys.path.insert(0, {str(ROOT)!r}); import crp.writer_process as w; w.main(int(sys.argv[1]))"
)
EXIT_WRITE_FAILED = 3  # the child's exit status after a fatal write error
REPLY_TIMEOUT_S = 60.0  # longest wait for one answer (a stalled disk) before the child is killed
QUIT_TIMEOUT_S = 10.0
DISK_FULL = (errno_mod.ENOSPC, errno_mod.EFBIG, errno_mod.EDQUOT)


class WriterError(CatStudioError):
    """A request to the writer process failed.

    errno: the OS error number behind it where there is one (ENOSPC, EFBIG, ...), else None;
    fatal: the writer process is gone (it ended after the error, crashed, or stopped answering).
    """

    def __init__(self, message: str, errno: int | None = None, fatal: bool = True):
        super().__init__(message)
        self.errno = errno
        self.fatal = fatal

    @property
    def disk_full(self) -> bool:
        return self.errno in DISK_FULL


def error_number(exc: BaseException) -> int | None:
    """The OS errno behind an exception: its `errno`, or the one h5py quotes in the message."""
    number = getattr(exc, "errno", None)
    if isinstance(number, int):
        return number
    found = re.search(r"errno = (\d+)", str(exc))
    return int(found.group(1)) if found else None


def file_in_use(path: str | Path) -> bool:
    """True if another open file holds a lock on `path`: HDF5 locks a file it writes (flock), and
    the studio's telemetry locks an episode's `.rrd.partial` the same way while it writes it."""
    import fcntl

    try:
        fd = os.open(path, os.O_RDONLY)
    except FileNotFoundError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    finally:
        os.close(fd)  # also drops the shared lock if it was taken
    return False


def _exit_reason(code: int) -> str:
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return "ended after a failed write" if code == EXIT_WRITE_FAILED else f"exited with status {code}"


class WriterProcess:
    """The parent's handle on one writer child, started on the first request (and again after it died).

    Not thread-safe: one thread (the recorder's writer thread) talks to it.
    """

    def __init__(self, reply_timeout_s: float = REPLY_TIMEOUT_S):
        self.reply_timeout_s = reply_timeout_s
        self._proc: subprocess.Popen | None = None
        self._conn: Connection | None = None

    @property
    def pid(self) -> int | None:
        """The child's process id while one runs."""
        return None if self._proc is None else self._proc.pid

    @property
    def alive(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    def start(self) -> None:
        """Start the child now, if none runs (a request would start it too; this hides the ~1 s
        the child takes to import h5py from the first take)."""
        if self._proc is not None and self._proc.poll() is not None:
            self._drop()  # it ended on its own: start a fresh one
        if self._proc is None:
            self._spawn()

    def _spawn(self) -> None:
        ours, theirs = socket.socketpair()
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-c", CHILD, str(theirs.fileno())],
                pass_fds=(theirs.fileno(),),
                stdin=subprocess.DEVNULL,
            )
        except OSError as exc:
            ours.close()
            raise WriterError(f"cannot start the episode writer process: {exc}", error_number(exc)) from None
        finally:
            theirs.close()
        self._conn = Connection(ours.detach())

    def _died(self, doing: str) -> WriterError:
        code = self._proc.wait() if self._proc is not None else None
        self._drop()
        why = "is gone" if code is None else _exit_reason(code)
        return WriterError(f"the episode writer process {why} while {doing}")

    def _drop(self) -> None:
        if self._conn is not None:
            self._conn.close()
        self._conn = self._proc = None

    def call(self, op: str, *args):
        """Send one request and return its value; raises WriterError (see the module docstring)."""
        if self._proc is None:
            self._spawn()
        doing = f"handling {op!r}"
        try:
            self._conn.send((op, *args))
        except OSError:
            raise self._died(doing) from None
        deadline = time.monotonic() + self.reply_timeout_s
        while not self._conn.poll(0.2):  # poll is also true at EOF (the child is gone)
            if time.monotonic() > deadline:
                self._proc.kill()
                self._died(doing)
                raise WriterError(
                    f"the episode writer process did not answer {op!r} within {self.reply_timeout_s:g} s "
                    "(a stalled disk?) and was killed"
                )
        try:
            reply = self._conn.recv()
        except (EOFError, OSError):
            raise self._died(doing) from None
        if reply[0] == "ok":
            return reply[1]
        _, number, text, fatal = reply
        if fatal:  # the child is ending (os._exit right after its answer)
            try:
                self._proc.wait(QUIT_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
            self._drop()
        raise WriterError(text, number, fatal)

    def close(self) -> None:
        """End the child (it closes any file it still has open first)."""
        if self._proc is None:
            return
        try:
            self._conn.send(("quit",))
            self._proc.wait(QUIT_TIMEOUT_S)
        except (OSError, subprocess.TimeoutExpired):
            self._proc.kill()
            self._proc.wait()
        self._drop()

    def __del__(self) -> None:  # a handle dropped without close(): the child sees EOF and ends
        if self._conn is not None:
            self._conn.close()


# --- the child --------------------------------------------------------------------------------------
def _recover(path: Path) -> int | None:
    """Frames of a readable partial (now marked recovered), None for an unreadable one."""
    import h5py

    from crp.episode import EpisodeError, read_episode

    if file_in_use(path):  # read_episode would call a live file unreadable
        raise EpisodeError(f"{path} is open in another process (a recorder still writing it?)")
    try:
        n = read_episode(path).n_frames
    except EpisodeError:
        return None
    with h5py.File(path, "a") as f:
        f.attrs["recovered"] = True
    return n


def serve(conn: Connection) -> None:
    """The child's loop: one request, one answer, until quit or the parent goes away."""
    from crp.episode import EpisodeError, EpisodeWriter

    writer: EpisodeWriter | None = None
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):  # the parent is gone: keep what was appended
            if writer is not None:
                writer.abort()
            return
        op, args = msg[0], msg[1:]
        try:
            value = None
            if op == "open":
                if writer is not None:
                    writer.abort()
                writer = None
                writer = EpisodeWriter(Path(args[0]), args[1])
            elif op == "append":
                writer.append(args[0])
                writer.flush()
                value = writer.n_frames
            elif op == "finish":
                done, writer = writer, None
                done.finish(args[0], **args[2])
                os.replace(done.path, args[1])  # atomic on POSIX: readers never see a half file
            elif op in ("discard", "abandon"):
                done, writer = writer, None
                if done is not None:
                    done.abort()
                    if op == "discard":
                        done.path.unlink(missing_ok=True)
            elif op == "recover":
                value = _recover(Path(args[0]))
            elif op == "quit":
                if writer is not None:
                    writer.abort()
                conn.send(("ok", None))
                return
            else:
                raise ValueError(f"unknown writer request {op!r}")
        except EpisodeError as exc:  # refused before HDF5 saw it: the file is sound, close it
            if writer is not None:
                writer.abort()
                writer = None
            conn.send(("error", None, str(exc), False))
            continue
        except BaseException as exc:  # noqa: BLE001 - HDF5's state may be broken: answer, then leave
            try:
                conn.send(("error", error_number(exc), f"{type(exc).__name__}: {exc}", True))
            finally:
                os._exit(EXIT_WRITE_FAILED)  # no HDF5 clean-up: touching the failed file would crash
        conn.send(("ok", value))


def main(fd: int) -> None:
    """The child's entry point (`CHILD`): serve the parent on socket `fd`."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    conn = Connection(fd)
    serve(conn)
    conn.close()
