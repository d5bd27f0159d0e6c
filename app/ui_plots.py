"""The studio's live plots: the last few seconds of what each finger is told, sent and feels.

`FeelSink` is a tick sink (loop thread, cheap): one row of per-finger means per tick into a
bounded `Ring` (only while plots are on), and, always, the override and object watches the
status panel reads. `LivePlots` owns viser's uPlot elements and redraws them from the ring at
`PLOT_HZ`, on the UI refresh thread, never on the loop's.

Per finger: the operator's command q_cmd, the target sent q_ref (the CRP when a CRP mode runs),
the measured q (rad, means over the finger's joints) and the raw motor current. In simulation,
also the fingertip contact forces and the object's permanent set, labelled simulation ground
truth: no model and no operator input ever sees them.
"""

from __future__ import annotations

import threading

import numpy as np

from app.feel import ObjectWatch, OverrideWatch, Ring, finger_mean_matrix

WINDOW_S = 5.0  # s of history shown
PLOT_HZ = 10.0  # redraws per second (independent of the control rate)
FORCE_FULL_N = 2.0  # a fingertip marker is fully red at this contact force (sim)
CMD_RGB, REF_RGB, MEAS_RGB = "#3f8fff", "#ff8c28", "#222222"
FINGER_RGB = ("#1f77b4", "#2ca02c", "#9467bd", "#d62728", "#8c564b", "#e377c2")
GROUND_TRUTH_LABEL = "simulation ground truth"


class FeelSink:
    """Tick sink: per-finger rows for the plots, override and object watches, fingertip press levels.

    spec: the hand; hz: control rate (sizes the ring to `window_s`); sim: forces / objects exist.
    Row layout (`columns`): t, then per finger q_cmd, q_ref, q, current, force, then set_mm and the
    hand's contact force on the first object.
    """

    stage = "ui"

    def __init__(self, spec, hz: float, sim: bool, window_s: float = WINDOW_S):
        self.spec = spec
        self.sim = sim
        self.fingers = spec.fingers
        self.nf = len(spec.fingers)
        self._mean = finger_mean_matrix(spec.fingers, spec.n_joints)  # (nf, n)
        self._tip_idx = [list(idx) for _, idx in spec.fingers]
        self.ring = Ring(int(window_s * hz) + 1, 1 + 5 * self.nf + 2)
        self.enabled = True
        self._lock = threading.Lock()  # ring: appended on the loop thread, copied on the UI thread
        self.overrides = OverrideWatch(spec.fingers)
        self.objects: dict[str, ObjectWatch] = {}
        self.object_states: dict[str, tuple[str, str]] = {}  # name -> (state, motion)
        self.levels = np.zeros(self.nf)  # 0..1 per finger: how hard it presses (markers)
        # current full scale per joint: the torque limit in current units
        self._i_full = np.asarray(spec.torque_limit) / np.asarray(spec.current.k_tau)

    def __call__(self, record) -> None:
        q_cmd, q_ref = record.q_cmd, record.q_ref
        self.overrides.update(record.wall, q_cmd, q_ref, record.held)
        current = np.asarray(record.state.current, dtype=np.float64)
        forces = None if record.forces is None else np.asarray(record.forces[: self.nf], dtype=np.float64)
        self.levels = self.press_levels(forces, current)
        set_mm = obj_force = 0.0
        if record.objects:
            wrist_z = None if record.wrist_meas_pos is None else float(record.wrist_meas_pos[2])
            for name, truth in record.objects.items():
                watch = self.objects.setdefault(name, ObjectWatch())
                self.object_states[name] = watch.update(truth, wrist_z)
            first = next(iter(record.objects.values()))
            set_mm, obj_force = float(first["set_mm"]), float(first["force_n"])
        if not self.enabled:
            return
        row = self.row(record.wall, q_cmd, q_ref, record.state.q, current, forces, set_mm, obj_force)
        with self._lock:
            self.ring.append(row)

    def press_levels(self, forces: np.ndarray | None, current: np.ndarray) -> np.ndarray:
        """(nf,) 0..1, how hard each finger presses: its fingertip force (sim, N) against
        `FORCE_FULL_N`, else (a real hand) its largest joint current against the torque limit's."""
        if forces is not None:
            return np.clip(np.asarray(forces)[: self.nf] / FORCE_FULL_N, 0.0, 1.0)
        frac = np.abs(current) / self._i_full
        return np.clip([frac[idx].max() for idx in self._tip_idx], 0.0, 1.0)

    def row(self, t, q_cmd, q_ref, q, current, forces, set_mm: float, obj_force: float) -> np.ndarray:
        """One row of the plots' layout (class docstring); forces None: zeros (a real hand)."""
        means = self._mean @ np.stack([q_cmd, q_ref, np.asarray(q), current], axis=1)  # (nf, 4)
        forces = np.zeros(self.nf) if forces is None else np.asarray(forces)[: self.nf]
        return np.concatenate([[t], means.T.ravel(), forces, [set_mm, obj_force]])

    def window(self) -> np.ndarray:
        """(rows, width) copy of the buffered rows, oldest first."""
        with self._lock:
            return self.ring.values()

    def column(self, rows: np.ndarray, what: str, finger: int = 0) -> np.ndarray:
        """One column of `window()` rows: what in q_cmd, q_ref, q, current, force, set_mm, obj_force."""
        block = ("q_cmd", "q_ref", "q", "current", "force")
        if what in block:
            return rows[:, 1 + block.index(what) * self.nf + finger]
        return rows[:, 1 + 5 * self.nf + ("set_mm", "obj_force").index(what)]

    def set_enabled(self, on: bool) -> None:
        self.enabled = bool(on)
        if not on:
            with self._lock:
                self.ring.clear()


