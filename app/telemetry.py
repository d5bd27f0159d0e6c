"""Rerun telemetry for the studio: per-joint signals grouped by finger, contacts, events, timing.

Entity layout (one time axis, `time` = the hand's stamp in s, plus `tick`):

    hand/{finger}/current/{joint}/raw       current in spec.current_unit, as measured
    hand/{finger}/current/{joint}/smooth    causal median(k) then mean(k) of the raw current
    hand/{finger}/position/{joint}/q        measured position, rad
    hand/{finger}/position/{joint}/q_cmd    operator command, rad
    hand/{finger}/position/{joint}/crp      target sent (the CRP under a CRP mode), rad
    sim_ground_truth/contact_force/{finger} sim only: fingertip normal force, N
    sim_ground_truth/{object}/force_n       sim only: the hand's contact force on the object, N
    sim_ground_truth/{object}/set_mm        sim only: the object's permanent set (deformation), mm
    timing/{stage}                          loop stage time, ms
    events                                  mode changes, recording events, warnings (TextLog)

The loop calls `submit(record)` (a non-blocking put into a bounded queue:
when full the record is dropped and counted); a worker thread batches what
arrived and sends it with `send_columns`. Rerun is never called on the
control thread. A recorded episode's own `.rrd` gets exactly the ticks that
went into its HDF5 file: the recording session hands those records over with
`submit_episode(record)` between `begin_episode` and `end_episode`.

Why an episode's records wait in the worker: one `send_columns` call is one Rerun chunk per
entity, and the worker wakes for whatever has arrived, mostly a single tick at 30 Hz. Sent
like that, a take's .rrd held a chunk per entity per tick (~95 entities: ~1 MB per s of take,
about 50x its HDF5 file). The worker therefore keeps an episode's records and sends them
`episode_batch` ticks at a time (and at flush and at the end of the take): the file holds a
few chunks per entity (benchmarks/bench_recorder.py measures its bytes per second). The
live recording keeps its small batches, so the viewer stays current. The price: after a
crash, the `.rrd.partial` lacks up to the last `episode_batch` ticks (the HDF5 file, which
flushes every 0.5 s, is the take's record).

An episode's `.rrd` is written as `<name>.rrd.partial` beside the take's `<name>.h5.partial`
(`episode_rrd_paths`) and follows it: renamed to `<name>.rrd` when the take is kept, deleted
when it is discarded, left as a partial when the take was lost or the studio crashed, for
`cat-studio recover`. While it is written the worker holds an exclusive `flock` on it, so
recovery in another process leaves a live one alone (`crp.writer_process.file_in_use`). A
failing file (full disk) is reported and its rename or delete still happens.
"""

from __future__ import annotations

import collections
import fcntl
import os
import queue
import threading
import urllib.parse
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from hands.errors import CatStudioError
from hands.spec import HandSpec

RerunMode = Literal["serve", "spawn", "save", "off"]
RRD_PARTIAL = ".rrd.partial"


def episode_rrd_paths(episode: Path) -> tuple[Path, Path]:
    """(partial, final) .rrd paths of the take whose finished HDF5 file is `episode` (`<name>.h5`)."""
    episode = Path(episode)
    return episode.with_suffix(RRD_PARTIAL), episode.with_suffix(".rrd")


class TelemetryError(CatStudioError):
    """Rerun could not be set up (bad mode, missing path, viewer failed to start)."""


@dataclass(frozen=True)
class TelemetryConfig:
    """mode: serve (local web viewer), spawn (native viewer), save (to `path`), off.
    web_port / grpc_port: serve-mode ports, both bound to 127.0.0.1 (web_port 0: a free one).
    queue_size: records buffered before dropping. batch_s: s between batches. smooth_k: window
    of the smoothed current. server_memory_limit: what the serve-mode gRPC server keeps for
    viewers that connect later (oldest dropped beyond it), so a long session stays bounded.
    episode_batch: ticks an episode's .rrd gets per send (one chunk per entity; module docstring)."""

    mode: RerunMode = "serve"
    path: Path | None = None
    web_port: int = 9090
    grpc_port: int = 9876
    queue_size: int = 512
    batch_s: float = 0.1
    smooth_k: int = 5
    server_memory_limit: str = "256MiB"
    episode_batch: int = 300  # 10 s at 30 Hz


