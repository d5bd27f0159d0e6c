"""crp.recorder: queue + writer thread, atomic rename, crash recovery, errors that reach the caller."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from crp.episode import EpisodeMeta, read_episode
from crp.recorder import Frame, Recorder, RecorderError, recover
from hands.spec import get_hand

ROOT = Path(__file__).resolve().parents[1]


def _meta(**kw) -> EpisodeMeta:
    return EpisodeMeta.for_hand(get_hand("leap"), task="grasp", object="apple", **kw)


def _frame(i: int, n: int = 16, goal: bool = False) -> Frame:
    v = np.full(n, float(i))
    return Frame(
        t=i / 30.0,
        q=v,
        dq=v + 1,
        current=v * 10,
        q_cmd=v + 2,
        q_ref=v + 3,
        wrist_pos=np.array([i, 0.0, 0.0]),
        wrist_quat=np.array([1.0, 0, 0, 0]),
        wrist_target_pos=np.array([0.0, i, 0.0]),
        wrist_target_quat=np.array([0.0, 1, 0, 0]),
        goal=np.full(9, float(i)) if goal else None,
        sim={"fingertip_forces": np.full(4, 0.5 * i)},
    )


def test_records_frames_in_order_and_renames_on_stop(tmp_path):
    with Recorder(tmp_path, flush_interval=0.05) as rec:
        final = rec.start(_meta(seed=3), name="take")
        assert final == tmp_path / "take.h5"
        for i in range(100):
            rec.add_frame(_frame(i, goal=True))
        assert rec.stop(keep=True, metrics={"success": False, "time_s": 3.3}) == final
        rec.wait()
    ep = read_episode(final)
    assert ep.n_frames == 100 and not (tmp_path / "take.h5.partial").exists()
    np.testing.assert_array_equal(ep.qpos[:, 0], np.arange(100))
    np.testing.assert_array_equal(ep.action[:, 5], np.arange(100) + 2)
    np.testing.assert_array_equal(ep.q_ref[:, 5], np.arange(100) + 3)
    np.testing.assert_array_equal(ep.wrist_target[7], [0, 7, 0, 0, 1, 0, 0])
    np.testing.assert_array_equal(ep.goal[:, 4], np.arange(100))
    np.testing.assert_array_equal(ep.sim["fingertip_forces"][:, 0], 0.5 * np.arange(100))
    assert ep.meta.metrics == {"success": False, "time_s": 3.3} and ep.meta.seed == 3


def test_frame_copies_caller_buffers(tmp_path):
    buf = np.zeros(16)
    with Recorder(tmp_path) as rec:
        path = rec.start(_meta())
        for i in range(3):
            buf[:] = i  # a control loop reusing one buffer must not corrupt earlier frames
            f = _frame(i)
            rec.add_frame(Frame(**{**f.__dict__, "q": buf}))
        rec.stop()
        rec.wait()
    np.testing.assert_array_equal(read_episode(path).qpos[:, 0], [0, 1, 2])


def test_back_to_back_takes_never_mix_frames(tmp_path):
    # the next take starts before the writer has drained the previous one's frames
    with Recorder(tmp_path, flush_interval=1.0) as rec:
        paths = []
        for k, count in enumerate((5, 40, 1)):
            paths.append(rec.start(_meta(seed=k), name=f"take{k}"))
            for i in range(count):
                rec.add_frame(_frame(100 * k + i))
            rec.stop(keep=True)
        rec.wait()
    for k, (path, count) in enumerate(zip(paths, (5, 40, 1))):
        ep = read_episode(path)
        assert ep.meta.seed == k
        np.testing.assert_array_equal(ep.qpos[:, 0], 100 * k + np.arange(count))


def test_discard_and_unique_names(tmp_path):
    with Recorder(tmp_path) as rec:
        a = rec.start(_meta(), name="same")
        rec.add_frame(_frame(0))
        assert rec.stop(keep=False) is None
        rec.wait()
        assert list(tmp_path.iterdir()) == []
        a = rec.start(_meta(), name="same")
        rec.add_frame(_frame(0))
        rec.stop()
        b = rec.start(_meta(), name="same")
        rec.add_frame(_frame(1))
        rec.stop()
        rec.wait()
    assert a.name == "same.h5" and b.name == "same-2.h5"
    assert read_episode(b).qpos[0, 0] == 1


def test_misuse_is_a_clear_error(tmp_path):
    with Recorder(tmp_path) as rec:
        with pytest.raises(RecorderError, match="not recording"):
            rec.add_frame(_frame(0))
        with pytest.raises(RecorderError, match="not recording"):
            rec.stop()
        rec.start(_meta(), name="x")
        with pytest.raises(RecorderError, match="still recording"):
            rec.start(_meta())
        rec.stop(keep=False)


def test_unwritable_folder_is_a_clear_error_and_caller_keeps_running(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("a file where the folder should be")
    rec = Recorder(blocker / "sub")
    with pytest.raises(RecorderError, match="cannot create recording folder"):
        rec.start(_meta())
    assert not rec.recording
    rec.close()


def test_a_writer_process_that_dies_loses_only_its_take(tmp_path):
    # a native crash of the HDF5 writer (what a full disk did in-process) costs the take, not the caller
    seen = []
    rec = Recorder(tmp_path, flush_interval=0.01, on_error=seen.append)
    first = rec.start(_meta(), name="first")
    rec.add_frame(_frame(0))
    rec.stop()
    rec.wait()
    rec.start(_meta(), name="crashed")
    rec.add_frame(_frame(1))
    rec.wait()
    pid = rec._writer.pid
    os.kill(pid, signal.SIGKILL)  # as a native crash would end it (SIGKILL: no core file)
    rec.add_frame(_frame(2))
    rec.wait()
    assert isinstance(rec.error, RecorderError) and seen == [rec.error] and not rec.recording
    assert "writer process killed by SIGKILL" in str(rec.error) and "crashed.h5.partial" in str(rec.error)
    with pytest.raises(RecorderError, match="The take is lost; crashed.h5.partial stays"):
        rec.stop()
    assert read_episode(first).n_frames == 1  # the earlier take is untouched
    path = rec.start(_meta(), name="next")  # a fresh writer process
    rec.add_frame(_frame(5))
    rec.stop()
    rec.wait()
    assert rec._writer.pid != pid
    assert rec.error is None and read_episode(path).qpos[0, 0] == 5
    (out,) = recover(tmp_path)  # the crashed take held one flushed frame
    assert out.name == "crashed.recovered.h5" and read_episode(out).n_frames == 1
    # a failed take the operator discards goes, partial and all (on a full disk that frees space)
    rec.start(_meta(), name="discarded")
    rec.add_frame(_frame(6))
    rec.wait()
    os.kill(rec._writer.pid, signal.SIGKILL)
    rec.add_frame(_frame(7))
    rec.wait()
    assert rec.error is not None and (tmp_path / "discarded.h5.partial").exists()
    assert rec.stop(keep=False) is None
    rec.close()
    assert not (tmp_path / "discarded.h5.partial").exists()


def test_keep_with_no_frames_saves_nothing(tmp_path):
    seen = []
    with Recorder(tmp_path, on_error=seen.append) as rec:
        rec.start(_meta(), name="empty")
        rec.stop(keep=True)
        rec.wait()
    assert seen and "no frames recorded; nothing saved" in str(seen[0])
    assert list(tmp_path.iterdir()) == []


def test_recover_leaves_a_partial_that_is_still_being_written(tmp_path):
    with Recorder(tmp_path, flush_interval=0.01) as rec:
        rec.start(_meta(), name="live")
        rec.add_frame(_frame(0))
        rec.wait()
        with pytest.warns(UserWarning, match="live.h5.partial is open in another process"):
            assert recover(tmp_path) == []
        assert (tmp_path / "live.h5.partial").exists()
        rec.add_frame(_frame(1))
        path = rec.stop()
        rec.wait()
    assert read_episode(path).n_frames == 2


def test_close_while_recording_leaves_recoverable_partial(tmp_path):
    rec = Recorder(tmp_path)
    rec.start(_meta(), name="open")
    for i in range(10):
        rec.add_frame(_frame(i))
    with pytest.warns(UserWarning, match="left as a partial"):
        rec.close()
    assert (tmp_path / "open.h5.partial").exists()
    (out,) = recover(tmp_path)
    ep = read_episode(out)
    assert ep.n_frames == 10 and ep.meta.recovered


WRITER = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    sys.path.insert(0, {root!r})
    from crp.recorder import Frame, Recorder
    from crp.episode import EpisodeMeta
    from hands.spec import get_hand

    out = sys.argv[1]
    rec = Recorder(out, flush_interval=0.05)
    meta = EpisodeMeta.for_hand(get_hand("leap"), task="t")
    def frame(i):
        v = np.full(16, float(i))
        return Frame(t=i / 30, q=v, dq=v, current=v, q_cmd=v, q_ref=v, wrist_pos=v[:3],
                     wrist_quat=np.array([1.0, 0, 0, 0]), wrist_target_pos=v[:3],
                     wrist_target_quat=np.array([1.0, 0, 0, 0]))
    for k in range(2):
        rec.start(meta, name=f"done{{k}}")
        for i in range(50):
            rec.add_frame(frame(i))
        rec.stop(keep=True)
    rec.wait()
    rec.start(meta, name="crashed")
    rec.wait()
    print(rec._writer.pid, flush=True)
    i = 0
    while True:
        rec.add_frame(frame(i))
        i += 1
        if i == 60:
            print("recording", flush=True)
        time.sleep(0.002)
    """
)


