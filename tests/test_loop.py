"""Control loop: clamping, watchdog, mode errors, non-finite guards, bumpless switches, E-stop."""

from __future__ import annotations

import numpy as np
import pytest

from app.loop import ControlLoop, LoopConfig, LoopError
from hands.base import Hand, HandState
from hands.spec import get_hand
from teleop.assist import CRP_CURRENT, RETARGETING, CRPAssist, Retargeting


class FakeSim:
    """FakeHand's sim extras (`hands.base.SimExtras`): stepping, a wrist that sits on its target,
    fingertip forces."""

    model = data = None

    def __init__(self, hand: FakeHand):
        self.hand = hand
        self.target = (np.array([0.0, 0.0, 0.3]), np.array([1.0, 0, 0, 0]))
        self.steps = 0

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            self.hand.advance()
        self.steps += n

    def wrist_target(self):
        return self.target[0].copy(), self.target[1].copy()

    def set_wrist_target(self, pos, quat_wxyz) -> None:
        self.target = (np.array(pos, dtype=float), np.array(quat_wxyz, dtype=float))

    def wrist_pose(self):
        return self.wrist_target()

    def fingertip_forces(self) -> np.ndarray:
        return np.full(4, 0.5)


class FakeHand(Hand):
    """First-order joints: q moves `gain` of the way to the target each step; records commands.

    simulated: True gives it `FakeSim` extras (the loop steps it); False makes it a "real" hand
    (`sim` None) whose joints follow on their own at every command."""

    def __init__(self, spec, gain: float = 0.5, block: np.ndarray | None = None, simulated: bool = True):
        self.spec = spec
        self.q = np.zeros(spec.n_joints)
        self.gain = gain
        self.block = block  # upper bound on q (an object the fingers press on)
        self.target = self.q.copy()
        self.sent: list[np.ndarray] = []
        self.t = 0.0
        self._sim = FakeSim(self) if simulated else None

    @property
    def sim(self):
        return self._sim

    def read(self) -> HandState:
        return HandState(self.t, self.q.copy(), np.zeros_like(self.q), 10.0 * (self.target - self.q))

    def command(self, q_ref):
        q = self._checked_target(q_ref)
        self.sent.append(q.copy())
        self.target = q
        if self._sim is None:
            self.advance()
        return q

    def advance(self):
        self.q = self.q + self.gain * (self.target - self.q)
        if self.block is not None:
            self.q = np.minimum(self.q, self.block)
        self.t += 1 / 30

    def close(self):
        pass


class FakePolicy:
    """A CRP stand-in: adds `offset` to the command; can be told to fail or return NaN."""

    layout = "teleop"

    def __init__(self, offset=0.0):
        self.offset = offset
        self.resets = 0
        self.fail: str | None = None

    def reset(self):
        self.resets += 1

    def __call__(self, state, q_cmd=None, wrist=None):
        if self.fail == "raise":
            raise RuntimeError("model exploded")
        if self.fail == "nan":
            return np.full_like(q_cmd, np.nan)
        return q_cmd + self.offset


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


class Stream:
    def __init__(self):
        self.value = None

    def latest(self):
        return self.value


@pytest.fixture
def spec():
    return get_hand("leap")


def make_loop(spec, **kw):
    hand = FakeHand(spec, **{k: kw.pop(k) for k in ("gain", "block", "simulated") if k in kw})
    clock = Clock()
    loop = ControlLoop(hand, LoopConfig(**kw), clock=clock)
    return loop, hand, clock


def steps(sent):
    arr = np.array(sent)
    return np.abs(np.diff(arr, axis=0)).max() if len(arr) > 1 else 0.0


def test_command_is_clamped_per_tick_and_to_limits(spec):
    loop, hand, _ = make_loop(spec)
    target = spec.upper_array + 1.0  # beyond every limit
    loop.set_command(spec.upper_array)
    loop.run_for(40)
    first = hand.sent[0]
    assert np.abs(first).max() == pytest.approx(spec.max_step_rad)
    assert steps([np.zeros(spec.n_joints)] + hand.sent) <= spec.max_step_rad + 1e-12
    np.testing.assert_allclose(hand.sent[-1], spec.upper_array)
    with pytest.raises(LoopError, match="shape"):
        loop.set_command(target[:3])


