"""app.feel and app.ui_plots' sink: the ring buffer, override and object watches, latency stats,
marker colours, the status lines built from them, the shortcut script's wiring."""

from __future__ import annotations

import numpy as np
import pytest

from app.feel import (
    DEFORMED,
    DEFORMING,
    DROPPED,
    IDLE_RGB,
    INTACT,
    PRESS_RGB,
    SLIPPING,
    ObjectWatch,
    OverrideWatch,
    Ring,
    finger_mean_matrix,
    latency_summary,
    press_rgb,
)
from app.loop import TickRecord
from app.ui import ground_truth_summary, latency_line, override_summary
from app.ui_help import shortcuts_html
from app.ui_plots import FORCE_FULL_N, FeelSink
from hands.base import HandState
from hands.spec import get_hand
from teleop.assist import MODES


@pytest.fixture
def spec():
    return get_hand("leap")


def test_ring_keeps_the_newest_rows_oldest_first():
    r = Ring(3, 2)
    assert len(r) == 0 and r.values().shape == (0, 2)
    for i in range(5):
        r.append([i, 10 * i])
    assert len(r) == 3
    np.testing.assert_array_equal(r.values(), [[2, 20], [3, 30], [4, 40]])
    r.clear()
    r.append([7, 7])
    np.testing.assert_array_equal(r.values(), [[7, 7]])
    with pytest.raises(ValueError):
        Ring(0, 2)


def test_finger_means(spec):
    q = np.arange(spec.n_joints, dtype=float)
    means = np.array([np.mean(q[list(idx)]) for _, idx in spec.fingers])  # each finger's joints
    assert means.shape == (len(spec.fingers),)
    assert means[0] == pytest.approx(np.mean(list(spec.fingers[0][1])))
    np.testing.assert_allclose(finger_mean_matrix(spec.fingers, spec.n_joints) @ q, means)


def test_override_needs_the_threshold_for_the_hold_time_and_ignores_held_ticks(spec):
    w = OverrideWatch(spec.fingers, threshold_rad=0.15, hold_s=1.0)
    n = spec.n_joints
    cmd, ref = np.zeros(n), np.zeros(n)
    ref[list(spec.fingers[0][1])] = 0.3  # the first finger sent 0.3 rad more closed
    for k in range(10):
        w.update(k * 0.1, cmd, ref)
    assert w.active() == []  # 0.9 s
    w.update(1.0, cmd, ref)
    (o,) = w.active()
    assert (
        o.finger == spec.fingers[0][0]
        and o.delta_rad == pytest.approx(0.3)
        and o.seconds == pytest.approx(1.0)
    )
    w.update(1.1, cmd, ref, held="estop")  # the E-stop holding is not the assist overriding
    assert w.active() == []
    w.update(1.2, cmd, ref)
    assert w.active() == []  # the count restarted
    w.update(1.3, cmd, np.full(n, 0.1))  # under the threshold
    w.update(2.5, cmd, np.full(n, 0.1))
    assert w.active() == []


def test_object_watch_states():
    w = ObjectWatch(slip_mm=5.0)
    t = {"force_n": 0.0, "set_mm": 0.0, "deformed": False, "peak_force_n": 0.0, "deforming": False}
    assert w.update(t) == (INTACT, "")
    assert w.update(dict(t, force_n=2.0, peak_force_n=2.0, deforming=True)) == (DEFORMING, "")
    t = dict(t, force_n=1.0, set_mm=1.0, deformed=True, peak_force_n=2.0)
    assert w.update(t) == (DEFORMED, "") and w.peak_n == 2.0
    # held 20 mm up with the wrist at 0.10 m; then it slides 6 mm down through the grip
    held = dict(t, lift_mm=20.0)
    assert w.update(held, wrist_z_m=0.10) == (DEFORMED, "")
    assert w.update(dict(held, lift_mm=22.0), wrist_z_m=0.102) == (DEFORMED, "")  # carried up with it
    assert w.update(dict(held, lift_mm=16.0), wrist_z_m=0.102) == (DEFORMED, SLIPPING)
    assert w.update(dict(held, force_n=0.0, dropped=True), wrist_z_m=0.1) == (DEFORMED, DROPPED)
    w2 = ObjectWatch()
    w2.update({"force_n": 3.0, "set_mm": 0.0, "deformed": False})  # no peak from the scene: its own
    assert w2.update({"force_n": 1.0, "set_mm": 0.0, "deformed": False}) == (INTACT, "") and w2.peak_n == 3.0


