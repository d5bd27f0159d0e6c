"""Unitree Dex3-1 over DDS (CycloneDDS): `Dex3Hand(spec, iface="eth0")` or `Dex3Hand(config=Dex3Config(...))`.

Publishes `HandCmd_` on rt/dex3/<side>/cmd and reads `HandState_` from
rt/dex3/<side>/state (types in `hands.real.dex3_types`, wire-compatible with
Unitree SDK2). Motor i is joint i of the spec (thumb_0 .. index_1).

- current channel: `tau_est` (N*m), as the spec's current_unit says;
- each command carries kp/kd from the spec (or the config) and the mode
  byte id | status 0x01 << 4 with the timeout bit clear;
- targets are clipped to the limits *as float32*, so the value on the wire
  never rounds outside a limit;
- states are taken by a DDS listener as they arrive (age = time since
  arrival, stamp = arrival time, time.monotonic());
- `read()` returns the newest state; one older than `stale_after_s` counts
  in stats['stale_reads'], none for `lost_after_s` raises HandError and
  holds the hand (the last safe target is sent once more, then command()
  raises);
- `close()` sends a safe stop (timeout bit set, kp = kd = 0) and is idempotent.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, replace

import numpy as np

from hands.base import Hand, HandState
from hands.errors import HandError, SpecMismatchError
from hands.real import dex3_types as t
from hands.spec import HandSpec, get_hand


@dataclass(frozen=True)
class Dex3Config:
    """side: "left" | "right"; iface: network interface to the hand (None: CycloneDDS defaults);
    domain_id: DDS domain (Unitree uses 0); kp/kd: None takes the spec's gains (N*m/rad, N*m*s/rad);
    connect_timeout_s: wait for the first state; stale_after_s / lost_after_s: see module doc."""

    side: str = "left"
    iface: str | None = None
    domain_id: int = 0
    kp: tuple[float, ...] | None = None
    kd: tuple[float, ...] | None = None
    connect_timeout_s: float = 2.0
    stale_after_s: float = 0.1
    lost_after_s: float = 0.5
    safe_stop_repeats: int = 3


def float32_inside(q: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """q (n,) as float32, each value nudged one ulp inward where float32 rounding left [lower, upper]."""
    q32 = np.clip(q, lower, upper).astype(np.float32)
    hi = q32.astype(np.float64) > upper
    q32[hi] = np.nextafter(q32[hi], np.float32(-np.inf))
    lo = q32.astype(np.float64) < lower
    q32[lo] = np.nextafter(q32[lo], np.float32(np.inf))
    return q32


class Dex3Hand(Hand):
    """`Hand` over Unitree's DDS topics for one Dex3-1."""

    fault_counters = ("stale_reads",)  # the loop warns when these rise (hands.base.Hand)

    def __init__(
        self,
        spec: HandSpec | None = None,
        config: Dex3Config | None = None,
        *,
        iface: str | None = None,
        domain_id: int | None = None,
    ) -> None:
        """config None: `Dex3Config(side=spec.side)` (left without a spec); `iface` / `domain_id`
        (when given) override the config's, so `Dex3Hand(spec, iface="eth0")` drives spec's side."""
        from cyclonedds.core import Listener, Qos
        from cyclonedds.domain import DomainParticipant
        from cyclonedds.pub import DataWriter
        from cyclonedds.qos import Policy
        from cyclonedds.sub import DataReader
        from cyclonedds.topic import Topic
        from cyclonedds.util import duration

        if config is None:
            config = Dex3Config(side=spec.side if spec is not None else "left")
        if iface is not None:
            config = replace(config, iface=iface)
        if domain_id is not None:
            config = replace(config, domain_id=domain_id)
        self.spec = spec if spec is not None else get_hand(f"dex3_{config.side}")
        if self.spec.name != f"dex3_{config.side}":
            raise SpecMismatchError(f"Dex3Hand: spec {self.spec.name} does not match side {config.side!r}")
        n = self.spec.n_joints
        if n != t.N_MOTORS:
            raise SpecMismatchError(
                f"Dex3Hand: spec {self.spec.name} has {n} joints, the hand has {t.N_MOTORS}"
            )
        self.config = config
        self.kp = np.asarray(config.kp if config.kp is not None else self.spec.kp, dtype=np.float64)
        self.kd = np.asarray(config.kd if config.kd is not None else self.spec.kd, dtype=np.float64)
        for name, g in (("kp", self.kp), ("kd", self.kd)):
            if g.shape != (n,) or not np.all(np.isfinite(g)) or np.any(g < 0):
                raise ValueError(f"Dex3Config.{name} must be {n} finite values >= 0, got {g.tolist()}")
        self.stats: dict[str, int] = dict.fromkeys(("ticks", "reads", "states", "stale_reads", "writes"), 0)
        self._closed = False
        self._held: HandError | None = None
        self._where = (
            f"{t.state_topic(config.side)} (DDS domain {config.domain_id}, iface {config.iface or 'default'})"
        )
        t.open_domain(config.domain_id, t.dds_config(config.iface))
        self._dp = DomainParticipant(config.domain_id)
        # A reliable writer and a best-effort reader match peers of either kind (Unitree's included).
        wqos = Qos(Policy.Reliability.Reliable(duration(milliseconds=10)), Policy.History.KeepLast(1))
        rqos = Qos(Policy.Reliability.BestEffort, Policy.History.KeepLast(1))
        self._writer = DataWriter(self._dp, Topic(self._dp, t.cmd_topic(config.side), t.HandCmd_), qos=wqos)
        self._last: HandState | None = None
        self._last_rx = 0.0
        # Samples are taken as they arrive (a DDS listener thread), so a state's age is measured
        # from its arrival, not from when read() happened to look.
        self._rx_lock = threading.Lock()
        self._rx: tuple[object, float, int] | None = None  # newest HandState_, arrival, count
        self._rx_error: SpecMismatchError | None = None
        self._reader = DataReader(
            self._dp,
            Topic(self._dp, t.state_topic(config.side), t.HandState_),
            qos=rqos,
            listener=Listener(on_data_available=self._on_state),
        )
        self._last_sent: np.ndarray | None = None
        try:
            self._wait_for_first_state()
        except BaseException:
            # Not left to the garbage collector: the listener's bound method makes this hand a
            # reference cycle, cyclonedds-python never deletes entities collected in one, and the
            # leaked reader's listener then fired into freed ctypes callbacks when the Domain was
            # deleted at exit (a segfault after a green test run).
            self._closed = True
            self._release_dds()
            raise

    def _wait_for_first_state(self) -> None:
        """Block until the listener has a HandState_ (HandError after connect_timeout_s)."""
        config = self.config
        deadline = time.monotonic() + config.connect_timeout_s
        while self._poll() is None:  # raises SpecMismatchError for a state of the wrong size
            if time.monotonic() > deadline:
                raise HandError(
                    f"Dex3 {config.side}: no HandState_ on {self._where} within "
                    f"{config.connect_timeout_s:.1f} s (hand powered? right side, interface and domain?)"
                )
            time.sleep(0.005)

    def _on_state(self, reader) -> None:
        """DDS listener thread: take every waiting sample, keep the newest with its arrival time."""
        from cyclonedds.core import DDSException

        if self._closed:
            return  # a sample arriving while close() deletes the reader: nobody reads it any more
        try:
            taken = reader.take(N=16)
        except DDSException:
            if self._closed:  # close() deleted the reader between the check and the take
                return
            raise
        # InvalidSample entries (a writer went away) carry no data
        samples = [x for x in taken if hasattr(x, "motor_state")]
        if not samples:
            return
        now = time.monotonic()
        msg = samples[-1]
        with self._rx_lock:
            if len(msg.motor_state) < t.N_MOTORS:
                self._rx_error = SpecMismatchError(
                    f"Dex3 {self.config.side}: HandState_ on {self._where} has {len(msg.motor_state)} "
                    f"motor states, expected {t.N_MOTORS}"
                )
                return
            count = len(samples) + (self._rx[2] if self._rx is not None else 0)
            self._rx = (msg, now, count)

    def _poll(self) -> HandState | None:
        """The newest state received (None before the first)."""
        with self._rx_lock:
            rx, error = self._rx, self._rx_error
        if error is not None:
            raise error
        if rx is not None and rx[1] != self._last_rx:
            msg, arrival, count = rx
            ms = msg.motor_state[: t.N_MOTORS]
            self._last = HandState(
                stamp=arrival,
                q=np.array([m.q for m in ms], dtype=np.float64),
                dq=np.array([m.dq for m in ms], dtype=np.float64),
                current=np.array([m.tau_est for m in ms], dtype=np.float64),
            )
            self._last_rx = arrival
            self.stats["states"] = count
        return self._last

    def _check_alive(self) -> None:
        if self._held is not None:
            raise self._held
        if self._closed:
            raise HandError(f"Dex3 {self.config.side} is closed")

    def read(self) -> HandState:
        self._check_alive()
        state = self._poll()
        self.stats["reads"] += 1
        age = time.monotonic() - self._last_rx
        if age > self.config.lost_after_s:
            self._held = HandError(
                f"Dex3 {self.config.side}: no HandState_ on {self._where} for {age:.2f} s; "
                "the hand is held at its last safe target"
            )
            if self._last_sent is not None:
                self._publish(self._last_sent, self.kp, self.kd, timeout=False)
            raise self._held
        if age > self.config.stale_after_s:
            self.stats["stale_reads"] += 1
        return state

    def _publish(self, q32: np.ndarray, kp: np.ndarray, kd: np.ndarray, *, timeout: bool) -> None:
        cmds = [
            t.MotorCmd_(
                mode=t.mode_byte(i, t.STATUS_ENABLED, timeout=timeout),
                q=float(q32[i]),
                dq=0.0,
                tau=0.0,
                kp=float(kp[i]),
                kd=float(kd[i]),
            )
            for i in range(t.N_MOTORS)
        ]
        self._writer.write(t.HandCmd_(motor_cmd=cmds))
        self.stats["writes"] += 1

    def command(self, q_ref: np.ndarray) -> np.ndarray:
        self._check_alive()
        q = self._checked_target(q_ref)
        q32 = float32_inside(q, self.spec.lower_array, self.spec.upper_array)
        self._publish(q32, self.kp, self.kd, timeout=False)
        self._last_sent = q32
        self.stats["ticks"] += 1
        return q32.astype(np.float64)

    def _release_dds(self) -> None:
        """Delete the participant (and its reader, writer and listener): no DDS listener thread
        may outlive the hand."""
        dp, self._dp, self._reader, self._writer = self._dp, None, None, None
        t.release(dp)

    def close(self) -> None:
        """Safe stop: timeout bit set and kp = kd = 0 on every motor (sent a few times: best effort QoS)."""
        if self._closed:
            return
        self._closed = True
        q = self._last_sent if self._last_sent is not None else np.zeros(t.N_MOTORS, dtype=np.float32)
        zeros = np.zeros(t.N_MOTORS)
        try:
            for _ in range(self.config.safe_stop_repeats):
                self._publish(q, zeros, zeros, timeout=True)
                time.sleep(0.005)
        finally:
            self._release_dds()