def blueprint(spec: HandSpec):
    """Plots by finger (its currents above its positions); contacts, timing and events aside."""
    import rerun.blueprint as rrb

    fingers = [
        rrb.Vertical(
            rrb.TimeSeriesView(origin=f"/hand/{f}/current", name=f"{f}: current ({spec.current_unit})"),
            rrb.TimeSeriesView(origin=f"/hand/{f}/position", name=f"{f}: q / q_cmd / CRP (rad)"),
        )
        for f, _ in spec.fingers
    ]
    side = rrb.Vertical(
        rrb.TimeSeriesView(origin="/contact", name="fingertip force (N)"),
        rrb.TimeSeriesView(origin="/timing", name="loop timing (ms)"),
        rrb.TextLogView(origin="/events", name="events"),
    )
    return rrb.Blueprint(rrb.Horizontal(rrb.Grid(*fingers), side, column_shares=[3, 1]), collapse_panels=True)


def joint_paths(spec: HandSpec) -> list[tuple[str, str]]:
    """(finger, joint) per joint, in spec order."""
    finger_of = {}
    for finger, idx in spec.fingers:
        for i in idx:
            finger_of[i] = finger
    return [(finger_of.get(i, "other"), name) for i, name in enumerate(spec.joint_names)]


class CausalSmoother:
    """Median over the last k samples, then mean over the last k medians (per joint, causal)."""

    def __init__(self, n: int, k: int):
        self.raw: collections.deque[np.ndarray] = collections.deque(maxlen=k)
        self.med: collections.deque[np.ndarray] = collections.deque(maxlen=k)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        self.raw.append(np.asarray(x, dtype=np.float64))
        self.med.append(np.median(np.stack(self.raw), axis=0))
        return np.mean(np.stack(self.med), axis=0)


class _Sink:
    """One Rerun recording and what it needs to close."""

    def __init__(self, rec, smoother: CausalSmoother, path: Path | None = None, lock_fd: int | None = None):
        self.rec = rec
        self.smoother = smoother
        self.path = path
        self.lock_fd = lock_fd  # an episode file's flock, held while it is written

    def close(self) -> Exception | None:
        """Flush and disconnect; returns the first error instead of raising it (a full disk, say).

        The disconnect runs even when the flush failed: a file sink left attached after its
        writer thread died is flushed again by rerun-sdk's own shutdown at interpreter exit,
        which then sometimes never returned (1 run in ~5 of tests/test_disk_full.py's fsize
        case hung after the studio had closed)."""
        error: Exception | None = None
        for step in (self.rec.flush, self.rec.disconnect):
            try:
                step()
            except Exception as exc:  # noqa: BLE001 - the caller reports it and still cleans up
                error = error or exc
        return error

    def unlock(self) -> None:
        if self.lock_fd is not None:
            os.close(self.lock_fd)
            self.lock_fd = None


