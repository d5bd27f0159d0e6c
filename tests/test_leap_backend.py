"""LeapHand over the real dynamixel_sdk against the virtual XC330 chain (pty).

The runs below assert counts and bounds, never wall time: this 2-core machine is shared, and a
stalled thread here is a stalled studio on a real PC too, which the driver must survive.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from app.loop import ControlLoop, LoopConfig
from app.ui import link_summary
from hands.emulators.dxl import DxlEmulator, FaultConfig
from hands.errors import HandError
from hands.real import dynamixel_protocol as dxl
from hands.real.leap import WARMUP_TICKS, LeapConfig, LeapHand, MotorFault
from hands.spec import get_hand

sdk = pytest.importorskip("dynamixel_sdk")
SPEC = get_hand("leap")
HALF_TICK = dxl.RAD_PER_TICK / 2 + 1e-12
# The documented fault rates: 5 % of replies dropped, 5 % corrupted, 5 % late (50 ms).
FAULTS_5_5_5 = dict(drop=0.05, corrupt=0.05, late=0.05)


def operator_target(t: float) -> np.ndarray:
    """A sweep that also pushes past the joint limits, so clipping is exercised."""
    open_, closed = np.array(SPEC.open_pose), np.array(SPEC.closed_pose)
    s = 0.5 - 0.5 * np.cos(2 * np.pi * 0.4 * t)
    q = open_ + 1.6 * s * (closed - open_)
    q[0] = 1.5 * np.sin(2 * np.pi * 0.3 * t)  # index side joint swings past +-1.047
    return q


class SweepStream:
    """An operator stream for `ControlLoop`: a new `operator_target` sample every poll."""

    def __init__(self) -> None:
        self.t0 = time.monotonic()

    def latest(self):
        now = time.monotonic()
        return now, operator_target(now - self.t0)


def studio_loop(hand: LeapHand, sink=None) -> ControlLoop:
    """The studio's own control loop (paced thread, 30 Hz) with the sweep as its input, started."""
    loop = ControlLoop(hand, LoopConfig(hz=30.0))
    loop.add_stream(SweepStream())
    if sink is not None:
        loop.sinks.append(sink)
    loop.start()
    return loop


def run_studio_loop(hand: LeapHand, seconds: float, sink=None) -> ControlLoop:
    loop = studio_loop(hand, sink)
    time.sleep(seconds)
    loop.stop()
    assert loop.error is None, f"control loop died: {loop.error!r}"
    return loop


def wait_until(cond, timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.02)
    return cond()


def not_link(warnings) -> list[str]:
    """Warnings other than the link-fault rates (which a loaded machine's timeouts may raise)."""
    return [w for w in warnings if "link faults" not in w]


def _in_limits(q: np.ndarray) -> bool:
    return bool(np.all(q >= SPEC.lower_array) and np.all(q <= SPEC.upper_array))


def assert_no_jumps(emu: DxlEmulator) -> None:
    """No goal outside the limits, and no moving motor's target changed by more than the rate limit
    (from its previous goal, or from where it stood when stopped: its measured position)."""
    assert emu.stats["out_of_range_goals"] == 0
    assert emu.stats["goal_steps_over_limit"] == 0, emu.max_goal_step.round(3)
    assert emu.max_goal_step.max() <= SPEC.max_step_rad


