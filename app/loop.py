"""The control loop: one thread owns the hand and runs at the control rate.

Per tick: take the operator's latest command (UI callbacks and streams only
record it), compute the intent velocity, run the active assistance mode,
clamp to the joint limits and to `max_step_rad` per tick, `Hand.command`
(through `Scene.step` in sim, which also advances physics and returns the
q_sent the hand got), `Hand.read`, and
hand a `TickRecord` to the tick sinks (telemetry, the UI snapshot) and to the
recorder while one is attached.

Safety rules it enforces:
- nothing non-finite ever reaches `Hand.command` (a bad command or mode
  output holds the hand instead);
- an exception in a mode holds the measured position of that moment and
  raises a warning; after `fallback_after` consecutive failures the loop
  falls back to Retargeting;
- a stream input whose newest sample *arrived* more than `stream_timeout_s`
  ago holds the present target; a sample that is already that old when the
  loop first sees it (a slow solve, a backlog) is dropped, never commanded;
- E-stop freezes the hand at its measured position until released;
- mode switches are bumpless: the new mode is reset and the per-tick clamp
  keeps the command continuous;
- a hand that raises HandError (a lost motor, a dead link; the backend holds
  it) is not touched again: the loop keeps running without ticking, shows
  `hand_error`, ends an attached recording, and waits for
  `request_reconnect()`; after `Hand.reconnect()` it restarts from the
  measured position (command = measured, so nothing moves on its own);
- a real hand's rising fault counters (`hand.fault_counters` in `hand.stats`)
  become a warning naming each counter and its rate (`LinkWatch`).

`step_once()` / `run_for(ticks)` tick without pacing (tests, benchmarks);
`start()` runs a paced thread.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from app.link_watch import LinkWatch
from hands.base import Hand, HandState
from hands.errors import CatStudioError, HandError
from teleop.assist import MODES, RETARGETING, Assist, AssistError, Retargeting
from teleop.current_guard import CURRENT_GUARD, CurrentGuard

STAGES = ("input", "policy", "physics", "telemetry", "recording", "ui")
LATENCY_WINDOW = 300  # stream latencies kept for the p99 (10 s at 30 Hz)
FUTURE_STAMP_S = 1.0  # a stream stamp this far ahead of the loop's clock is on another clock


class LoopError(CatStudioError):
    """Bad input to the loop (wrong shape, unknown mode)."""


@dataclass(frozen=True)
class LoopConfig:
    """hz: control rate (ticks/s); stream_timeout_s: watchdog for stream inputs;
    max_step_rad: per-tick change limit (None: the spec's); fallback_after: consecutive
    mode failures before falling back to Retargeting; warnings_kept: how many to keep;
    link_window_s: how often a real hand's fault counters are compared (s); link_repeat_s: the
    same counters rising again warn again only after this long (s)."""

    hz: float = 30.0
    stream_timeout_s: float = 0.25
    max_step_rad: float | None = None
    fallback_after: int = 3
    warnings_kept: int = 20
    link_window_s: float = 2.0
    link_repeat_s: float = 10.0


@dataclass(frozen=True)
class TickRecord:
    """Everything one tick produced (arrays (n,) rad unless noted).

    tick: tick index; wall: s, time.monotonic at the end of the tick;
    state: measured after the command; q_cmd: operator command; intent: q_cmd - previous q_cmd;
    q_ref: target sent (after clamping; the CRP when a CRP mode ran); q_mode: what the mode
    returned before clamping (NaN where it failed); mode: active mode name; held: why the
    target was held ("" when not: "estop", "watchdog", "mode_error", "bad_output");
    wrist_pos (3,) m / wrist_quat (4,) wxyz: wrist target sent (None: a real hand, no wrist);
    wrist_meas_*: where the wrist is after the tick (sim; None otherwise); forces: (n_fingers,) N
    fingertip contact force after the tick in sim, else None; timings: ms per stage; events: text
    events of this tick; objects: the scene's `ground_truth()` after the tick (sim with a scene,
    display only), else None. The measurement the tick acted on is the previous record's.
    """

    tick: int
    wall: float
    state: HandState
    q_cmd: np.ndarray
    intent: np.ndarray
    q_ref: np.ndarray
    q_mode: np.ndarray
    mode: str
    held: str
    wrist_pos: np.ndarray | None
    wrist_quat: np.ndarray | None
    forces: np.ndarray | None
    timings: dict
    events: tuple[str, ...] = ()
    wrist_meas_pos: np.ndarray | None = None
    wrist_meas_quat: np.ndarray | None = None
    objects: dict | None = None


@dataclass
class LoopStats:
    """Achieved rate (ticks/s, over the last ~1 s), last tick timings (ms per stage).

    stream_dropped: stream samples that arrived more than `stream_timeout_s` before the loop
    saw them (never commanded); stream_latency_ms / _p99_ms: ms from a stream sample's arrival
    to the end of the command that first sent it, the last one and the 99th percentile of the
    last `LATENCY_WINDOW` (None before the first).
    """

    ticks: int = 0
    rate_hz: float = 0.0
    timings_ms: dict = field(default_factory=dict)
    frames_recorded: int = 0
    overruns: int = 0
    stream_dropped: int = 0
    stream_latency_ms: float | None = None
    stream_latency_p99_ms: float | None = None


class ControlLoop:
    """Owns `hand` (and `scene`, when given, whose `step` commands and advances the sim).

    hand:   any `Hand`; a simulated one (`hand.sim` not None) gets the wrist target and,
            with no scene, is stepped after each command; a real one only `command`/`read`.
    scene:  optional `scenes.Scene` whose `hand` is `hand`.
    clock:  monotonic seconds; injectable so tests can drive the watchdog.
    """

    def __init__(self, hand: Hand, cfg: LoopConfig = LoopConfig(), *, scene=None, clock=time.monotonic):
        if cfg.hz <= 0:
            raise LoopError(f"control rate must be > 0 Hz, got {cfg.hz}")
        self.hand = hand
        self.spec = hand.spec
        self.cfg = cfg
        self.scene = scene
        self.clock = clock
        self.max_step = float(cfg.max_step_rad if cfg.max_step_rad is not None else self.spec.max_step_rad)
        self._lock = threading.Lock()  # guards the operator-side fields below
        self._rec_lock = threading.Lock()  # guards the attached recorder
        state = hand.read()
        self._state = state
        q0 = self.spec.clip(np.asarray(state.q, dtype=np.float64))
        self._q_cmd = q0.copy()  # latest operator command (written by UI / stream)
        self._q_cmd_source = "init"
        self._q_cmd_prev = q0.copy()
        self._q_sent = q0.copy()
        self._wrist: tuple[np.ndarray, np.ndarray] | None = None
        self._streams: list = []  # objects with latest() -> (arrival stamp, q_cmd) | None
        self._stream_seen: dict[int, float] = {}
        self._stream_clock_warned: set[int] = set()
        self._last_stream_arrival: float | None = None  # loop clock, s: the commanded sample's
        self._latency_stamp: float | None = None  # arrival of a sample not yet sent
        self._latencies: collections.deque[float] = collections.deque(maxlen=LATENCY_WINDOW)
        self._ui_latencies: collections.deque[float] = collections.deque(maxlen=LATENCY_WINDOW)
        self._lat_lock = threading.Lock()  # the latency windows are copied from the UI thread
        self._ui_stamp: float | None = None  # arrival of a UI command not yet sent
        self._stream_holding = False
        # the model-free modes are always there; the CRP modes come with a checkpoint (set_assist)
        self._assists: dict[str, Assist] = {
            RETARGETING: Retargeting(),
            CURRENT_GUARD: CurrentGuard(self.spec, hz=cfg.hz),
        }
        self._mode = RETARGETING
        self._mode_request: str | None = None
        self._estop_request: bool | None = None
        self._estop = False
        self._hold_q: np.ndarray | None = None  # E-stop / mode-error hold target
        self._mode_failures = 0
        self._pending_events: list[str] = []
        self._recorder = None
        self._frame_fn: Callable[[TickRecord], object] | None = None
        self.sinks: list[Callable[[TickRecord], None]] = []  # called every tick, must be quick
        self.warnings: collections.deque[str] = collections.deque(maxlen=cfg.warnings_kept)
        self.stats = LoopStats()
        self._tick_walls: collections.deque[float] = collections.deque(maxlen=max(2, int(cfg.hz) + 1))
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.last_record: TickRecord | None = None
        self.error: BaseException | None = None  # set if the thread died
        self.hand_error: HandError | None = None  # the hand is lost and held (until reconnected)
        self._reconnect = threading.Event()
        self._scene_reset: int | None = None  # a seed: reset the scene at the next tick
        self._link = LinkWatch(hand, cfg.link_window_s, cfg.link_repeat_s)

    # --- operator side (any thread): only record the wish ------------------------------
    def set_command(self, q_cmd, source: str = "ui", arrival: float | None = None) -> None:
        """Record the operator's joint command (n,) rad; the loop uses the latest one.

        arrival: s on the loop's clock when the input behind it arrived (a slider's message; None:
        now); a "ui" command's arrival -> the end of the tick that sends it is its latency."""
        q = np.asarray(q_cmd, dtype=np.float64)
        if q.shape != (self.spec.n_joints,):
            raise LoopError(f"command has shape {q.shape}, expected ({self.spec.n_joints},)")
        if not np.all(np.isfinite(q)):
            bad = [self.spec.joint_names[i] for i in np.flatnonzero(~np.isfinite(q))]
            raise LoopError(f"non-finite command for joints {bad}")
        with self._lock:
            self._q_cmd = self.spec.clip(q)
            self._q_cmd_source = source
            if source == "ui":
                self._ui_stamp = self.clock() if arrival is None else float(arrival)

    def set_wrist(self, pos, quat_wxyz) -> None:
        """Record the wrist target: pos (3,) m, quat (4,) wxyz, world frame."""
        p = np.asarray(pos, dtype=np.float64)
        q = np.asarray(quat_wxyz, dtype=np.float64)
        if p.shape != (3,) or q.shape != (4,) or not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
            raise LoopError(f"wrist target needs finite pos (3,) and quat (4,), got {p.shape}, {q.shape}")
        norm = np.linalg.norm(q)
        if norm < 1e-9:
            raise LoopError("wrist quaternion has zero norm")
        with self._lock:
            self._wrist = (p.copy(), q / norm)

    def add_stream(self, stream) -> None:
        """Poll `stream.latest() -> (stamp, q_cmd) | None` every tick; a new stamp becomes the command.

        stamp: s on the loop's clock (`time.monotonic()` unless injected) when the sample's input
        *arrived* (a message's arrival, not the end of the work on it): the watchdog ages the
        command from it, and a sample older than `stream_timeout_s` when first seen is dropped.
        """
        with self._lock:
            self._streams.append(stream)

    @property
    def q_cmd(self) -> np.ndarray:
        with self._lock:
            return self._q_cmd.copy()

    @property
    def q_sent(self) -> np.ndarray:
        return self._q_sent.copy()

    @property
    def state(self) -> HandState:
        return self._state

    @property
    def mode(self) -> str:
        return self._mode

    @property
    def estop(self) -> bool:
        return self._estop if self._estop_request is None else self._estop_request

    def set_assist(self, name: str, assist: Assist) -> None:
        """Register (or replace) the mode object behind `name`."""
        if name not in MODES:
            raise AssistError(f"unknown mode {name!r}; modes: {list(MODES)}")
        with self._lock:
            self._assists[name] = assist
            if name == self._mode:  # a new checkpoint for the running mode: switch bumplessly
                self._mode_request = name

    def active_assist(self) -> Assist:
        """The mode object running now (its `name` is `mode`, its `checkpoint` the file behind it)."""
        with self._lock:
            return self._assists[self._mode]

    def available_modes(self) -> list[str]:
        with self._lock:
            return [m for m in MODES if m in self._assists]

    def set_mode(self, name: str) -> None:
        """Ask for mode `name` from the next tick on (bumpless)."""
        with self._lock:
            if name not in self._assists:
                have = [m for m in MODES if m in self._assists]
                raise AssistError(f"mode {name!r} is not available; available: {have}")
            self._mode_request = name

    def set_estop(self, on: bool) -> None:
        with self._lock:
            self._estop_request = bool(on)

    def log_event(self, text: str) -> None:
        """A text event (recording started, ...) carried by the next tick's record."""
        with self._lock:
            self._pending_events.append(text)

    def warn(self, text: str) -> None:
        self.warnings.append(f"{time.strftime('%H:%M:%S')} {text}")
        self.log_event(f"WARNING: {text}")

    def attach_recorder(self, recorder, frame_fn: Callable[[TickRecord], object | None]) -> None:
        """From the next tick on, `recorder.add_frame(frame_fn(record))` every tick where
        `frame_fn` (called on the loop thread) returns a frame rather than None."""
        with self._rec_lock:
            self._recorder = recorder
            self._frame_fn = frame_fn
            self.stats.frames_recorded = 0

    def detach_recorder(self):
        """Stop feeding the recorder; returns it (the caller stops it, off the loop thread)."""
        with self._rec_lock:
            rec, self._recorder, self._frame_fn = self._recorder, None, None
        return rec

    # --- the tick ----------------------------------------------------------------------
    def _poll_streams(self, now: float) -> None:
        for stream in self._streams:
            try:
                latest = stream.latest()
            except Exception as exc:  # a broken stream must not stop the loop
                self.warn(f"stream {type(stream).__name__} failed: {exc}")
                continue
            if latest is None:
                continue
            stamp, q = latest
            if self._stream_seen.get(id(stream)) == stamp:
                continue
            self._stream_seen[id(stream)] = stamp
            age = now - float(stamp)
            if age < -FUTURE_STAMP_S:  # not an arrival time on our clock: nothing to age it by
                if id(stream) not in self._stream_clock_warned:
                    self._stream_clock_warned.add(id(stream))
                    self.warn(
                        f"stream {type(stream).__name__}: stamp {stamp} is {-age:.1f} s ahead of the loop's "
                        "clock; stamps must be arrival times on it (time.monotonic); ignoring its samples"
                    )
                continue
            if age > self.cfg.stream_timeout_s:  # already stale: commanding it would defeat the watchdog
                self.stats.stream_dropped += 1
                continue
            try:
                self.set_command(q, source="stream")
            except LoopError as exc:
                self.warn(f"stream command rejected: {exc}")
                continue
            self._last_stream_arrival = float(stamp)
            self._latency_stamp = float(stamp)

    def _apply_requests(self, events: list[str]) -> None:
        with self._lock:
            mode_req, self._mode_request = self._mode_request, None
            estop_req, self._estop_request = self._estop_request, None
            events.extend(self._pending_events)
            self._pending_events.clear()
        if estop_req is not None and estop_req != self._estop:
            self._estop = estop_req
            if estop_req:
                self._hold_q = self.spec.clip(np.asarray(self._state.q, dtype=np.float64))
                events.append("E-stop engaged")
            else:
                # re-synchronise: the hand starts again from where it is, not toward whatever was
                # commanded while it was stopped (a stream's next sample is rate-limited from here)
                q0 = self.spec.clip(np.asarray(self._state.q, dtype=np.float64))
                with self._lock:
                    self._q_cmd = q0.copy()
                    self._q_cmd_source = "estop_release"
                self._q_cmd_prev = q0.copy()
                self._hold_q = None
                self._assists[self._mode].reset()
                events.append("E-stop released (command re-synchronised to the measured position)")
        if mode_req is not None:
            self._assists[mode_req].reset()  # bumpless: history restarts, clamp keeps continuity
            if mode_req != self._mode:
                events.append(f"mode: {self._mode} -> {mode_req}")
            self._mode = mode_req
            self._mode_failures = 0
            self._hold_q = None if not self._estop else self._hold_q

    def _run_mode(self, q_cmd: np.ndarray) -> tuple[np.ndarray, np.ndarray, str]:
        """(q_target before the per-tick clamp, raw mode output, hold reason)."""
        n = self.spec.n_joints
        nan = np.full(n, np.nan)
        if self._estop:
            return self._hold_q, nan, "estop"
        assist = self._assists[self._mode]
        try:
            wrist = None if self.hand.sim is None else self.hand.sim.wrist_pose()
            out = np.asarray(assist(self._state, q_cmd, wrist=wrist), dtype=np.float64)
            if out.shape != (n,):
                raise AssistError(f"mode {self._mode} returned shape {out.shape}, expected ({n},)")
            if not np.all(np.isfinite(out)):
                raise AssistError(f"mode {self._mode} returned non-finite targets")
        except Exception as exc:
            return self._mode_failed(exc), nan, "mode_error"
        if self._mode_failures:
            self._mode_failures = 0
            self._hold_q = None
        return out, out, ""

    def _mode_failed(self, exc: BaseException) -> np.ndarray:
        self._mode_failures += 1
        if self._hold_q is None:
            self._hold_q = self.spec.clip(np.asarray(self._state.q, dtype=np.float64))
        self.warn(f"mode {self._mode!r} failed ({type(exc).__name__}: {exc}); holding position")
        try:
            self._assists[self._mode].reset()
        except Exception as reset_exc:  # a mode that cannot even reset is still held
            self.warn(f"mode {self._mode!r} reset failed: {reset_exc}")
        if self._mode_failures >= self.cfg.fallback_after and self._mode != RETARGETING:
            self.warn(f"fell back to {RETARGETING} after {self._mode_failures} failures of {self._mode!r}")
            self.log_event(f"mode: {self._mode} -> {RETARGETING} (fallback)")
            self._mode = RETARGETING
            self._mode_failures = 0
        return self._hold_q

    def _clamp(self, target: np.ndarray) -> np.ndarray:
        q = self.spec.clip(target)
        q = self._q_sent + np.clip(q - self._q_sent, -self.max_step, self.max_step)
        return self.spec.clip(q)

    def request_scene_reset(self, seed: int) -> None:
        """Ask for `scene.reset(seed)` (any thread); the next tick does it on the loop thread and
        restarts from the measured position with the wrist back where the scene put it."""
        if self.scene is None:
            raise LoopError("no scene to reset (a bare or real hand)")
        with self._lock:
            self._scene_reset = int(seed)

    def _reset_scene(self, seed: int) -> None:
        self.scene.reset(seed)
        with self._lock:
            self._wrist = None  # the scene's own wrist target
        self._restart_from(self.hand.read(), "reset")
        self.log_event(f"scene reset (seed {seed})")

    def _restart_from(self, state: HandState, source: str) -> None:
        """Command, its history and the sent target restart from the measured position (a
        reconnect, a scene reset); the running mode restarts its history."""
        q0 = self.spec.clip(np.asarray(state.q, dtype=np.float64))
        with self._lock:
            self._q_cmd = q0.copy()
            self._q_cmd_source = source
        self._state = state
        self._q_cmd_prev = q0.copy()
        self._q_sent = q0.copy()
        self._hold_q = q0.copy() if self._estop else None
        self._assists[self._mode].reset()

    def request_reconnect(self) -> None:
        """Ask for `Hand.reconnect()` (any thread); the next tick tries it while the hand is lost."""
        self._reconnect.set()

    def _lose_hand(self, exc: HandError) -> None:
        self.hand_error = exc
        self.warn(f"hand lost, nothing is sent until Reconnect: {exc}")
        with self._rec_lock:
            if self._recorder is not None:
                self._recorder, self._frame_fn = None, None
                self.warn("recording stopped: the hand was lost (stop the take, then keep or discard it)")

    def _reconnect_hand(self) -> None:
        """Reconnect and restart from the measured position; raises HandError if that fails."""
        try:
            self.hand.reconnect()
            state = self.hand.read()
        except HandError as exc:
            self.hand_error = exc
            self.warn(f"reconnect failed: {exc}")
            raise
        self._restart_from(state, "reconnect")
        self.hand_error = None
        self.log_event("hand reconnected")

    def step_once(self) -> TickRecord:
        """One tick, unpaced. Returns its record. While the hand is lost it raises `hand_error`,
        unless a reconnect was requested: then it reconnects first."""
        if self.hand_error is not None:
            if not self._reconnect.is_set():
                raise self.hand_error
            self._reconnect.clear()
            self._reconnect_hand()
        self._reconnect.clear()
        with self._lock:
            seed, self._scene_reset = self._scene_reset, None
        if seed is not None:
            self._reset_scene(seed)
        t0 = time.perf_counter()
        timings: dict[str, float] = {}
        events: list[str] = []
        now = self.clock()
        self._poll_streams(now)
        self._apply_requests(events)
        with self._lock:
            q_cmd = self._q_cmd.copy()
            source = self._q_cmd_source
            wrist = self._wrist
            ui_stamp, self._ui_stamp = self._ui_stamp, None
        held = ""
        stale = (
            source == "stream"
            and self._last_stream_arrival is not None
            and now - self._last_stream_arrival > self.cfg.stream_timeout_s
        )
        if stale != self._stream_holding:
            self._stream_holding = stale
            if stale:
                self.warn(
                    f"stream input quiet for > {self.cfg.stream_timeout_s * 1e3:.0f} ms; holding target"
                )
            else:
                self._assists[self._mode].reset()
                events.append("stream resumed")
        intent = q_cmd - self._q_cmd_prev
        self._q_cmd_prev = q_cmd
        t1 = time.perf_counter()
        timings["input"] = (t1 - t0) * 1e3

        if stale and not self._estop:
            target, q_mode, held = self._q_sent, np.full(self.spec.n_joints, np.nan), "watchdog"
        else:
            target, q_mode, held = self._run_mode(q_cmd)
        # E-stop freezes at once (the measured position is where the hand already is);
        # everything else moves at most max_step per tick.
        q_ref = self.spec.clip(target) if held == "estop" else self._clamp(target)
        if not np.all(np.isfinite(q_ref)):  # unreachable by construction; the last line of defence
            self.warn("non-finite target after clamping; holding previous target")
            q_ref, held = self._q_sent.copy(), "bad_output"
        t2 = time.perf_counter()
        timings["policy"] = (t2 - t1) * 1e3

        try:
            q_sent, wrist = self._send(q_ref, wrist)
            self._q_sent = q_sent
            if self._latency_stamp is not None:  # a new stream sample was polled this tick
                if source == "stream" and not held:  # and went out (not held, not overridden by the UI)
                    self._record_latency(self.clock() - self._latency_stamp)
                self._latency_stamp = None
            if ui_stamp is not None and source == "ui" and not held:
                with self._lat_lock:
                    self._ui_latencies.append((self.clock() - ui_stamp) * 1e3)
            state = self.hand.read()
        except HandError as exc:
            self._lose_hand(exc)
            raise
        self._state = state
        link = self._link.check(self.clock())
        if link is not None:
            self.warn(link)
        sim = self.hand.sim
        forces = None if sim is None else np.asarray(sim.fingertip_forces(), dtype=np.float64)
        wrist_meas = (None, None) if sim is None else sim.wrist_pose()
        objects = None if self.scene is None else self.scene.ground_truth()
        t3 = time.perf_counter()
        timings["physics"] = (t3 - t2) * 1e3

        record = TickRecord(
            tick=self.stats.ticks,
            wall=self.clock(),
            state=state,
            q_cmd=q_cmd,
            intent=intent,
            q_ref=q_sent,
            q_mode=q_mode,
            mode=self._mode,
            held=held,
            wrist_pos=None if wrist is None else wrist[0],
            wrist_quat=None if wrist is None else wrist[1],
            forces=forces,
            timings=timings,
            events=tuple(events),
            wrist_meas_pos=wrist_meas[0],
            wrist_meas_quat=wrist_meas[1],
            objects=objects,
        )
        self._feed_sinks(record, timings)
        self.last_record = record
        self.stats.ticks += 1
        self.stats.timings_ms = dict(timings, total=(time.perf_counter() - t0) * 1e3)
        return record

    def _record_latency(self, seconds: float) -> None:
        """A stream sample's arrival -> command sent (the tick that first used it)."""
        with self._lat_lock:
            self._latencies.append(seconds * 1e3)
            self.stats.stream_latency_ms = seconds * 1e3
            self.stats.stream_latency_p99_ms = float(np.percentile(self._latencies, 99))

    def latency_samples(self) -> dict[str, np.ndarray]:
        """Copies of the recent input-to-command latencies, ms: {"ui": ..., "stream": ...} (any thread)."""
        with self._lat_lock:
            return {"ui": np.array(self._ui_latencies), "stream": np.array(self._latencies)}

    def _send(self, q_ref: np.ndarray, wrist):
        """Command (and in sim advance); returns (q_sent, wrist target sent or None)."""
        sim = self.hand.sim
        if sim is None:  # a real hand has no wrist to send a target to
            return np.asarray(self.hand.command(q_ref), dtype=np.float64), None
        if wrist is None:
            wrist = sim.wrist_target()  # hold the wrist where its target is
        if self.scene is not None:
            from scenes.base import SceneCommand

            pos, quat = wrist
            cmd = SceneCommand(q_ref=q_ref, wrist_pos=np.asarray(pos), wrist_quat=np.asarray(quat))
            return np.asarray(self.scene.step(cmd), dtype=np.float64), wrist
        sim.set_wrist_target(*wrist)
        q_sent = np.asarray(self.hand.command(q_ref), dtype=np.float64)
        sim.step()
        return q_sent, wrist

    def _feed_sinks(self, record: TickRecord, timings: dict) -> None:
        t = time.perf_counter()
        tele = 0.0
        for sink in self.sinks:
            ts = time.perf_counter()
            try:
                sink(record)
            except Exception as exc:  # a display problem must never stop the hand's loop
                self.warn(f"tick sink {getattr(sink, '__qualname__', sink)} failed: {exc}")
            if getattr(sink, "stage", "telemetry") == "telemetry":
                tele += time.perf_counter() - ts
        timings["telemetry"] = tele * 1e3
        timings["ui"] = (time.perf_counter() - t - tele) * 1e3
        t = time.perf_counter()
        with self._rec_lock:
            if self._recorder is not None:
                try:
                    frame = self._frame_fn(record)
                    if frame is not None:  # a frame function may need a tick before its first frame
                        self._recorder.add_frame(frame)
                        self.stats.frames_recorded += 1
                except Exception as exc:  # recording stops; the hand keeps going
                    self._recorder = None
                    self.warn(f"recording stopped: {type(exc).__name__}: {exc}")
        timings["recording"] = (time.perf_counter() - t) * 1e3

    def run_for(self, ticks: int) -> list[TickRecord]:
        """`ticks` unpaced ticks (tests, benchmarks)."""
        return [self.step_once() for _ in range(ticks)]

    # --- the paced thread --------------------------------------------------------------
    def start(self) -> None:
        if self._thread is not None:
            raise LoopError("control loop already running")
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="control-loop", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _run(self) -> None:
        period = 1.0 / self.cfg.hz
        next_t = time.perf_counter()
        try:
            while not self._stop.is_set():
                if self.hand_error is not None and not self._reconnect.is_set():
                    self._stop.wait(period)  # held: nothing to send until Reconnect
                    next_t = time.perf_counter()
                    continue
                try:
                    self.step_once()
                except HandError:  # recorded in hand_error; the hand holds itself
                    next_t = time.perf_counter()
                    continue
                self._tick_walls.append(time.perf_counter())
                if len(self._tick_walls) >= 2:
                    span = self._tick_walls[-1] - self._tick_walls[0]
                    self.stats.rate_hz = (len(self._tick_walls) - 1) / span if span > 0 else 0.0
                next_t += period
                delay = next_t - time.perf_counter()
                if delay > 0:
                    self._stop.wait(delay)
                elif delay < -period:  # fell behind by a whole tick: resync, no catch-up burst
                    self.stats.overruns += 1
                    next_t = time.perf_counter()
        except BaseException as exc:  # surfaced in the UI status; the hand is then left as it was
            self.error = exc
            self.warn(f"control loop stopped: {type(exc).__name__}: {exc}")
            raise