class Telemetry:
    """Streams loop records to Rerun from a worker thread. `url`: the viewer URL in serve mode."""

    stage = "telemetry"

    def __init__(self, spec: HandSpec, cfg: TelemetryConfig = TelemetryConfig(), app_id: str = "cat_studio"):
        self.spec = spec
        self.cfg = cfg
        self.app_id = app_id
        self.url: str | None = None
        self.dropped = 0
        self.sent = 0
        self._paths = joint_paths(spec)
        self._q: queue.Queue = queue.Queue(maxsize=cfg.queue_size)
        self._episode_open = False
        self._stop = threading.Event()
        self._episode: _Sink | None = None
        self._episode_pending: list = []  # the open episode's records not yet sent (worker only)
        self._main: _Sink | None = None
        self._viewer = None  # app.rerun_web.WebViewer in serve mode
        if cfg.episode_batch < 1:
            raise TelemetryError(f"episode_batch must be at least 1 tick, got {cfg.episode_batch}")
        if cfg.mode not in ("serve", "spawn", "save", "off"):
            raise TelemetryError(f"unknown --rerun mode {cfg.mode!r}; choose serve, spawn, save or off")
        if cfg.mode != "off":
            self._main = _Sink(self._open_main(), self._new_smoother())
        self._thread = threading.Thread(target=self._run, name="telemetry", daemon=True)
        self._thread.start()

    # --- set-up --------------------------------------------------------------------------
    def _new_smoother(self) -> CausalSmoother:
        return CausalSmoother(self.spec.n_joints, self.cfg.smooth_k)

    def _new_stream(self):
        import rerun as rr

        return rr.RecordingStream(self.app_id)

    def _open_main(self):
        import rerun as rr

        rec = self._new_stream()
        bp = blueprint(self.spec)
        if self.cfg.mode == "save":
            if self.cfg.path is None:
                raise TelemetryError("--rerun save needs --rerun-path PATH.rrd")
            path = Path(self.cfg.path)
            if path.suffix != ".rrd":
                raise TelemetryError(f"--rerun-path {path} must end in .rrd")
            path.parent.mkdir(parents=True, exist_ok=True)
            rec.set_sinks(rr.FileSink(str(path)), default_blueprint=bp)
        elif self.cfg.mode == "spawn":
            try:
                rec.spawn(port=self.cfg.grpc_port, default_blueprint=bp)  # --rerun-grpc-port
            except Exception as exc:
                raise TelemetryError(f"could not spawn the Rerun viewer: {exc}") from exc
        else:  # serve: gRPC and the web viewer on 127.0.0.1 only (app/rerun_web.py: why a process)
            from app.rerun_web import WebViewer, WebViewerError

            sink = rr.GrpcServerSink(
                bind_ip="127.0.0.1", port=self.cfg.grpc_port, server_memory_limit=self.cfg.server_memory_limit
            )
            rec.set_sinks(sink, default_blueprint=bp)
            uri = sink.uri
            try:
                self._viewer = WebViewer(uri, port=self.cfg.web_port)
            except WebViewerError as exc:
                raise TelemetryError(
                    f"could not serve the Rerun web viewer on port {self.cfg.web_port}: {exc}"
                ) from exc
            # renderer=webgl: headless / GPU-less browsers have no WebGPU
            self.url = f"{self._viewer.url}/?url={urllib.parse.quote(uri, safe='')}&renderer=webgl"
        return rec

    @property
    def viewer_port(self) -> int | None:
        """The web viewer's port on 127.0.0.1 (serve mode), else None."""
        return None if self._viewer is None else self._viewer.port

    # --- loop side -----------------------------------------------------------------------
    def __call__(self, record) -> None:
        """Tick sink: never blocks; a full queue drops the record and counts it."""
        self.submit(record)

    def submit(self, record) -> None:
        """A record for the live recording (serve / spawn / save); nothing when that is off."""
        if self._main is None:
            return
        self._put("data", record)

    def submit_episode(self, record) -> None:
        """A record for the open episode's .rrd (the recorder's frames only); never blocks."""
        if self._episode_open:
            self._put("episode", record)

    def _put(self, kind: str, record) -> None:
        """Never blocks. When the queue is full the oldest *live* record makes room (a viewer
        wants the newest, and an episode's .rrd must not lose ticks); with no live record to
        evict (a queue full of episode records and control items) the new record is dropped.
        `dropped` counts either."""
        try:
            self._q.put_nowait((kind, record))
            return
        except queue.Full:
            pass
        self.dropped += 1
        with self._q.mutex:  # queue.Queue's documented lock and deque
            items = self._q.queue
            for i, (k, _) in enumerate(items):
                if k == "data":
                    del items[i]
                    items.append((kind, record))
                    return

    def _control(self, kind: str, arg) -> None:
        # Control items share the data queue so they keep their order relative to the
        # records; they are never dropped (the caller is a UI thread and may wait briefly).
        try:
            self._q.put((kind, arg), timeout=2.0)
        except queue.Full:
            raise TelemetryError(
                f"telemetry worker is not draining its queue; {kind!r} not delivered"
            ) from None

    def event(self, text: str) -> None:
        """A text event outside the loop's records (e.g. from the UI)."""
        if self._main is not None or self._episode_open:
            self._control("event", text)

    def begin_episode(self, path: Path) -> None:
        """Also write every record from now on to `path` (an .rrd beside the episode)."""
        self._episode_open = True
        self._control("begin", Path(path))

    def end_episode(self, keep: bool, final: Path | None = None) -> None:
        """Finish the episode recording: kept ones move to `final` (default: the path given), others go."""
        self._control("end", (keep, None if final is None else Path(final)))
        self._episode_open = False

    def flush(self, timeout: float = 5.0) -> bool:
        """Wait until everything submitted so far has been sent (tests, shutdown)."""
        done = threading.Event()
        self._control("flush", done)
        return done.wait(timeout)

    def close(self) -> None:
        if self._thread.is_alive():
            self.flush()
        self._stop.set()
        self._thread.join(5.0)
        if self._episode is not None:  # an episode still open (the caller did not end it): a partial
            self._close_episode(True, None)
        if self._main is not None:
            failed = self._main.close()
            if failed is not None:  # e.g. a full disk under --rerun save: say so, never raise on the way out
                print(f"[telemetry] closing the live recording failed: {type(failed).__name__}: {failed}")
        self._main = None
        if self._viewer is not None:
            self._viewer.close()
            self._viewer = None

    # --- worker --------------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.is_set():
            items = []
            try:
                items.append(self._q.get(timeout=self.cfg.batch_s))
            except queue.Empty:
                continue
            while len(items) < 4 * self.cfg.queue_size:
                try:
                    items.append(self._q.get_nowait())
                except queue.Empty:
                    break
            batches: dict[str, list] = {"data": [], "episode": []}
            for kind, arg in items:
                if kind in batches:
                    batches[kind].append(arg)
                    continue
                self._send_batches(batches)
                try:
                    self._handle(kind, arg)
                except Exception as exc:  # keep the worker alive
                    print(f"[telemetry] {kind} failed: {type(exc).__name__}: {exc}")
                    if kind == "flush":
                        arg.set()
            self._send_batches(batches)

    def _send_batches(self, batches: dict[str, list]) -> None:
        if self._episode is not None:  # an episode's records wait for a full batch (module docstring)
            self._episode_pending += batches["episode"]
        batches["episode"] = []  # records that arrived after the episode ended go nowhere
        if len(self._episode_pending) >= self.cfg.episode_batch:
            self._send_episode_pending()
        batch, batches["data"] = batches["data"], []
        if batch and self._main is not None:
            self._send_counted(batch, self._main)

    def _send_episode_pending(self) -> None:
        batch, self._episode_pending = self._episode_pending, []
        if batch and self._episode is not None:
            self._send_counted(batch, self._episode)

    def _send_counted(self, batch: list, sink: _Sink) -> None:
        try:
            self._send(batch, sink)
        except Exception as exc:  # count the loss; the loop never sees it
            self.dropped += len(batch)
            print(f"[telemetry] send failed: {type(exc).__name__}: {exc}")

    def _handle(self, kind: str, arg) -> None:
        import rerun as rr

        if kind == "event":
            self._send_episode_pending()  # an event follows the ticks before it
            for s in self._sinks():
                s.rec.log("events", rr.TextLog(arg, level="INFO"))
        elif kind == "begin":
            if self._episode is not None:
                self._close_episode(False, None)
            arg.parent.mkdir(parents=True, exist_ok=True)
            # the lock marks the file as live for recovery in another process; Rerun's sink
            # opens the same file (same inode), so the lock covers what it writes
            fd = os.open(arg, os.O_WRONLY | os.O_CREAT, 0o644)
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            rec = self._new_stream()
            try:
                rec.set_sinks(rr.FileSink(str(arg)), default_blueprint=blueprint(self.spec))
            except BaseException:
                os.close(fd)
                raise
            self._episode = _Sink(rec, self._new_smoother(), path=arg, lock_fd=fd)
        elif kind == "end":
            self._close_episode(*arg)
        elif kind == "flush":
            self._send_episode_pending()
            for s in self._sinks():
                s.rec.flush()
            arg.set()

    def _close_episode(self, keep: bool, final: Path | None) -> None:
        """keep: move to `final` (None: stay where it is, a partial); else delete. Even when
        flushing failed (a full disk): a discarded file must go, freeing the space."""
        if keep:
            self._send_episode_pending()
        self._episode_pending = []
        ep, self._episode = self._episode, None
        if ep is None:
            return
        failed = ep.close()
        try:
            if keep:
                if final is not None and final != ep.path:
                    final.parent.mkdir(parents=True, exist_ok=True)
                    ep.path.replace(final)
            else:
                ep.path.unlink(missing_ok=True)
        finally:
            ep.unlock()
        if failed is not None:
            print(f"[telemetry] episode recording {ep.path.name} failed: {type(failed).__name__}: {failed}")

    def _sinks(self) -> list[_Sink]:
        return [s for s in (self._main, self._episode) if s is not None]

    def _send(self, batch: list, sink: _Sink) -> None:
        import rerun as rr

        n = len(batch)
        stamps = np.array([r.state.stamp for r in batch], dtype=np.float64)
        ticks = np.array([r.tick for r in batch], dtype=np.int64)
        raw = np.stack([np.asarray(r.state.current, dtype=np.float64) for r in batch])
        smooth = np.stack([sink.smoother(row) for row in raw])
        q = np.stack([np.asarray(r.state.q, dtype=np.float64) for r in batch])
        q_cmd = np.stack([r.q_cmd for r in batch])
        crp = np.stack([r.q_ref for r in batch])
        columns: list[tuple[str, np.ndarray]] = []
        for j, (finger, joint) in enumerate(self._paths):
            columns += [
                (f"hand/{finger}/current/{joint}/raw", raw[:, j]),
                (f"hand/{finger}/current/{joint}/smooth", smooth[:, j]),
                (f"hand/{finger}/position/{joint}/q", q[:, j]),
                (f"hand/{finger}/position/{joint}/q_cmd", q_cmd[:, j]),
                (f"hand/{finger}/position/{joint}/crp", crp[:, j]),
            ]
        if all(r.forces is not None for r in batch):
            forces = np.stack([r.forces for r in batch])
            for i, (finger, _) in enumerate(self.spec.fingers[: forces.shape[1]]):
                columns.append((f"sim_ground_truth/contact_force/{finger}", forces[:, i]))
        if all(r.objects for r in batch):
            for name in batch[0].objects:
                if all(name in r.objects for r in batch):
                    for key in ("force_n", "set_mm"):
                        values = np.array([float(r.objects[name][key]) for r in batch])
                        columns.append((f"sim_ground_truth/{name}/{key}", values))
        stages = sorted(set().union(*(r.timings.keys() for r in batch)))
        for stage in stages:
            columns.append((f"timing/{stage}", np.array([r.timings.get(stage, np.nan) for r in batch])))
        index = [rr.TimeColumn("time", duration=stamps), rr.TimeColumn("tick", sequence=ticks)]
        for path, values in columns:
            sink.rec.send_columns(path, indexes=index, columns=rr.Scalars.columns(scalars=values))
        for r in batch:
            if r.events:
                sink.rec.set_time("time", duration=r.state.stamp)
                sink.rec.set_time("tick", sequence=r.tick)
                for text in r.events:
                    level = "WARN" if text.startswith("WARNING") else "INFO"
                    sink.rec.log("events", rr.TextLog(text, level=level))
        self.sent += n


# --- reading a saved recording back (tests, scripts) ------------------------------------------
def rrd_chunks(path) -> dict[str, list]:
    """entity path -> chunks of a saved .rrd, read with Rerun's own RrdReader."""
    import rerun as rr

    out: dict[str, list] = {}
    for chunk in rr.chunk.RrdReader(path).stream().to_chunks():
        out.setdefault(chunk.entity_path, []).append(chunk)
    return out


def scalar_values(chunks) -> np.ndarray:
    """The Scalars values of one entity's chunks (as `rrd_chunks` returns them), in order."""
    vals = []
    for c in chunks:
        batch = c.to_record_batch()
        name = next(n for n in batch.schema.names if n.endswith("Scalars:scalars"))
        vals += [v[0] for v in batch.column(name).to_pylist()]
    return np.array(vals)