def test_connect_configures_every_servo():
    with DxlEmulator(SPEC) as emu:
        with LeapHand(SPEC, LeapConfig(port=emu.port)) as hand:
            s = SPEC.dynamixel
            assert (emu.registers("operating_mode") == 5).all()
            assert (emu.registers("return_delay_time") == 0).all()
            assert list(emu.registers("position_p_gain")) == list(s.p_gain)
            assert list(emu.registers("position_d_gain")) == list(s.d_gain)
            assert list(emu.registers("position_i_gain")) == list(s.i_gain)
            assert (emu.registers("goal_current") == s.goal_current_ma).all()
            assert (emu.registers("torque_enable") == 1).all()
            for n, source in enumerate(dxl.TICK_SOURCES, start=1):  # the tick block's map
                assert (emu.registers(f"indirect_address_{n}") == source).all()
            # goal = present, written before torque on: no jump
            first = {}
            for r in emu.goals():
                first.setdefault(r.id, r)
            assert all(not r.torque_on for r in first.values()) and len(first) == 16
            present = emu.registers("present_position")
            assert max(abs(first[i].tick - present[i]) for i in range(16)) <= 10
            assert hand.model_numbers == dict.fromkeys(range(16), 1240)
            # the watchdog waits for the loop: the studio's start-up is no dead studio
            assert (emu.registers("bus_watchdog") == 0).all()
            for _ in range(WARMUP_TICKS):
                hand.read()
                hand.command(np.array(SPEC.open_pose))
            hand.read()  # a round trip: the emulator has taken the arming sync write
            assert (emu.registers("bus_watchdog") == s.watchdog_20ms).all()
            assert_no_jumps(emu)


def test_studio_loop_currents_match_sim_to_the_lsb():
    """8 s of the studio loop at 30 Hz, wall-clock physics: every fresh joint reading is one of the
    sim's recent outputs to the LSB (1 mA per LSB, no 1.34 factor); goals stay in the limits."""
    with DxlEmulator(SPEC, clock="wall") as emu, LeapHand(SPEC, LeapConfig(port=emu.port)) as hand:
        mismatches, fresh = [], [0]

        def check(rec):
            # the last second of sim outputs: a reply can wait in the pty while this machine stalls
            recent = list(emu.published)[-30:]
            for j in np.flatnonzero(~hand.stale):  # stale joints repeat an older reading by design
                fresh[0] += 1
                if not any(
                    rec.state.current[j] == np.rint(p.current[j])
                    and abs(rec.state.q[j] - p.q[j]) <= HALF_TICK
                    and abs(rec.state.dq[j] - p.dq[j]) <= dxl.RAD_S_PER_LSB / 2 + 1e-12
                    for p in recent
                ):
                    mismatches.append((rec.tick, j))

        loop = run_studio_loop(hand, 8.0, check)
        ticks = loop.stats.ticks
        assert ticks >= 60  # enough to mean something, whatever the machine's load
        assert mismatches == []
        assert not_link(loop.warnings) == []
        assert fresh[0] >= 0.85 * 16 * ticks  # the rest timed out on this shared CPU and were retried
        assert_no_jumps(emu)
        # every goal arrived (ignored ones: a watchdog tripped while this machine stalled the studio)
        assert emu.stats["goals"] + emu.stats["ignored_goals"] >= 16 * ticks, emu.stats
        assert hand.stats["crc_errors"] == 0  # no injected faults: nothing corrupt
        assert np.ptp([r.rad for r in emu.goals() if r.id == 1]) > 1.0  # the fingers really moved


# Generous waits where a test compares values exactly: this is about correctness, not timing. A 2 s
# watchdog, too: a re-arm's goal write would step the sync-write clock's physics once more.
PATIENT = dict(
    read_timeout_ms=200.0,
    tick_budget_ms=2000.0,
    settings=dataclasses.replace(SPEC.dynamixel, watchdog_20ms=100),
)