def test_latency_summary_percentiles():
    assert latency_summary(np.zeros(0)) == ""
    text = latency_summary(np.arange(1, 101, dtype=float))
    assert text.startswith("p50 50 ms · p99 99 ms") and "(n 100)" in text
    assert latency_line({"ui": np.zeros(0), "stream": np.zeros(0)}) == ""
    line = latency_line({"ui": np.array([3.0, 5.0]), "stream": np.zeros(0)})
    assert "sliders / drags p50 4 ms" in line and "keypoints" not in line


def test_press_rgb_goes_grey_to_red_in_steps():
    assert press_rgb(0.0, 2.0) == IDLE_RGB
    assert press_rgb(5.0, 2.0) == PRESS_RGB == press_rgb(-5.0, 2.0)
    assert press_rgb(float("nan"), 2.0) == IDLE_RGB
    mid = press_rgb(1.0, 2.0)
    assert IDLE_RGB[0] < mid[0] < PRESS_RGB[0] and PRESS_RGB[1] < mid[1] < IDLE_RGB[1]
    assert press_rgb(1.0, 2.0) == press_rgb(1.01, 2.0)  # quantised: no resend for a tiny change


def record(spec, tick, q_cmd, q_ref, forces=None, objects=None, current=None, held=""):
    n = spec.n_joints
    state = HandState(tick / 30, q_ref.copy(), np.zeros(n), np.zeros(n) if current is None else current)
    nan = np.full(n, np.nan)
    return TickRecord(
        tick,
        tick / 30,
        state,
        q_cmd,
        np.zeros(n),
        q_ref,
        nan,
        "m",
        held,
        None,
        None,
        forces,
        {},
        objects=objects,
    )


def test_feel_sink_rows_levels_and_toggle(spec):
    sink = FeelSink(spec, hz=30.0, sim=True, window_s=1.0)
    n, nf = spec.n_joints, len(spec.fingers)
    truth = {
        "cup": {"force_n": 1.0, "set_mm": 0.5, "deformed": True, "peak_force_n": 2.0, "deforming": False}
    }
    for k in range(40):
        forces = np.zeros(nf)
        forces[1] = FORCE_FULL_N * k / 40
        sink(record(spec, k, np.zeros(n), np.full(n, 0.01 * k), forces=forces, objects=truth))
    rows = sink.window()
    assert rows.shape == (31, 1 + 5 * nf + 2)  # bounded: 1 s at 30 Hz
    np.testing.assert_allclose(sink.column(rows, "q_ref", 2)[-1], 0.39)
    assert sink.column(rows, "set_mm")[-1] == 0.5 and sink.column(rows, "obj_force")[-1] == 1.0
    assert sink.levels[1] == pytest.approx(39 / 40) and sink.levels[0] == 0.0
    assert sink.object_states == {"cup": (DEFORMED, "")}
    sink.set_enabled(False)
    sink(record(spec, 41, np.zeros(n), np.zeros(n), forces=np.zeros(nf), objects=truth))
    assert len(sink.window()) == 0  # off: nothing buffered...
    assert sink.overrides.delta[0] == 0.0  # ...but the override watch still runs


def test_feel_sink_levels_from_current_on_a_real_hand(spec):
    sink = FeelSink(spec, hz=30.0, sim=False)
    n = spec.n_joints
    current = np.zeros(n)
    j = spec.fingers[2][1][0]
    current[j] = -spec.torque_limit[j] / spec.current.k_tau[j]  # at the limit, either direction
    sink(record(spec, 0, np.zeros(n), np.zeros(n), current=current))
    assert sink.levels[2] == pytest.approx(1.0) and sink.levels[0] == 0.0


