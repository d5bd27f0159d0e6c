"""What the hand feels, as the studio shows it: pure logic, no GUI (tested on its own).

- `Ring`: a bounded ring buffer of fixed-width rows (the live plots' last few seconds);
- `finger_mean_matrix`: (n,) joint values -> (n_fingers,) per-finger means as one matrix product;
- `OverrideWatch`: when, and by how much, the target sent departs from the operator's command
  for longer than a grace period (an assist holding the hand against the command);
- `ObjectWatch`: one object's state from the simulation's ground truth (intact / deforming /
  deformed / slipping / dropped, peak force);
- `latency_summary`: p50 / p99 of input-to-command latencies;
- `press_rgb`: a fingertip marker's colour for how hard the finger presses.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

OVERRIDE_RAD = 0.15  # finger-mean |q_ref - q_cmd| above this is the assist overriding the command
OVERRIDE_HOLD_S = 1.0  # ... once it lasts this long (a fast command lags by a few ticks of rate limit)
SLIP_MM = 5.0  # a held object sliding this far down relative to the wrist is slipping
IDLE_RGB = (150, 150, 150)
PRESS_RGB = (230, 30, 30)


class Ring:
    """The newest `capacity` rows of width `width` (float64); `append` is O(width), no allocation."""

    def __init__(self, capacity: int, width: int):
        if capacity < 1 or width < 1:
            raise ValueError(f"ring needs capacity >= 1 and width >= 1, got {capacity}, {width}")
        self._buf = np.zeros((capacity, width))
        self._next = 0
        self._count = 0

    @property
    def capacity(self) -> int:
        return self._buf.shape[0]

    def __len__(self) -> int:
        return self._count

    def append(self, row) -> None:
        self._buf[self._next] = row
        self._next = (self._next + 1) % self.capacity
        self._count = min(self._count + 1, self.capacity)

    def clear(self) -> None:
        self._next = self._count = 0

    def values(self) -> np.ndarray:
        """(len, width) copy, oldest row first."""
        if self._count < self.capacity:
            return self._buf[: self._count].copy()
        return np.concatenate([self._buf[self._next :], self._buf[: self._next]])


def finger_mean_matrix(fingers, n_joints: int) -> np.ndarray:
    """(n_fingers, n_joints): `M @ values` is each finger's mean over its joints (`spec.fingers`)."""
    m = np.zeros((len(fingers), n_joints))
    for i, (_, idx) in enumerate(fingers):
        m[i, list(idx)] = 1.0 / len(idx)
    return m


@dataclass(frozen=True)
class Override:
    """finger: name; delta_rad: finger-mean q_ref - q_cmd now (+: the hand is sent more closed than
    commanded); seconds: how long it has been over the threshold."""

    finger: str
    delta_rad: float
    seconds: float


class OverrideWatch:
    """Per finger: how far the target sent is from the command, and for how long past a threshold.

    Ticks where the loop held the target (E-stop, watchdog, a failed mode) are not the assist's
    doing: they restart the count.
    """

    def __init__(self, fingers, threshold_rad: float = OVERRIDE_RAD, hold_s: float = OVERRIDE_HOLD_S):
        self.names = [name for name, _ in fingers]
        self._mean = finger_mean_matrix(fingers, 1 + max(j for _, idx in fingers for j in idx))
        self.threshold = float(threshold_rad)
        self.hold_s = float(hold_s)
        self.delta = np.zeros(len(self.names))  # rad, finger-mean q_ref - q_cmd of the last tick
        self._since: list[float | None] = [None] * len(self.names)
        self._now = 0.0

    def update(self, wall: float, q_cmd: np.ndarray, q_ref: np.ndarray, held: str = "") -> None:
        """One tick: wall s (monotonic), q_cmd / q_ref (n,) rad, held: the loop's hold reason."""
        self._now = float(wall)
        self.delta = self._mean @ (np.asarray(q_ref) - np.asarray(q_cmd))
        for i, d in enumerate(self.delta):
            if held or abs(d) <= self.threshold:
                self._since[i] = None
            elif self._since[i] is None:
                self._since[i] = self._now

    def active(self) -> list[Override]:
        """The fingers overridden for longer than `hold_s` now."""
        out = []
        for name, d, since in zip(self.names, self.delta, self._since):
            if since is not None and self._now - since >= self.hold_s:
                out.append(Override(name, float(d), self._now - since))
        return out


INTACT, DEFORMING, DEFORMED, SLIPPING, DROPPED = "intact", "DEFORMING", "DEFORMED", "SLIPPING", "DROPPED"


class ObjectWatch:
    """One object's state from `Scene.ground_truth()` entries and the measured wrist height.

    Slipping is display-only sim ground truth: an object held off its support (contact force > 0,
    lifted) that has slid more than `slip_mm` down relative to the wrist since it was picked up.
    """

    def __init__(self, slip_mm: float = SLIP_MM):
        self.slip_mm = float(slip_mm)
        self.peak_n = 0.0
        self._ref: float | None = None  # object height - wrist height when the hold began, mm
        self.slip = 0.0  # mm slid since then

    def reset(self) -> None:
        self.peak_n, self._ref, self.slip = 0.0, None, 0.0

    def update(self, truth: dict, wrist_z_m: float | None = None) -> tuple[str, str]:
        """(`state`, `motion`) after one tick's `truth` ({"force_n", "set_mm", "deformed", ...})."""
        force = float(truth.get("force_n", 0.0))
        if "peak_force_n" in truth:  # the scene's own (a scene reset zeroes it)
            self.peak_n = float(truth["peak_force_n"])
        else:
            self.peak_n = max(self.peak_n, force)
        lift = truth.get("lift_mm")
        if lift is not None and wrist_z_m is not None and force > 0 and lift > 5.0:
            rel = float(lift) - 1e3 * float(wrist_z_m)
            self._ref = rel if self._ref is None else max(self._ref, rel)
            self.slip = self._ref - rel
        elif force == 0:
            self._ref, self.slip = None, 0.0
        return self.state(truth), self.motion(truth)

    @staticmethod
    def state(truth: dict) -> str:
        """intact, DEFORMING (being crushed further now) or DEFORMED (a permanent set)."""
        if truth.get("deforming"):
            return DEFORMING
        return DEFORMED if truth.get("deformed") else INTACT

    def motion(self, truth: dict) -> str:
        """ "", SLIPPING (sliding through the grip) or DROPPED."""
        if truth.get("dropped"):
            return DROPPED
        return SLIPPING if self.slip > self.slip_mm else ""


def latency_summary(samples_ms: np.ndarray) -> str:
    """ "p50 3 ms · p99 31 ms (n 120)" of the samples, or "" when there are none."""
    s = np.asarray(samples_ms, dtype=np.float64)
    if s.size == 0:
        return ""
    p50, p99 = np.percentile(s, [50, 99])
    return f"p50 {p50:.0f} ms · p99 {p99:.0f} ms (n {s.size})"


def press_rgb(value: float, full_scale: float, levels: int = 8) -> tuple[int, int, int]:
    """Marker colour: grey at 0, red at `full_scale` and above, in `levels` steps (so a colour
    only changes, and is only sent to the browser, when the press changes visibly). The square
    root makes a light touch already plain to see."""
    if not np.isfinite(value) or full_scale <= 0:
        return IDLE_RGB
    x = float(np.sqrt(np.clip(abs(value) / full_scale, 0.0, 1.0)))
    x = np.ceil(x * levels) / levels if x > 0.02 else 0.0
    return tuple(int(round(a + x * (b - a))) for a, b in zip(IDLE_RGB, PRESS_RGB))
