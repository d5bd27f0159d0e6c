"""One-click recording for the studio: Record -> Stop -> Keep / Discard.

The loop feeds the recorder (one `Frame` per tick, built by `TakeFrames` with
`crp.episode.make_frame`, the constructor `eval.rollout` uses too) between
Record and Stop; Keep or Discard then finishes the file without making anyone
wait (the recorder writes on its own thread, through its own writer process). With
telemetry on, each take also writes an `.rrd` beside its HDF5 file, kept or deleted with it.

A take whose recording failed (a full disk, say) cannot be kept: Keep then raises
`TakeLostError` with the reason, and both its files stay as partials for `cat-studio recover`.
Closing the session (the studio's Ctrl-C) finishes a take in progress as Stop -> Keep would,
unmarked, so quitting never loses one. `unfinished()` / `resolve_unfinished()` are the UI's
offer to recover or discard the partials a crash left in the output folder.
"""

from __future__ import annotations

import dataclasses
import threading
from pathlib import Path

from app.loop import ControlLoop, TickRecord
from app.take_metrics import TakeTally
from app.telemetry import episode_rrd_paths
from crp.episode import WRIST_CHANNELS, Frame, Measurement, check_note, check_tags, make_frame, parse_tags
from hands.errors import CatStudioError

IDLE, RECORDING, STOPPED = "idle", "recording", "stopped"
SAVE_WAIT_S = 10.0  # longest Keep waits for the writer to confirm the file


class RecordingStateError(CatStudioError):
    """A recording action that does not fit the present state (e.g. Keep while recording)."""


class TakeLostError(CatStudioError):
    """Keep of a take whose recording had failed: nothing was saved; the message says why."""


class TakeFrames:
    """The frame function of one take (loop thread): tick records -> `crp.episode.Frame`s.

    A frame pairs what tick t sent with what the hand measured before it, the state the
    mode acted on, as `eval.rollout` records it: that measurement is the previous tick's
    record (after its command), with, in a scene, the goal and observation sampled then by
    `eval.rollout.measure_scene`. So the first tick after Record yields no frame (None).
    On a real hand only the hand's state is measured; the wrist channels stay absent.

    scene: the loop's scene or None; telemetry: optional `Telemetry` that also gets every
    tick that made a frame, for the take's .rrd; checkpoint_of: () -> the checkpoint behind the
    mode running now ("" for none), asked on the loop thread for each frame's `assist`;
    tally: optional `app.take_metrics.TakeTally` fed every frame (the take's metrics).
    """

    def __init__(self, scene=None, telemetry=None, checkpoint_of=None, tally=None):
        self.scene = scene
        self.telemetry = telemetry
        self.checkpoint_of = checkpoint_of if checkpoint_of is not None else (lambda: "")
        self.tally = tally
        self._before: Measurement | None = None

    def _measure(self, record: TickRecord) -> Measurement:
        if self.scene is not None:
            from eval.rollout import measure_scene

            return measure_scene(self.scene)
        wrist = None if record.wrist_meas_pos is None else (record.wrist_meas_pos, record.wrist_meas_quat)
        return Measurement(state=record.state, wrist_pose=wrist, fingertip_forces=record.forces)

    def __call__(self, record: TickRecord) -> Frame | None:
        frame = None
        if self._before is not None:
            wrist = None if record.wrist_pos is None else (record.wrist_pos, record.wrist_quat)
            frame = make_frame(
                self._before,
                q_cmd=record.q_cmd,
                q_sent=record.q_ref,
                wrist_target=wrist,
                assist=(record.mode, self.checkpoint_of()),
            )
            if self.tally is not None:
                self.tally.add(frame, record.held, self.scene)
            if self.telemetry is not None:
                self.telemetry.submit_episode(record)
        self._before = self._measure(record)
        return frame