def test_status_lines_from_the_sink(spec):
    sink = FeelSink(spec, hz=30.0, sim=True)
    n = spec.n_joints
    ref = np.full(n, 0.4)
    for k in range(40):  # 1.3 s, every finger 0.4 rad more closed than commanded
        sink(record(spec, k, np.zeros(n), ref))
    line, warning = override_summary(sink)
    assert f"{spec.fingers[0][0]} +0.40" in line
    assert warning.startswith(f"{spec.fingers[0][0]} +0.40 rad for 1.3 s")
    truth = {
        "foam_cup": {"force_n": 2.0, "set_mm": 1.0, "deformed": True, "peak_force_n": 2.5, "lift_mm": 30.0}
    }
    rec = record(spec, 0, np.zeros(n), ref, forces=np.zeros(len(spec.fingers)), objects=truth)
    text = ground_truth_summary(rec, spec, {"foam_cup": (DEFORMED, SLIPPING)})
    assert (
        "foam_cup: **DEFORMED** (1.0 mm set) · contact 2.00 N · height 30 mm · peak 2.50 N · **SLIPPING**"
        in text
    )
    assert "foam_cup: **DEFORMED**" in ground_truth_summary(rec, spec)  # no watch: the scene's flag


def test_shortcut_script_lists_every_mode_in_order():
    html = shortcuts_html()
    for i, mode in enumerate(MODES):
        assert f"<b>{i + 1}</b>: Assist: {mode}" in html
    assert "onerror=" in html and "E-STOP" in html and "<script" not in html


class FakeGui:
    """Just enough of viser's GUI API for LivePlots: handles are plain namespaces."""

    def __init__(self):
        self.plots = []

    def add_folder(self, *args, **kwargs):
        import contextlib

        return contextlib.nullcontext()

    def add_checkbox(self, label, initial_value):
        from types import SimpleNamespace

        return SimpleNamespace(value=initial_value, on_update=lambda cb: None)

    def add_markdown(self, content):
        return None

    def add_uplot(self, data, **kwargs):
        from types import SimpleNamespace

        handle = SimpleNamespace(data=data, visible=True, updates=0, **kwargs)
        self.plots.append(handle)
        return handle


def test_live_plots_spread_a_round_over_the_refresh_calls(spec):
    from app.ui_plots import PLOT_HZ, LivePlots

    sink = FeelSink(spec, hz=30.0, sim=True)
    plots = LivePlots(FakeGui(), sink, spec, refresh_hz=30.0)
    assert len(plots.plots) == len(spec.fingers) + 3
    n = spec.n_joints
    for k in range(10):
        sink(record(spec, k, np.zeros(n), np.full(n, 0.1 * k), forces=np.zeros(len(spec.fingers))))
    drawn = []
    for i in range(3):  # 7 plots at 10 Hz from 30 calls/s: 3 + 3 + 1
        before = [h.data for h, _ in plots.plots.values()]
        assert plots.refresh(1.0 + i / 30)
        drawn.append(sum(h.data is not b for (h, _), b in zip(plots.plots.values(), before)))
    assert drawn == [3, 3, 1] and plots.redraws == 1
    assert not plots.refresh(1.0 + 3 / 30 - 1e-3)  # the round is done; the next starts 1 / PLOT_HZ later
    assert plots.refresh(1.0 + 1 / PLOT_HZ)
    index = next(iter(plots.plots.values()))[0]
    np.testing.assert_allclose(index.data[0], (np.arange(10) - 9) / 30)  # s before the newest tick
    np.testing.assert_allclose(index.data[2], 0.1 * np.arange(10))  # q_ref, finger mean
    plots.set_on(False)
    assert not plots.refresh(5.0) and all(not h.visible for h, _ in plots.plots.values())