def test_sync_write_clock_reads_are_exact():
    """One physics step per sync write: 300 loop ticks (10 s of sim time) read the sim's output exactly."""
    with (
        DxlEmulator(SPEC, clock="sync_write") as emu,
        LeapHand(SPEC, LeapConfig(port=emu.port, **PATIENT)) as hand,
    ):
        loop = ControlLoop(hand, LoopConfig(hz=30.0))
        loop.add_stream(SweepStream())
        peak = []

        def check(rec):
            sim = emu.last_state
            np.testing.assert_array_equal(rec.state.current, np.rint(sim.current))
            assert np.abs(rec.state.q - sim.q).max() <= HALF_TICK
            assert np.abs(rec.state.dq - sim.dq).max() <= dxl.RAD_S_PER_LSB / 2 + 1e-12
            peak.append(np.abs(sim.current).max())

        loop.sinks.append(check)
        loop.run_for(300)
        assert not_link(loop.warnings) == []  # a failed check in a sink becomes a warning
        assert emu.stats["steps"] == 300 and len(peak) == 300
        assert hand.stats["stale_joints"] == 0
        assert max(peak) > 50  # non-trivial currents (mA) reached the driver unscaled


def test_fault_run_5_5_5_loses_no_motor_and_never_jumps():
    """The issue's fault run, shortened for `make test` (the 60 s one is `make bench`): 5 % of replies
    dropped, 5 % corrupted, 5 % late, 12 s of the studio loop at 30 Hz, default driver settings. No
    motor is declared lost, no goal leaves the limits or steps more than the rate limit, the faults
    are counted and raised as a warning with their rate."""
    faults = FaultConfig(**FAULTS_5_5_5, seed=11)
    with DxlEmulator(SPEC, faults=faults) as emu, LeapHand(SPEC, LeapConfig(port=emu.port)) as hand:
        loop = run_studio_loop(hand, 12.0)
        assert loop.hand_error is None and hand.lost == ()
        assert loop.stats.ticks >= 100
        assert_no_jumps(emu)
        goals = emu.goals()
        assert all(r.in_range for r in goals)
        assert len(goals) + emu.stats["ignored_goals"] >= 16 * loop.stats.ticks
        st = hand.stats
        assert emu.stats["dropped"] > 0 and emu.stats["corrupted"] > 0 and emu.stats["late"] > 0
        assert st["timeouts"] > 0 and st["crc_errors"] > 0 and st["retries"] > 0
        assert st["setup_retries"] > 0  # set-up went through the same faults, request by request
        # Retries within the tick get replies the first sync read lost; what stays stale is mostly
        # this shared CPU's scheduling, so only a loose bound on it.
        assert st["retry_replies"] > 0
        assert st["stale_joints"] < 0.5 * 16 * loop.stats.ticks, (st, emu.stats)
        link = [w for w in loop.warnings if "link faults" in w]
        assert link and "timeouts +" in link[0] and "/s)" in link[0], list(loop.warnings)
        # the studio's status panel shows the same counters to the operator
        shown = link_summary(st)
        assert f"timeouts {st['timeouts']}" in shown and f"crc errors {st['crc_errors']}" in shown
    assert (emu.registers("torque_enable") == 0).all()  # close() got through the faults too