def test_sigkill_mid_episode_keeps_earlier_and_recovers_partial(tmp_path):
    script = tmp_path / "writer.py"
    script.write_text(WRITER.format(root=str(ROOT)))
    out = tmp_path / "rec"
    proc = subprocess.Popen([sys.executable, str(script), str(out)], stdout=subprocess.PIPE, text=True)
    try:
        writer = int(proc.stdout.readline())
        assert proc.stdout.readline().strip() == "recording"
        time.sleep(0.4)  # several flushes of the crashed take
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    assert proc.returncode == -signal.SIGKILL
    # its writer process sees the parent go, closes the partial and ends (no orphan keeps writing)
    deadline = time.monotonic() + 20
    while _running(writer) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _running(writer)
    for k in range(2):
        ep = read_episode(out / f"done{k}.h5")
        assert ep.n_frames == 50
        np.testing.assert_array_equal(ep.qpos[:, 0], np.arange(50))
    assert (out / "crashed.h5.partial").exists()
    (rescued,) = recover(out, wait_s=10)
    assert rescued.name == "crashed.recovered.h5"
    ep = read_episode(rescued)
    assert ep.meta.recovered and ep.n_frames >= 60
    np.testing.assert_array_equal(ep.qpos[:, 3], np.arange(ep.n_frames))  # a clean prefix, in order


