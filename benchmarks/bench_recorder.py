"""Recorder latency and throughput: what the control loop pays per frame and per save.

Episode: the LEAP hand (16 joints) at 30 Hz for 60 s = 1800 frames, with goal and
fingertip forces, through `crp.recorder.Recorder` into a temporary folder.

Time compression (stated in `recorder_time_compression`): frames are fed at
C x 30 Hz with `flush_interval = 0.5 / C` s, so every flush writes the same
15-frame batch as in real time and the writer flushes the same 120 times per
episode; only the idle gaps between ticks shrink (which makes contention for
the interpreter between control loop and writer worse, not better). Each
add_frame is timed on its own; `..._during_flush_` figures use only the calls
that overlapped a batch write of the writer thread (their count is reported),
so the worst case is measured while the writer is flushing.

Figures:
  recorder_add_frame_max_ms               worst add_frame over the 60 s episode (target: 1 ms), wall
                                          clock, so it includes the OS preempting this process
  recorder_add_frame_baseline_max_ms      the machine's own jitter: worst bare queue put in the same
                                          paced loop with no recorder (compare with the figure above)
  recorder_add_frame_max_during_flush_ms  worst add_frame that overlapped a batch write
  recorder_add_frame_p99_ms, _p999_ms     percentiles; _over_1ms: how many calls took over 1 ms
  recorder_add_frame_overlapping_flushes  how many add_frame calls overlapped a batch write
  recorder_flushes                        batch writes in the episode
  recorder_writer_batch_max_ms            longest batch write (h5py holds the interpreter lock for
                                          it: the most the writer can delay a waking control loop)
  recorder_stop_ms                        stop(keep=True) of the 60 s episode (target: 100 ms)
  recorder_stop_to_file_ms                stop until the renamed file is on disk (wait())
  recorder_frames_per_s                   sustained: frames queued as fast as possible until on disk
  recorder_bench_load_avg_1min            the machine's load while measuring (context for the maxima)
  recorder_rrd_bytes_per_s                a take's .rrd (app.telemetry's episode sink): bytes per s of
                                          take, LEAP in a sim scene (forces, one object, 6 timing
                                          stages), RRD_SECONDS s fed in real time at 30 Hz as the
                                          studio's loop does (the chunking depends on that pacing)
  recorder_rrd_chunks                     chunks in that file (Rerun's RrdReader); ..._entities: entity
                                          paths (one chunk each would be the least)
  recorder_h5_bytes_per_s                 the same take's HDF5 file, for comparison

`python benchmarks/bench_recorder.py --rrd` runs only the .rrd take (also against an older
checkout: PYTHONPATH=that checkout).
"""

from __future__ import annotations

import os
import queue
import tempfile
import time
from pathlib import Path

import numpy as np

from crp.episode import EpisodeMeta, read_episode
from crp.recorder import Frame, Recorder
from hands.spec import get_hand

HZ = 30.0
SECONDS = 60.0
COMPRESSION = 10.0
REAL_FLUSH_S = 0.5  # the Recorder default
SUSTAINED_FRAMES = 20_000


def _frames(n_frames: int, n: int, seed: int = 0) -> list[Frame]:
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n_frames):
        v = rng.normal(size=n)
        out.append(
            Frame(
                t=i / HZ,
                q=v,
                dq=v,
                current=100 * v,
                q_cmd=v,
                q_ref=v,
                wrist_pos=v[:3],
                wrist_quat=np.array([1.0, 0, 0, 0]),
                wrist_target_pos=v[:3],
                wrist_target_quat=np.array([1.0, 0, 0, 0]),
                goal=np.zeros(9),
                sim={"fingertip_forces": np.abs(v[:4])},
            )
        )
    return out


def _instrument(rec: Recorder) -> list[tuple[float, float]]:
    """Record (start, end) perf_counter intervals of the writer's batch writes."""
    spans: list[tuple[float, float]] = []
    inner = rec._write_pending  # the writer thread looks the method up per call

    def timed(take):
        had = bool(take.inbox or take.pending)
        t0 = time.perf_counter()
        inner(take)
        if had:
            spans.append((t0, time.perf_counter()))

    rec._write_pending = timed
    return spans


def _pace(t_next: float) -> None:
    """Sleep like a control loop (releasing the interpreter to the writer), spin the last 0.5 ms."""
    remaining = t_next - time.perf_counter()
    if remaining > 1e-3:
        time.sleep(remaining - 5e-4)
    while time.perf_counter() < t_next:
        pass


def _baseline_max_ms(frames: list[Frame]) -> float:
    """The machine's own jitter: the same paced loop timing a bare queue put, no recorder, no writer."""
    q: queue.SimpleQueue = queue.SimpleQueue()
    period = 1.0 / (HZ * COMPRESSION)
    worst, t_next = 0.0, time.perf_counter()
    for frame in frames:
        _pace(t_next)
        t0 = time.perf_counter()
        q.put(frame)
        worst = max(worst, time.perf_counter() - t0)
        t_next += period
    return 1e3 * worst