def test_motors_off_the_bus_for_2_s_are_taken_back():
    """Motor 5 unplugged (loses power: limp, its RAM reset) and motor 10's data line cut (keeps power,
    its watchdog trips), both for 2 s: neither is declared lost; when they return, 5 is set up again
    and 10 re-armed, both from their measured positions, and both track the operator again."""
    with DxlEmulator(SPEC) as emu, LeapHand(SPEC, LeapConfig(port=emu.port)) as hand:
        fresh: list[bool] = []  # per tick after both came back: did both answer?
        back = {"yet": False}
        loop = studio_loop(hand, lambda rec: back["yet"] and fresh.append(not hand.stale[[5, 10]].any()))
        try:
            assert wait_until(lambda: loop.stats.ticks > 20)
            emu.set_missing([5], powered=False)
            emu.set_missing([5, 10], powered=True)
            assert emu.register(5, "torque_enable") == 0  # unplugged: limp
            time.sleep(2.0)
            assert (hand.stale[[5, 10]]).all() and loop.hand_error is None
            emu.set_missing([])
            assert wait_until(
                lambda: (
                    emu.register(5, "position_p_gain") == SPEC.dynamixel.p_gain[5]  # set up again
                    and emu.register(5, "torque_enable") == 1
                    and emu.register(10, "bus_watchdog") > 0
                )  # re-armed
            )
            n_goals = len(emu.goals())
            back["yet"] = True
            assert wait_until(lambda: len(fresh) > 20)
        finally:
            loop.stop()
        assert loop.error is None and loop.hand_error is None and hand.lost == ()
        assert hand.stats["motor_recoveries"] >= 2
        assert sum(fresh) >= 0.8 * len(fresh)  # they answer again (a loaded machine may miss a tick)
        assert (emu.registers("torque_enable") == 1).all()
        assert emu.register(5, "position_p_gain") == SPEC.dynamixel.p_gain[5]  # set up again after boot
        assert emu.register(5, "indirect_address_1") == dxl.TICK_SOURCES[0]
        assert (emu.registers("bus_watchdog") > 0).all()
        assert emu.stats["watchdog_trips"] >= 1 and hand.stats["watchdog_rearms"] >= 1  # motor 10
        assert_no_jumps(emu)
        for dxl_id in (5, 10):  # the operator's sweep reaches them again (every goal since they came back)
            back = [r.rad for r in emu.goals()[n_goals:] if r.id == dxl_id and r.torque_on]
            assert np.ptp(back) > 0.05, (dxl_id, len(back))
        hand.close()


def test_a_motor_that_stays_away_is_named_the_loop_holds_and_reconnects():
    """Motor 13 leaves for good: after the retry window the hand is declared lost, naming it; the loop
    thread keeps running (no traceback) without sending anything; once the motor is back, Reconnect
    resumes the studio from the measured position without a restart."""
    cfg = LeapConfig(port="", lost_after_s=1.0, lost_after_reads=5)
    with DxlEmulator(SPEC) as emu:
        hand = LeapHand(SPEC, cfg, port=emu.port)
        loop = studio_loop(hand)
        try:
            assert wait_until(lambda: loop.stats.ticks > 10)
            emu.set_missing([13])
            assert wait_until(lambda: loop.hand_error is not None)
            assert "motor id 13 (thumb_axl) stopped answering" in str(loop.hand_error)
            assert hand.lost == (13,)
            assert loop.running and loop.error is None  # held, not dead
            assert any("motor id 13" in w for w in loop.warnings)  # what the studio shows
            time.sleep(0.2)
            n_goals, ticks = len(emu.goals()), loop.stats.ticks
            time.sleep(0.3)
            assert len(emu.goals()) == n_goals and loop.stats.ticks == ticks  # nothing sent
            with pytest.raises(HandError, match="held"):
                hand.command(np.zeros(16))
            loop.request_reconnect()  # still gone: the reconnect fails and says why
            assert wait_until(lambda: any("reconnect failed" in w for w in loop.warnings))
            assert "motor id 13" in str(loop.hand_error)
            emu.set_missing([])
            loop.request_reconnect()
            assert wait_until(lambda: loop.hand_error is None)
            assert wait_until(lambda: loop.stats.ticks > ticks + 15)
        finally:
            loop.stop()
        assert loop.error is None and hand.lost == ()
        assert (emu.registers("torque_enable") == 1).all()
        assert_no_jumps(emu)
        hand.close()
        assert (emu.registers("torque_enable") == 0).all()


def test_close_names_a_motor_that_cannot_confirm_torque_off():
    with DxlEmulator(SPEC) as emu:
        hand = LeapHand(SPEC, LeapConfig(port=emu.port, setup_retries=2))
        hand.read()
        emu.set_missing([9])
        with pytest.raises(HandError, match=r"torque off not confirmed by motor id 9 \(ring_mcp_fwd\)"):
            hand.close()
        torque = emu.registers("torque_enable")
        assert torque[9] == 1 and (np.delete(torque, 9) == 0).all()