def _running(pid: int) -> bool:
    """Alive and not a zombie (an orphan's zombie may wait for a reaper that never comes)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(") ")[1][0] != "Z"
    except FileNotFoundError:
        return False


def test_unreadable_partial_is_moved_aside(tmp_path):
    (tmp_path / "bad.h5.partial").write_bytes(b"\x89HDF\r\n\x1a\n garbage after the signature")
    with pytest.warns(UserWarning, match="bad.h5.partial: unreadable partial"):
        (out,) = recover(tmp_path)
    assert out.name == "bad.corrupt" and out.exists() and not (tmp_path / "bad.h5.partial").exists()


def _wristless(i: int) -> Frame:
    f = _frame(i)
    return Frame(
        **{
            **f.__dict__,
            **dict.fromkeys(("wrist_pos", "wrist_quat", "wrist_target_pos", "wrist_target_quat")),
        }
    )


def test_a_take_without_wrist_is_written_with_absent_channels(tmp_path):
    from crp.episode import WRIST_CHANNELS

    with Recorder(tmp_path, flush_interval=0.05) as rec:
        path = rec.start(_meta(absent_channels=WRIST_CHANNELS), name="real")
        for i in range(5):
            rec.add_frame(_wristless(i))
        rec.stop()
        rec.wait()
    ep = read_episode(path)
    assert ep.meta.absent_channels == WRIST_CHANNELS and ep.wrist_pos is None and ep.wrist_target is None
    np.testing.assert_array_equal(ep.qpos[:, 0], np.arange(5))


def test_frames_without_wrist_need_absent_channels_in_the_meta(tmp_path):
    seen = []
    with Recorder(tmp_path, flush_interval=0.05, on_error=seen.append) as rec:
        rec.start(_meta(), name="unmarked")  # says nothing is absent...
        rec.add_frame(_wristless(0))  # ...but the wrist is not there
        rec.wait()
        assert seen and "absent_channels" in str(seen[0]) and "observations/wrist_pos" in str(seen[0])
        with pytest.raises(RecorderError, match="absent_channels"):
            rec.stop()


def test_start_refuses_a_meta_the_writer_would_refuse(tmp_path):
    with Recorder(tmp_path) as rec:
        with pytest.raises(RecorderError, match="assist_mode 'retarget' is not one of"):
            rec.start(_meta(assist_mode="retarget"))
        assert not rec.recording and list(tmp_path.iterdir()) == []


def test_a_partial_keeps_the_modes_switched_in_it_and_recover_reads_them(tmp_path):
    """The assist_table attribute is rewritten before the flush of the batch that brings a new
    (mode, checkpoint): a take left as a partial reads back with every switch in it."""
    import dataclasses
    import warnings

    modes = [("Retargeting", "")] * 4 + [("CRP w/ current", "a.pt")] * 3 + [("CRP w/ current", "b.pt")] * 2
    rec = Recorder(tmp_path, flush_interval=0.05)
    rec.start(_meta(tags=("crash",)), name="crashed")
    for i, mode in enumerate(modes):
        rec.add_frame(dataclasses.replace(_frame(i), assist=mode))
        if i in (3, 6):
            rec.wait(10)  # one batch per mode run
    rec.wait(10)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "left as a partial file": what we want here
        rec.close()
    (out,) = recover(tmp_path)
    ep = read_episode(out)
    assert [(g.start, g.mode, g.checkpoint) for g in ep.assist_segments()] == [
        (0, "Retargeting", ""),
        (4, "CRP w/ current", "a.pt"),
        (7, "CRP w/ current", "b.pt"),
    ]
    assert ep.meta.recovered and ep.meta.tags == ("crash",)