class RecordingSession:
    """Episode takes of one studio session.

    out_dir: folder for the episodes (a new Recorder is made when it changes);
    meta_fn: () -> EpisodeMeta for the next take (mode and checkpoint in use);
    telemetry: optional `Telemetry` for the per-episode .rrd.
    """

    def __init__(self, loop: ControlLoop, out_dir: Path, meta_fn, telemetry=None):
        self.loop = loop
        self.meta_fn = meta_fn
        self.telemetry = telemetry
        self.out_dir = Path(out_dir)
        self.state = IDLE
        self.kept: list[Path] = []
        self.discarded = 0
        self.last_path: Path | None = None
        self.frames = 0
        self._recorder = None
        self._recorder_dir: Path | None = None
        self._path: Path | None = None
        self._tally: TakeTally | None = None
        self._lock = threading.Lock()
        self._get_recorder()  # its writer process starts now, not at the first Record

    def _get_recorder(self):
        from crp.recorder import Recorder

        if self._recorder is None or self._recorder_dir != self.out_dir:
            if self._recorder is not None:
                self._recorder.close()
            self._recorder = Recorder(
                self.out_dir, on_error=lambda e: self.loop.warn(f"recording failed: {e}")
            )
            self._recorder_dir = self.out_dir
        return self._recorder

    def start(self) -> Path:
        with self._lock:
            if self.state != IDLE:
                raise RecordingStateError(f"cannot start recording while {self.state}; keep or discard first")
            rec = self._get_recorder()
            # a real hand measures no wrist and is sent no wrist target: say so, store nothing
            absent = WRIST_CHANNELS if self.loop.hand.sim is None else ()
            meta = dataclasses.replace(
                self.meta_fn(), control_hz=float(self.loop.cfg.hz), absent_channels=absent
            )
            self._path = rec.start(meta)
            if self.telemetry is not None:
                self.telemetry.begin_episode(episode_rrd_paths(self._path)[0])
            spec = self.loop.spec
            self._tally = TakeTally(meta.control_hz, spec.joint_names, spec.current_unit)
            frames = TakeFrames(self.loop.scene, self.telemetry, self._checkpoint, self._tally)
            self.loop.attach_recorder(rec, frames)
            self.loop.log_event(f"recording started: {self._path.name}")
            self.state = RECORDING
            return self._path

    def _checkpoint(self) -> str:
        return str(self.loop.active_assist().checkpoint or "")

    def stop(self) -> int:
        """Stop feeding frames; returns how many the take has. Keep or discard next."""
        with self._lock:
            if self.state != RECORDING:
                raise RecordingStateError(f"cannot stop: {self.state}")
            self.loop.detach_recorder()
            self.frames = self.loop.stats.frames_recorded
            self.loop.log_event(f"recording stopped: {self.frames} frames")
            self.state = STOPPED
            return self.frames

    @property
    def error(self):
        """The RecorderError that ended the take in progress or stopped, if its recording failed."""
        if self.state == IDLE or self._recorder is None:
            return None
        return self._recorder.error

    def finish(
        self, keep: bool, success: bool | None = None, tags: str | tuple[str, ...] = (), note: str = ""
    ) -> Path | None:
        """Keep (with the success mark, None for unmarked, and the operator's tags and note) or
        discard the stopped take. The file's metrics are the take's (`app.take_metrics`).

        tags: a tuple, or the panel's comma-separated text. Tags or a note the file cannot hold
        raise EpisodeError and leave the take stopped, to be kept once they are fixed. Keep of a
        take whose recording failed raises TakeLostError (its partial files stay)."""
        from crp.recorder import RecorderError

        with self._lock:
            if self.state != STOPPED:
                raise RecordingStateError(f"nothing to {'keep' if keep else 'discard'}: {self.state}")
            tags = parse_tags(tags) if isinstance(tags, str) else check_tags(tags, "tags")
            note = check_note(note, "note")
            metrics = self._tally.metrics(success)
            self.state = IDLE
            final_rrd = episode_rrd_paths(self._path)[1]
            lost = None
            try:
                path = self._recorder.stop(keep=keep, metrics=metrics, tags=tags, note=note)
                if keep:
                    lost = self._saved_or_error()
            except RecorderError as exc:
                lost = exc
            finally:
                if self.telemetry is not None:  # a lost take's .rrd stays a partial beside its .h5
                    self.telemetry.end_episode(keep, final_rrd if keep and lost is None else None)
            if lost is not None:
                self.loop.log_event(f"take lost: {self._path.name}")
                raise TakeLostError(f"take {self._path.name} was not saved: {lost}") from None
            if keep:
                self.kept.append(path)
                self.last_path = path
                self.loop.log_event(f"episode kept: {path.name} (success={success})")
            else:
                self.discarded += 1
                self.loop.log_event("episode discarded")
            return path

    def _saved_or_error(self):
        """Wait for the kept take's last batch and rename (ms on a sound disk): a disk that fills
        in the take's last half second fails here, and the take must not be counted as kept."""
        from crp.recorder import RecorderError

        try:
            self._recorder.wait(SAVE_WAIT_S)
        except RecorderError:  # a slow disk: the writer goes on, and a later failure still warns
            self.loop.warn(f"{self._path.name} is still being written after {SAVE_WAIT_S:g} s")
            return None
        return self._recorder.error

    def unfinished(self):
        """The takes a crash left unfinished in the output folder (`app.recover_cmd.UnfinishedTake`)."""
        from app.recover_cmd import find_unfinished

        return find_unfinished(self.out_dir)

    def resolve_unfinished(self, discard: bool) -> list[str]:
        """Recover (or delete) them; one line per take, also logged as events."""
        from app.recover_cmd import resolve

        with self._lock:
            if self.state != IDLE:
                raise RecordingStateError(f"finish the take first ({self.state})")
            lines = resolve(self.unfinished(), discard=discard)
        for line in lines:
            self.loop.log_event(line)
        return lines

    def wait(self, timeout: float = 10.0) -> None:
        if self._recorder is not None:
            self._recorder.wait(timeout)

    def close(self) -> Path | None:
        """End the session. A take still recording, or stopped and neither kept nor discarded, is
        kept unmarked (Ctrl-C is a normal Stop -> Keep); returns its path, or None. What became
        of it is printed (this runs as the studio shuts down, after the UI is gone)."""
        kept = None
        if self.state == RECORDING:
            self.stop()
        if self.state == STOPPED:
            try:
                kept = self.finish(True, None)
                print(f"the take in progress was kept (unmarked): {kept}")
            except CatStudioError as exc:
                print(f"the take in progress was lost: {exc}")
        with self._lock:
            if self._recorder is not None:
                self._recorder.close()
                self._recorder = None
        return kept