def test_missing_motor_at_connect_names_it():
    with DxlEmulator(SPEC, faults=FaultConfig(missing=(4,))) as emu:
        with pytest.raises(HandError, match=r"motor id 4 \(middle_mcp_side\)"):
            LeapHand(SPEC, LeapConfig(port=emu.port, setup_retries=2, setup_attempts=2))


def test_hardware_error_is_named_held_and_cleared_by_reconnect():
    with DxlEmulator(SPEC) as emu:
        hand = LeapHand(SPEC, LeapConfig(port=emu.port))
        for k in range(5):
            hand.read()
            hand.command(operator_target(k / 30))
        emu.inject_hardware_error(7, 0x20)  # overload: the servo shuts down
        with pytest.raises(HandError, match=r"motor id 7 \(middle_dip\) reports a hardware error: overload"):
            hand.read()
        with pytest.raises(HandError, match="motor id 7"):
            hand.command(np.zeros(16))
        assert emu.register(7, "torque_enable") == 0 and hand.stats["hardware_errors"] == 1
        hand.reconnect()  # reboots motor 7 and sets every motor up again
        assert emu.stats["reboots"] == 1 and emu.register(7, "hardware_error_status") == 0
        assert (emu.registers("torque_enable") == 1).all()
        hand.read()
        hand.command(operator_target(0.2))
        assert_no_jumps(emu)
        hand.close()


def test_connect_refuses_a_motor_in_shutdown_unless_told_to_reboot_it():
    with DxlEmulator(SPEC) as emu:
        emu.inject_hardware_error(2, 0x04)  # overheating
        with pytest.raises(MotorFault, match=r"motor id 2 \(index_pip\).*overheating"):
            LeapHand(SPEC, LeapConfig(port=emu.port))
        assert emu.stats["reboots"] == 0
        with LeapHand(SPEC, LeapConfig(port=emu.port, reboot_on_hardware_error=True)):
            assert emu.stats["reboots"] == 1 and (emu.registers("torque_enable") == 1).all()


def test_close_disables_torque_everywhere_and_is_idempotent():
    with DxlEmulator(SPEC) as emu:
        hand = LeapHand(SPEC, LeapConfig(port=emu.port))
        hand.read()
        hand.command(np.array(SPEC.closed_pose))
        assert (emu.registers("torque_enable") == 1).all()
        hand.close()
        assert (emu.registers("torque_enable") == 0).all()
        packets = emu.stats["packets"]
        hand.close()
        assert emu.stats["packets"] == packets
        with pytest.raises(HandError, match="closed"):
            hand.read()


def test_command_is_clipped_in_ticks_rate_limited_and_checked():
    with DxlEmulator(SPEC) as emu, LeapHand(SPEC, LeapConfig(port=emu.port)) as hand:
        state = hand.read()
        sent = hand.command(SPEC.upper_array + 0.5)  # far away: one rate-limited step towards it
        assert np.abs(sent - state.q).max() <= SPEC.max_step_rad + HALF_TICK
        for _ in range(40):
            sent = hand.command(SPEC.upper_array + 0.5)
        assert _in_limits(sent)
        assert np.all(SPEC.upper_array - sent < dxl.RAD_PER_TICK)
        for _ in range(40):
            sent = hand.command(SPEC.lower_array - 0.5)
        assert _in_limits(sent)
        assert all(r.in_range for r in emu.goals())
        assert_no_jumps(emu)
        with pytest.raises(ValueError, match="shape"):
            hand.command(np.zeros(15))
        with pytest.raises(ValueError, match="non-finite"):
            hand.command(np.full(16, np.nan))