def test_non_finite_operator_command_is_rejected_naming_the_joint(spec):
    loop, hand, _ = make_loop(spec)
    q = np.zeros(spec.n_joints)
    q[2] = np.nan
    with pytest.raises(LoopError, match=spec.joint_names[2]):
        loop.set_command(q)


def test_mode_exception_holds_measured_position_and_warns(spec):
    loop, hand, _ = make_loop(spec, fallback_after=3)
    policy = FakePolicy()
    loop.set_assist(CRP_CURRENT, CRPAssist(policy, CRP_CURRENT))
    loop.set_mode(CRP_CURRENT)
    loop.set_command(np.full(spec.n_joints, 0.5))
    loop.run_for(3)
    q_at_error = hand.read().q
    policy.fail = "raise"
    rec = loop.step_once()
    assert rec.held == "mode_error"
    # the target moves toward the measured position, never further than one step
    assert np.abs(hand.sent[-1] - hand.sent[-2]).max() <= spec.max_step_rad + 1e-12
    assert np.all(np.abs(hand.sent[-1] - q_at_error) <= np.abs(hand.sent[-2] - q_at_error) + 1e-12)
    assert any("model exploded" in w for w in loop.warnings)
    loop.run_for(2)  # third consecutive failure: fall back
    assert loop.mode == RETARGETING
    assert any("fell back" in w for w in loop.warnings)
    assert all(np.all(np.isfinite(s)) for s in hand.sent)


def test_nan_from_mode_never_reaches_the_hand(spec):
    loop, hand, _ = make_loop(spec)
    policy = FakePolicy()
    loop.set_assist(CRP_CURRENT, CRPAssist(policy, CRP_CURRENT))
    loop.set_mode(CRP_CURRENT)
    loop.run_for(2)
    policy.fail = "nan"
    recs = loop.run_for(2)
    assert all(r.held == "mode_error" for r in recs)
    assert all(np.all(np.isfinite(s)) for s in hand.sent)
    assert any("non-finite" in w for w in loop.warnings)


def test_bumpless_mode_switch_resets_policy_and_limits_jump(spec):
    loop, hand, _ = make_loop(spec)
    policy = FakePolicy(offset=1.0)  # a CRP far from the command: a naive switch would jump 1 rad
    loop.set_assist(CRP_CURRENT, CRPAssist(policy, CRP_CURRENT))
    cmd = np.full(spec.n_joints, 0.3)
    loop.set_command(cmd)
    loop.run_for(10)
    resets = policy.resets
    loop.set_mode(CRP_CURRENT)
    rec = loop.step_once()
    assert policy.resets == resets + 1
    assert rec.mode == CRP_CURRENT and "mode: Retargeting -> CRP w/ current" in rec.events
    loop.run_for(10)
    loop.set_mode(RETARGETING)
    loop.run_for(10)
    assert steps(hand.sent) <= spec.max_step_rad + 1e-12


def test_watchdog_holds_target_after_stream_goes_quiet(spec):
    loop, hand, clock = make_loop(spec)
    stream = Stream()
    loop.add_stream(stream)
    for i in range(5):
        clock.t = i / 30
        stream.value = (clock.t, np.full(spec.n_joints, 0.05 * (i + 1)))  # stamped on arrival
        loop.step_once()
    clock.t += 0.2  # quiet, but within 250 ms: still tracking the last command
    rec = loop.step_once()
    assert rec.held == ""
    clock.t += 0.1  # now 300 ms since the last sample
    held = loop.run_for(3)
    assert all(r.held == "watchdog" for r in held)
    np.testing.assert_array_equal(hand.sent[-1], hand.sent[-3])
    assert any("quiet" in w for w in loop.warnings)
    stream.value = (clock.t, np.full(spec.n_joints, 0.5))  # stream resumes
    rec = loop.step_once()
    assert rec.held == "" and "stream resumed" in rec.events
    # a UI command after a quiet stream takes over without the watchdog
    clock.t += 1.0
    loop.set_command(np.zeros(spec.n_joints))
    assert loop.step_once().held == ""