def _series(label: str, rgb: str, dash: bool = False) -> dict:
    s = {"label": label, "stroke": rgb, "width": 1.5}
    if dash:
        s["dash"] = [6, 4]
    return s


class LivePlots:
    """The plots folder: a toggle and one uPlot per quantity, redrawn from `sink` at `PLOT_HZ`."""

    def __init__(self, gui, sink: FeelSink, spec, refresh_hz: float = 30.0, order: float | None = None):
        self.sink = sink
        self.spec = spec
        self.refresh_hz = float(refresh_hz)  # how often `refresh` is called
        self.redraws = 0  # completed rounds (every plot redrawn once)
        self._last = 0.0
        self._round: list = []  # plots still to redraw in this round
        self._rows = np.zeros((0, 1))
        x = {"label": "s"}
        empty = np.zeros(2)
        self.plots: dict[str, tuple[object, list]] = {}  # name -> (handle, [(what, finger)])
        # () -> rows in the sink's layout to draw instead of the live window (a take playing back,
        # its newest row the playhead), or None for the live window
        self.source = None
        with gui.add_folder("Live plots", order=order):
            self.toggle = gui.add_checkbox("Show plots", initial_value=True)
            self.toggle.on_update(self._on_toggle)
            self.note = gui.add_markdown(
                f"Last {WINDOW_S:g} s, means over each finger's joints, redrawn at {PLOT_HZ:g} Hz. "
                "Blue: your command q_cmd; orange dashed: the target sent q_ref (the CRP under a CRP "
                "mode): a gap between them is the assist overriding you; black: measured q."
            )
            for f, (finger, idx) in enumerate(spec.fingers):
                cols = [("q_cmd", f), ("q_ref", f), ("q", f)]
                # the finger's whole range, fixed: an auto-scaled axis blows a 1 mrad gap up to full height
                y = (
                    float(np.mean(np.asarray(spec.lower)[list(idx)])),
                    float(np.mean(np.asarray(spec.upper)[list(idx)])),
                )
                series = (
                    x,
                    _series("q_cmd", CMD_RGB),
                    _series("q_ref sent", REF_RGB, dash=True),
                    _series("q", MEAS_RGB),
                )
                self._add(gui, f"{finger} (rad)", cols, series, empty, y_range=y)
            cols = [("current", f) for f in range(len(spec.fingers))]
            series = (x, *(_series(n, FINGER_RGB[i % 6]) for i, (n, _) in enumerate(spec.fingers)))
            self._add(gui, f"Motor current ({spec.current_unit}, raw)", cols, series, empty)
            if sink.sim:
                cols = [("force", f) for f in range(len(spec.fingers))]
                self._add(gui, f"Fingertip contact force (N), {GROUND_TRUTH_LABEL}", cols, series, empty)
                cols = [("set_mm", 0), ("obj_force", 0)]
                series = (x, _series("set (mm)", "#d62728"), _series("contact (N)", "#555555"))
                self._add(gui, f"Object deformation, {GROUND_TRUTH_LABEL}", cols, series, empty)

    def _add(self, gui, title: str, cols, series, empty, y_range=None) -> None:
        y = {"auto": True} if y_range is None else {"range": list(y_range)}
        handle = gui.add_uplot(
            data=tuple(empty for _ in range(len(cols) + 1)),
            series=series,
            title=title,
            scales={"x": {"time": False}, "y": y},
            legend={"show": True},
            aspect=2.5,
        )
        self.plots[title] = (handle, cols)

    def _on_toggle(self, event) -> None:
        # display only (not the hand): any client may switch the plots; they switch for all
        if event.client_id is not None:
            self.set_on(bool(event.target.value))

    def set_on(self, on: bool) -> None:
        """Plots (and the sink's buffering) on or off."""
        self.sink.set_enabled(on)
        if self.toggle.value != on:
            self.toggle.value = on
        for handle, _ in self.plots.values():
            handle.visible = on

    def refresh(self, now: float) -> bool:
        """Called at `refresh_hz` (now: s, monotonic): every 1 / PLOT_HZ s a round redraws each plot
        once from one copy of the ring, spread over the calls of that period (a plot update holds
        the GIL ~0.5 ms; all of them at once would stall the control loop's thread for a few ms).
        True if it drew something."""
        if not self.sink.enabled:
            return False
        if now - self._last >= 1.0 / PLOT_HZ:
            rows = self.source() if self.source is not None else None
            rows = self.sink.window() if rows is None else rows
            if len(rows) >= 2:
                self._last, self._rows, self._round = now, rows, list(self.plots.values())
        if not self._round:
            return False
        per_call = max(1, int(np.ceil(len(self.plots) * PLOT_HZ / self.refresh_hz)))
        rows = self._rows
        t = rows[:, 0] - rows[-1, 0]  # s before the newest tick
        for handle, cols in self._round[:per_call]:
            handle.data = (t, *(self.sink.column(rows, what, f) for what, f in cols))
        del self._round[:per_call]
        if not self._round:
            self.redraws += 1
        return True