def test_tripped_watchdog_is_rearmed_from_the_measured_position():
    """The studio stalls past the 200 ms watchdog: every servo stops and refuses goals. The driver sees
    -1 in the tick block, clears it, sets each goal to the measured position, arms it again with a
    period that covers the stall, and the hand then walks to the new target at the rate limit."""
    with DxlEmulator(SPEC) as emu, LeapHand(SPEC, LeapConfig(port=emu.port)) as hand:
        for _ in range(15):  # ticks at 30 Hz, then one 0.35 s stall
            hand.read()
            hand.command(np.array(SPEC.open_pose))
            time.sleep(1 / 30)
        assert hand.watchdog_period_s == 0.2  # the ticks so far fit the spec's 200 ms
        time.sleep(0.35)
        assert emu.stats["watchdog_trips"] == 16
        assert (emu.registers("bus_watchdog") == dxl.WATCHDOG_ERROR).all()
        target = np.array(SPEC.closed_pose)
        hand.command(target)  # refused by the tripped servos (no reply to a sync write)
        state = hand.read()  # sees the trip, re-arms
        hand.read()  # a round trip: the emulator has taken the (unanswered) re-arm sync writes
        assert hand.stats["watchdog_trips"] == 16 and hand.stats["watchdog_rearms"] == 1
        assert hand.watchdog_period_s >= min(1.0, 3 * 0.35) - 1e-9
        assert (emu.registers("bus_watchdog") == round(hand.watchdog_period_s / 0.02)).all()
        measured = dxl.HOME_TICK + np.rint(state.q / dxl.RAD_PER_TICK).astype(int)
        assert np.abs(emu.registers("goal_position") - measured).max() <= 1
        for _ in range(30):
            sent = hand.command(target)
            hand.read()
        np.testing.assert_allclose(sent, target, atol=dxl.RAD_PER_TICK)
        assert emu.stats["ignored_goals"] == 16
        assert_no_jumps(emu)
        assert emu.stats["watchdog_trips"] == 16  # the longer period held through the 30 ticks since


def sdk_call(fn, *args):
    """A raw dynamixel_sdk request, tried again when no reply came in the SDK's own 34 ms timeout
    (this shared machine sometimes deschedules the emulator that long); the servo's answer is kept."""
    for _ in range(10):
        out = fn(*args)
        if out[-2] not in (sdk.COMM_RX_TIMEOUT, sdk.COMM_RX_CORRUPT):
            return out
    return out


def test_emulator_models_the_watchdog_error_as_the_manual_does():
    with DxlEmulator(SPEC) as emu:
        port = sdk.PortHandler(emu.port)
        assert port.openPort() and port.setBaudRate(4_000_000)
        ph = sdk.PacketHandler(2.0)
        try:
            assert sdk_call(ph.write1ByteTxRx, port, 3, 64, 1) == (sdk.COMM_SUCCESS, 0)
            assert sdk_call(ph.write1ByteTxRx, port, 3, 98, 5) == (sdk.COMM_SUCCESS, 0)  # 100 ms
            time.sleep(0.3)
            value, result, _ = sdk_call(ph.read1ByteTxRx, port, 3, 98)
            assert result == sdk.COMM_SUCCESS and value == 0xFF  # -1: Bus Watchdog Error
            assert sdk_call(ph.write4ByteTxRx, port, 3, 116, 2100)[1] == dxl.ERR_DATA_RANGE  # goals read-only
            assert sdk_call(ph.write1ByteTxRx, port, 3, 98, 5)[1] == dxl.ERR_DATA_RANGE  # only 0 clears it
            assert sdk_call(ph.write1ByteTxRx, port, 3, 98, 0) == (sdk.COMM_SUCCESS, 0)
            assert sdk_call(ph.write4ByteTxRx, port, 3, 116, 2100) == (sdk.COMM_SUCCESS, 0)
            assert emu.register(3, "goal_position") == 2100 and emu.stats["ignored_goals"] == 1
        finally:
            port.closePort()