def test_estop_freezes_at_measured_position_until_released(spec):
    block = np.full(spec.n_joints, 0.2)  # fingers press on an object at 0.2 rad
    loop, hand, _ = make_loop(spec, block=block)
    loop.set_command(np.clip(np.full(spec.n_joints, 0.6), spec.lower_array, spec.upper_array))
    loop.run_for(10)
    assert np.all(hand.sent[-1] > 0.5)
    loop.set_estop(True)
    measured = hand.read().q
    rec = loop.step_once()
    assert rec.held == "estop"
    np.testing.assert_allclose(hand.sent[-1], measured)
    loop.set_command(np.zeros(spec.n_joints))  # ignored while stopped
    loop.run_for(5)
    np.testing.assert_allclose(hand.sent[-1], measured)
    loop.set_estop(False)  # what was commanded while stopped is dropped: the command is where the hand is
    loop.run_for(3)
    np.testing.assert_allclose(loop.q_cmd, spec.clip(measured))
    assert np.abs(hand.sent[-1] - measured).max() < 1e-9
    loop.set_command(np.zeros(spec.n_joints))  # a new command after the release moves it, rate-limited
    loop.run_for(1)
    assert np.abs(hand.sent[-1] - measured).max() <= spec.max_step_rad + 1e-12
    assert np.all(hand.sent[-1] < measured)


def test_recorder_gets_one_frame_per_tick_and_failure_stops_recording(spec):
    loop, hand, _ = make_loop(spec)

    class Rec:
        def __init__(self, fail_at=None):
            self.frames = []
            self.fail_at = fail_at

        def add_frame(self, frame):
            if len(self.frames) == self.fail_at:
                raise OSError("disk full")
            self.frames.append(frame)

    rec = Rec()
    loop.attach_recorder(rec, lambda r: r.tick)
    loop.run_for(7)
    assert loop.detach_recorder() is rec
    loop.run_for(3)
    assert rec.frames == list(range(7))
    bad = Rec(fail_at=2)
    loop.attach_recorder(bad, lambda r: r.tick)
    loop.run_for(4)
    assert len(bad.frames) == 2 and any("disk full" in w for w in loop.warnings)
    assert len(hand.sent) == 14  # the hand kept being driven


def test_paced_thread_runs_near_its_rate(spec):
    loop, hand, _ = make_loop(spec, hz=100.0)
    import time

    loop.start()
    time.sleep(0.5)
    loop.stop()
    assert loop.error is None
    assert 0 < loop.stats.ticks <= 60  # paced: a free-running fake hand would tick thousands of times
    assert set(loop.stats.timings_ms) >= {"physics", "policy", "telemetry", "recording", "ui", "total"}


def test_unknown_mode_and_bad_rate_are_clear_errors(spec):
    loop, _, _ = make_loop(spec)
    from teleop.assist import AssistError

    with pytest.raises(AssistError, match="not available"):
        loop.set_mode("CRP w/o current")
    with pytest.raises(AssistError, match="unknown mode"):
        loop.set_assist("Turbo", Retargeting())
    with pytest.raises(LoopError, match="rate"):
        ControlLoop(FakeHand(spec), LoopConfig(hz=0))


def test_a_real_hand_gets_no_wrist_and_reports_no_sim_data(spec):
    loop, hand, _ = make_loop(spec, simulated=False)
    loop.set_wrist([0.1, 0.0, 0.3], [1.0, 0, 0, 0])  # nothing to send it to: never recorded as sent
    loop.set_command(np.full(spec.n_joints, 0.1))
    recs = loop.run_for(3)
    assert len(hand.sent) == 3 and hand.q[0] > 0  # commanded, and it moved on its own
    for r in recs:
        assert r.wrist_pos is None and r.wrist_quat is None
        assert r.wrist_meas_pos is None and r.forces is None


