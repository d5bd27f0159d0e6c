"""Rerun telemetry: saved recordings hold every joint's series (read back with Rerun's own reader)."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from app.loop import TickRecord
from app.telemetry import (
    CausalSmoother,
    Telemetry,
    TelemetryConfig,
    TelemetryError,
    joint_paths,
    rrd_chunks,
    scalar_values,
)
from hands.base import HandState
from hands.spec import get_hand


def record(spec, tick, events=()):
    n = spec.n_joints
    cur = np.arange(n, dtype=float) + tick  # joint j at tick t carries j + t
    state = HandState(tick / 30, np.full(n, 0.1), np.zeros(n), cur)
    q = np.full(n, 0.2)
    return TickRecord(
        tick=tick,
        wall=0.0,
        state=state,
        q_cmd=q,
        intent=np.zeros(n),
        q_ref=q + 0.05,
        q_mode=q,
        mode="Retargeting",
        held="",
        wrist_pos=None,
        wrist_quat=None,
        forces=np.ones(len(spec.fingers)),
        timings={"physics": 1.0, "policy": 0.5},
        events=tuple(events),
        objects={"foam_cup": {"force_n": 0.5, "set_mm": 0.1 * tick, "deformed": tick > 8}},
    )


@pytest.mark.parametrize("hand", ["leap", "dex3"])
def test_saved_rrd_has_current_of_every_joint(tmp_path, hand):
    spec = get_hand(hand)
    path = tmp_path / "run.rrd"
    tel = Telemetry(spec, TelemetryConfig(mode="save", path=path))
    for t in range(12):
        tel.submit(record(spec, t, events=("mode: Retargeting -> CRP w/ current",) if t == 3 else ()))
    tel.close()
    rows = rrd_chunks(path)
    for j, (finger, joint) in enumerate(joint_paths(spec)):
        raw = scalar_values(rows[f"/hand/{finger}/current/{joint}/raw"])
        np.testing.assert_allclose(raw, j + np.arange(12))
        assert f"/hand/{finger}/current/{joint}/smooth" in rows
        assert f"/hand/{finger}/position/{joint}/crp" in rows
    assert "/events" in rows and "/sim_ground_truth/contact_force/" + spec.fingers[0][0] in rows
    np.testing.assert_allclose(scalar_values(rows["/sim_ground_truth/foam_cup/set_mm"]), 0.1 * np.arange(12))
    assert tel.dropped == 0


def test_episode_rrd_kept_or_discarded(tmp_path):
    spec = get_hand("leap")
    tel = Telemetry(spec, TelemetryConfig(mode="off"))
    tel.submit(record(spec, 0))  # off and no episode: nothing is queued
    tel.begin_episode(tmp_path / "ep.rrd.partial")
    for t in range(8):
        tel.submit(record(spec, t))  # the live recording is off: not in the episode either
        if t < 5:
            tel.submit_episode(record(spec, t))
    tel.end_episode(keep=True, final=tmp_path / "ep.rrd")
    tel.submit_episode(record(spec, 8))  # no episode open: ignored
    tel.begin_episode(tmp_path / "gone.rrd.partial")
    tel.submit_episode(record(spec, 9))
    tel.end_episode(keep=False)
    tel.close()
    assert not (tmp_path / "gone.rrd.partial").exists() and not (tmp_path / "ep.rrd.partial").exists()
    rows = rrd_chunks(tmp_path / "ep.rrd")
    assert len(scalar_values(rows["/hand/index/current/index_pip/raw"])) == 5


def test_full_queue_drops_and_counts_without_blocking(tmp_path):
    spec = get_hand("leap")
    tel = Telemetry(spec, TelemetryConfig(mode="save", path=tmp_path / "x.rrd", queue_size=4))
    gate = threading.Event()
    real_send = tel._send
    tel._send = lambda batch, sink: (gate.wait(5), real_send(batch, sink))  # a stalled viewer connection
    for t in range(50):
        tel.submit(record(spec, t))
    assert tel.dropped >= 50 - 4 - 4 * 4  # at most one worker batch in flight plus the queue
    gate.set()
    tel.close()


def test_smoother_is_causal_median_then_mean():
    sm = CausalSmoother(1, 3)
    out = [sm(np.array([x]))[0] for x in [0.0, 0.0, 30.0, 0.0, 0.0]]
    # the spike at step 2 is removed by the median: medians 0,0,0,0,0
    assert out == [0.0, 0.0, 0.0, 0.0, 0.0]
    sm = CausalSmoother(1, 2)
    out = [sm(np.array([x]))[0] for x in [0.0, 2.0, 4.0]]
    # medians over 2: 0, 1, 3; means over 2 of those: 0, 0.5, 2
    assert out == [0.0, 0.5, 2.0]


def test_bad_modes_are_clear_errors(tmp_path):
    spec = get_hand("leap")
    with pytest.raises(TelemetryError, match="unknown --rerun mode"):
        Telemetry(spec, TelemetryConfig(mode="tv"))
    with pytest.raises(TelemetryError, match="needs --rerun-path"):
        Telemetry(spec, TelemetryConfig(mode="save"))
    with pytest.raises(TelemetryError, match="must end in .rrd"):
        Telemetry(spec, TelemetryConfig(mode="save", path=tmp_path / "x.txt"))


def test_a_stalled_viewer_never_holds_the_loop_and_the_newest_records_get_through(tmp_path):
    """Rerun blocking on channel space (a viewer that never reads) stalls only the telemetry
    worker: the control loop ticks on, the queue stays bounded, the oldest live records make
    room and are counted, and once the sink moves again the newest ticks reach it."""
    from app.loop import ControlLoop, LoopConfig
    from hands.sim import SimHand

    spec = get_hand("leap")
    tel = Telemetry(spec, TelemetryConfig(mode="save", path=tmp_path / "live.rrd", queue_size=64))
    release, seen = threading.Event(), []
    send = tel._send_batches

    def stalled(batches):
        release.wait(60)  # the sink is blocked, as Rerun's batcher was under load
        seen.extend(r.tick for r in batches["data"])
        send(batches)

    tel._send_batches = stalled
    loop = ControlLoop(SimHand(spec, noise=False), LoopConfig(hz=30))
    loop.sinks.append(tel.submit)
    try:
        for _ in range(600):  # 20 s of ticks, unpaced: none may wait for the viewer
            loop.step_once()
        assert loop.stats.ticks == 600
        assert tel._q.qsize() <= 64 and tel.dropped >= 600 - 64 - (4 * 64 + 1)
        release.set()
        tel.flush()
    finally:
        release.set()
        tel.close()
    assert 599 in seen  # drop-oldest: the newest tick got through
    assert len(seen) == 600 - tel.dropped and len(set(seen)) == len(seen)
    assert seen == sorted(seen)  # what arrives keeps its order


def _paced_take(tmp_path, name: str, episode_batch: int, ticks: int = 60):
    """A take's .rrd fed one tick at a time, as the studio's loop feeds it (the worker wakes per tick)."""
    import time

    spec = get_hand("leap")
    tel = Telemetry(spec, TelemetryConfig(mode="off", episode_batch=episode_batch))
    tel.begin_episode(tmp_path / f"{name}.rrd.partial")
    for t in range(ticks):
        tel.submit_episode(record(spec, t, events=("mode: Retargeting -> Current guard",) if t == 30 else ()))
        time.sleep(0.02)
    tel.end_episode(keep=True, final=tmp_path / f"{name}.rrd")
    tel.close()
    assert tel.dropped == 0
    return tmp_path / f"{name}.rrd"


def test_a_takes_rrd_is_sent_in_batches_and_keeps_every_entity_and_value(tmp_path):
    """Before, every tick was its own chunk per entity (~50x the take's HDF5 file); now a take's
    records are sent episode_batch at a time: a few chunks per entity, the same paths and values."""
    per_tick = _paced_take(tmp_path, "per_tick", episode_batch=1)
    batched = _paced_take(tmp_path, "batched", episode_batch=25)
    a, b = rrd_chunks(per_tick), rrd_chunks(batched)
    assert set(a) == set(b) and "/events" in b and "/timing/physics" in b
    spec = get_hand("leap")
    for j, (finger, joint) in enumerate(joint_paths(spec)):
        path = f"/hand/{finger}/current/{joint}/raw"
        np.testing.assert_allclose(scalar_values(b[path]), j + np.arange(60))
        assert len(b[path]) <= 3  # 60 ticks in batches of at least 25
    np.testing.assert_allclose(scalar_values(b["/sim_ground_truth/foam_cup/set_mm"]), 0.1 * np.arange(60))
    assert sum(map(len, b.values())) * 5 < sum(map(len, a.values()))
    sizes = batched.stat().st_size, per_tick.stat().st_size
    assert sizes[0] * 4 < sizes[1], sizes


def test_episode_batch_must_be_positive():
    with pytest.raises(TelemetryError, match="episode_batch must be at least 1 tick, got 0"):
        Telemetry(get_hand("leap"), TelemetryConfig(mode="off", episode_batch=0))