def test_emulator_hardware_error_alert_and_reboot():
    with DxlEmulator(SPEC) as emu:
        port = sdk.PortHandler(emu.port)
        assert port.openPort() and port.setBaudRate(4_000_000)
        ph = sdk.PacketHandler(2.0)
        try:
            assert sdk_call(ph.write1ByteTxRx, port, 6, 64, 1) == (sdk.COMM_SUCCESS, 0)
            emu.inject_hardware_error(6, 0x20)
            assert emu.register(6, "torque_enable") == 0
            value, result, error = sdk_call(ph.read1ByteTxRx, port, 6, 70)
            assert (value, result, error) == (0x20, sdk.COMM_SUCCESS, dxl.ERR_ALERT)
            assert sdk_call(ph.write1ByteTxRx, port, 6, 64, 1)[1] == dxl.ERR_ALERT | dxl.ERR_RESULT_FAIL
            assert sdk_call(ph.reboot, port, 6) == (
                sdk.COMM_SUCCESS,
                dxl.ERR_ALERT,
            )  # answered, then rebooted
            assert sdk_call(ph.read1ByteTxRx, port, 6, 70) == (0, sdk.COMM_SUCCESS, 0)
            assert sdk_call(ph.write1ByteTxRx, port, 6, 64, 1) == (sdk.COMM_SUCCESS, 0)
        finally:
            port.closePort()


def test_emulator_rejects_eeprom_writes_with_torque_on_and_serves_fast_sync_read():
    with DxlEmulator(SPEC) as emu:
        port = sdk.PortHandler(emu.port)
        assert port.openPort() and port.setBaudRate(4_000_000)
        ph = sdk.PacketHandler(2.0)
        try:
            assert sdk_call(ph.write1ByteTxRx, port, 3, 64, 1) == (sdk.COMM_SUCCESS, 0)
            result, error = sdk_call(ph.write1ByteTxRx, port, 3, 11, 3)  # operating mode is EEPROM
            assert result == sdk.COMM_SUCCESS and error == dxl.ERR_ACCESS
            result, error = sdk_call(ph.write1ByteTxRx, port, 3, 126, 0)  # present current is read-only
            assert error == dxl.ERR_ACCESS
            group = sdk.GroupSyncRead(port, ph, dxl.STATE_ADDR, dxl.STATE_LEN)
            for i in range(16):
                group.addParam(i)
            # the emulator's physics runs between bus transactions: the read lies between the
            # registers just before and just after it (the hand settles by a few ticks)
            before = np.asarray(emu.registers("present_position"))
            assert group.fastSyncRead() == sdk.COMM_SUCCESS
            after = np.asarray(emu.registers("present_position"))
            got = np.array([group.getData(i, 132, 4) for i in range(16)])
            assert np.all(got >= np.minimum(before, after)) and np.all(got <= np.maximum(before, after)), (
                got,
                before,
                after,
            )
            # Indirect Data reads the byte its Indirect Address points at
            assert sdk_call(ph.write2ByteTxRx, port, 8, 168, 132) == (sdk.COMM_SUCCESS, 0)
            value, result, _ = sdk_call(ph.read1ByteTxRx, port, 8, 208)
            assert result == sdk.COMM_SUCCESS and value == emu.register(8, "present_position") & 0xFF
        finally:
            port.closePort()


def test_the_fault_counters_the_loop_watches_are_counters_the_driver_keeps():
    from hands.real.leap import STATS

    assert set(LeapHand.fault_counters) <= set(STATS)
    assert "watchdog_ms" not in LeapHand.fault_counters  # a level, not a count


def test_bad_port_and_bad_faults_are_clear_errors():
    with pytest.raises(HandError, match="/dev/does-not-exist"):
        LeapHand(SPEC, LeapConfig(port="/dev/does-not-exist"))
    with pytest.raises(ValueError, match="missing motor ids"):
        DxlEmulator(SPEC, faults=FaultConfig(missing=(16,)))
    with pytest.raises(HandError, match="not on a Dynamixel bus"):
        DxlEmulator(get_hand("dex3"))