def test_a_sim_hand_without_scene_is_stepped_and_gets_the_wrist(spec):
    loop, hand, _ = make_loop(spec)
    rec = loop.step_once()
    assert hand.sim.steps == 1
    np.testing.assert_array_equal(rec.wrist_pos, [0.0, 0.0, 0.3])  # held where its target was
    loop.set_wrist([0.1, 0.2, 0.3], [0.0, 1.0, 0, 0])
    rec = loop.step_once()
    np.testing.assert_array_equal(hand.sim.target[0], [0.1, 0.2, 0.3])
    np.testing.assert_array_equal(rec.wrist_meas_pos, [0.1, 0.2, 0.3])
    np.testing.assert_array_equal(rec.forces, np.full(4, 0.5))


class QuantizingScene:
    """A scene whose hand takes targets on a 0.01 rad grid: `step` returns what was really sent."""

    def __init__(self, hand):
        self.hand = hand
        self.returned: list[np.ndarray] = []

    def step(self, cmd):
        q_sent = self.hand.command(np.round(np.asarray(cmd.q_ref) / 0.01) * 0.01)
        self.hand.sim.set_wrist_target(cmd.wrist_pos, cmd.wrist_quat)
        self.hand.sim.step()
        self.returned.append(q_sent)
        return q_sent

    def ground_truth(self) -> dict:
        return {}


def test_the_loop_keeps_the_q_sent_that_scene_step_returns(spec):
    hand = FakeHand(spec)
    scene = QuantizingScene(hand)
    loop = ControlLoop(hand, LoopConfig(), scene=scene, clock=Clock())
    loop.set_command(np.full(spec.n_joints, 0.123))
    recs = loop.run_for(3)
    for rec, q_sent in zip(recs, scene.returned):
        np.testing.assert_array_equal(rec.q_ref, q_sent)  # not the loop's own (unquantized) clip
    np.testing.assert_array_equal(loop.q_sent, scene.returned[-1])
    assert abs(recs[-1].q_ref[0] - 0.12) < 1e-12  # 0.123 on the 0.01 grid


def test_active_assist_is_the_running_modes_object(spec):
    loop, _, _ = make_loop(spec)
    assert loop.active_assist().name == RETARGETING and loop.active_assist().checkpoint is None
    crp = CRPAssist(FakePolicy(), CRP_CURRENT, checkpoint="c.pt")
    loop.set_assist(CRP_CURRENT, crp)
    assert loop.active_assist().name == RETARGETING  # registered, not running yet
    loop.set_mode(CRP_CURRENT)
    loop.step_once()
    assert loop.active_assist() is crp and loop.active_assist().checkpoint == "c.pt"


def test_a_frame_function_may_skip_a_tick(spec):
    loop, _, _ = make_loop(spec)
    frames = []

    class Rec:
        def add_frame(self, frame):
            frames.append(frame)

    loop.attach_recorder(Rec(), lambda r: None if r.tick % 2 else r.tick)
    loop.run_for(5)
    assert frames == [0, 2, 4] and loop.stats.frames_recorded == 3


def test_ui_command_latency_is_arrival_to_sent_and_skips_held_ticks(spec):
    loop, hand, clock = make_loop(spec)
    clock.t = 1.0
    loop.set_command(np.full(spec.n_joints, 0.1), source="ui", arrival=0.96)  # arrived 40 ms ago
    loop.step_once()
    loop.step_once()  # no new command: no new sample
    np.testing.assert_allclose(loop.latency_samples()["ui"], [40.0])
    loop.set_command(np.full(spec.n_joints, 0.2))  # arrival None: stamped now
    clock.t = 1.01
    loop.step_once()
    np.testing.assert_allclose(loop.latency_samples()["ui"], [40.0, 10.0])
    loop.set_estop(True)
    loop.set_command(np.full(spec.n_joints, 0.3), arrival=1.0)
    loop.step_once()  # held by the E-stop: nothing went out, no latency
    assert len(loop.latency_samples()["ui"]) == 2 and len(loop.latency_samples()["stream"]) == 0