def _paced_episode(out: Path, meta: EpisodeMeta, frames: list[Frame]) -> dict:
    period = 1.0 / (HZ * COMPRESSION)
    rec = Recorder(out, flush_interval=REAL_FLUSH_S / COMPRESSION)
    spans = _instrument(rec)
    calls = np.zeros((len(frames), 2))
    path = rec.start(meta, name="paced")
    t_next = time.perf_counter()
    for i, frame in enumerate(frames):
        _pace(t_next)
        t0 = time.perf_counter()
        rec.add_frame(frame)
        calls[i] = (t0, time.perf_counter())
        t_next += period
    t0 = time.perf_counter()
    rec.stop(keep=True, metrics={"success": True})
    stop_ms = 1e3 * (time.perf_counter() - t0)
    rec.wait()
    to_file_ms = 1e3 * (time.perf_counter() - t0)
    rec.close()
    n_read = read_episode(path).n_frames
    if n_read != len(frames):
        raise RuntimeError(f"{path}: {n_read} frames on disk, {len(frames)} recorded")
    dur = 1e3 * (calls[:, 1] - calls[:, 0])
    spans_a = np.array(spans) if spans else np.zeros((0, 2))
    overlap = np.zeros(len(calls), dtype=bool)
    for s, e in spans_a:
        overlap |= (calls[:, 0] < e) & (calls[:, 1] > s)
    return {
        "recorder_add_frame_max_ms": round(float(dur.max()), 4),
        "recorder_add_frame_max_during_flush_ms": round(float(dur[overlap].max()), 4)
        if overlap.any()
        else 0.0,
        "recorder_add_frame_p99_ms": round(float(np.percentile(dur, 99)), 4),
        "recorder_add_frame_p999_ms": round(float(np.percentile(dur, 99.9)), 4),
        "recorder_add_frame_over_1ms": int((dur > 1.0).sum()),
        "recorder_add_frame_overlapping_flushes": int(overlap.sum()),
        "recorder_flushes": len(spans),
        "recorder_writer_batch_max_ms": round(float(1e3 * (spans_a[:, 1] - spans_a[:, 0]).max()), 3)
        if len(spans_a)
        else 0.0,
        "recorder_stop_ms": round(stop_ms, 3),
        "recorder_stop_to_file_ms": round(to_file_ms, 3),
    }


def _sustained(out: Path, meta: EpisodeMeta, frames: list[Frame]) -> float:
    rec = Recorder(out)
    t0 = time.perf_counter()
    path = rec.start(meta, name="sustained")
    for frame in frames:
        rec.add_frame(frame)
    rec.stop(keep=True)
    rec.wait()
    elapsed = time.perf_counter() - t0
    rec.close()
    if read_episode(path).n_frames != len(frames):
        raise RuntimeError(f"{path}: frame count mismatch in the sustained run")
    return len(frames) / elapsed


RRD_SECONDS = 20.0


def _tick_record(spec, tick: int, rng):
    from app.loop import TickRecord
    from hands.base import HandState

    n = spec.n_joints
    q = rng.normal(size=n)
    stages = ("input", "policy", "physics", "telemetry", "recording", "ui")
    return TickRecord(
        tick=tick,
        wall=tick / HZ,
        state=HandState(tick / HZ, q, rng.normal(size=n), 100 * rng.normal(size=n)),
        q_cmd=q,
        intent=np.zeros(n),
        q_ref=q,
        q_mode=q,
        mode="Retargeting",
        held="",
        wrist_pos=None,
        wrist_quat=None,
        forces=np.abs(rng.normal(size=len(spec.fingers))),
        timings={s: float(rng.uniform()) for s in stages},
        events=("recording started",) if tick == 0 else (),
        objects={"foam_cup": {"force_n": float(rng.uniform()), "set_mm": 0.0, "deformed": False}},
    )


def rrd_take(out: Path, seconds: float = RRD_SECONDS) -> dict:
    """A take's .rrd, written as the studio writes it: bytes per s, chunks, entities."""
    from app.telemetry import Telemetry, TelemetryConfig, rrd_chunks

    spec = get_hand("leap")
    rng = np.random.default_rng(0)
    tel = Telemetry(spec, TelemetryConfig(mode="off"))
    partial, final = out / "take.rrd.partial", out / "take.rrd"
    tel.begin_episode(partial)
    n = int(seconds * HZ)
    t_next = time.perf_counter()
    for tick in range(n):
        tel.submit_episode(_tick_record(spec, tick, rng))
        t_next += 1.0 / HZ
        _pace(t_next)
    tel.end_episode(True, final)
    tel.close()
    chunks = rrd_chunks(final)
    return {
        "recorder_rrd_bytes_per_s": round(final.stat().st_size / (n / HZ)),
        "recorder_rrd_chunks": sum(len(c) for c in chunks.values()),
        "recorder_rrd_entities": len(chunks),
        "recorder_rrd_take_s": n / HZ,
    }


def run() -> dict:
    spec = get_hand("leap")
    n = len(spec.joint_names)
    meta = EpisodeMeta.for_hand(spec, task="bench", operator="bench")
    frames = _frames(int(HZ * SECONDS), n)
    with tempfile.TemporaryDirectory(prefix="bench_recorder_") as tmp:
        figures = _paced_episode(Path(tmp), meta, frames)
        figures["recorder_add_frame_baseline_max_ms"] = round(_baseline_max_ms(frames), 4)
        reps = _frames(SUSTAINED_FRAMES, n, seed=1)
        figures["recorder_frames_per_s"] = round(_sustained(Path(tmp), meta, reps))
        h5 = Path(tmp) / "paced.h5"  # the paced 60 s episode
        figures["recorder_h5_bytes_per_s"] = round(h5.stat().st_size / SECONDS)
        figures.update(rrd_take(Path(tmp)))
    figures["recorder_time_compression"] = COMPRESSION
    figures["recorder_episode_frames"] = len(frames)
    figures["recorder_bench_load_avg_1min"] = round(os.getloadavg()[0], 2)
    return figures


if __name__ == "__main__":
    import sys

    if "--rrd" in sys.argv[1:]:
        with tempfile.TemporaryDirectory(prefix="bench_rrd_") as tmp:
            figures = rrd_take(Path(tmp))
    else:
        figures = run()
    for k, v in figures.items():
        print(f"{k} = {v}")
