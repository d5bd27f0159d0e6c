"""One episode layout from both sources: a studio take (ControlLoop + RecordingSession, no browser)
and a collected episode (eval.rollout.run_episode), both built with crp.episode.make_frame."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from app.studio import Config, Studio
from crp.data import AbsentChannelError, build_dataset, read_episode
from crp.episode import RETARGETING, WRIST_CHANNELS
from crp.recorder import Recorder
from eval.rollout import run_episode
from hands.base import Hand, HandState
from hands.spec import get_hand
from scenes import make_operator, make_scene


def layout_of(path) -> dict[str, tuple]:
    """dataset path -> per-frame shape, as stored."""
    out = {}
    with h5py.File(path, "r") as f:
        f.visititems(
            lambda name, obj: out.update({name: obj.shape[1:]}) if isinstance(obj, h5py.Dataset) else None
        )
    return out


def record_take(studio: Studio, ticks: int) -> tuple:
    """Record `ticks` loop ticks while closing the hand; returns (kept path, the ticks' records)."""
    records = []
    studio.loop.sinks.append(records.append)
    studio.session.start()
    lo, hi = np.asarray(studio.spec.open_pose), np.asarray(studio.spec.closed_pose)
    for k in range(ticks):
        studio.loop.set_command(lo + (k / ticks) * (hi - lo))
        studio.loop.step_once()
    studio.session.stop()
    path = studio.session.finish(keep=True, success=True)
    studio.session.wait()
    studio.loop.sinks.remove(records.append)
    return path, records


@pytest.fixture(scope="module")
def studio_take(tmp_path_factory):
    out = tmp_path_factory.mktemp("studio")
    studio = Studio(Config(task="grasp", object="foam_cup", rerun="off", episode_rrd=False, out=out))
    try:
        yield record_take(studio, 40)
    finally:
        studio.close()


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    out = tmp_path_factory.mktemp("collected")
    scene = make_scene("grasp", object="foam_cup")
    with Recorder(out) as rec:
        result = run_episode(scene, make_operator("demonstrator", scene), recorder=rec, seed=0, name="c")
        rec.wait()
    return out / "c.h5", result


def test_a_studio_take_and_a_collected_episode_have_the_same_keys_and_shapes(studio_take, collected):
    (take, _), (episode, _) = studio_take, collected
    studio_layout, collected_layout = layout_of(take), layout_of(episode)
    assert studio_layout == collected_layout
    assert "sim/fingertip_forces" in studio_layout and "sim/fingertip_force" not in studio_layout
    assert "observations/goal" in studio_layout and "sim/obs_foam_cup_pos" in studio_layout
    a, b = read_episode(take, hand="leap"), read_episode(episode, hand="leap")
    assert set(a.sim) == set(b.sim) and a.meta.absent_channels == b.meta.absent_channels == ()
    assert a.meta.assist_mode == b.meta.assist_mode == RETARGETING
    assert (a.meta.task, a.meta.object) == (b.meta.task, b.meta.object) == ("grasp", "foam_cup")
    for layout in ("teleop", "policy"):  # one dataset from both sources, either layout
        ds = build_dataset([take, episode], layout, eval_fraction=0.5, seed=0)
        assert len(ds.train) + len(ds.eval) == a.n_frames + b.n_frames


def test_a_studio_frame_pairs_the_state_the_mode_saw_with_the_ticks_commands(studio_take):
    take, records = studio_take
    ep = read_episode(take)
    # tick k+1's mode acted on what tick k measured: that is frame k; the first tick only measures
    assert ep.n_frames == len(records) - 1
    for k in range(ep.n_frames):
        np.testing.assert_array_equal(ep.qpos[k], records[k].state.q)
        np.testing.assert_array_equal(ep.current[k], records[k].state.current)
        assert ep.time[k] == records[k].state.stamp
        np.testing.assert_array_equal(ep.action[k], records[k + 1].q_cmd)
        np.testing.assert_array_equal(ep.q_ref[k], records[k + 1].q_ref)
        np.testing.assert_array_equal(ep.wrist_pos[k], records[k].wrist_meas_pos)
        np.testing.assert_array_equal(ep.wrist_target[k, :3], records[k + 1].wrist_pos)
        np.testing.assert_array_equal(ep.sim["fingertip_forces"][k], records[k].forces)


def test_a_collected_frame_pairs_the_state_before_the_command_with_it(collected):
    path, result = collected
    ep = read_episode(path)
    assert ep.n_frames == result["frames"]
    spec = get_hand("leap")
    np.testing.assert_allclose(ep.q_ref, np.clip(ep.action, spec.lower_array, spec.upper_array))
    # the first frame is the reset state: nothing was commanded before it
    assert ep.time[0] == 0.0 and np.all(np.diff(ep.time) > 0)


class RealHand(Hand):
    """A stand-in for a real hand: no sim extras; joints follow the command at once."""

    def __init__(self, spec):
        self.spec = spec
        self.q = np.asarray(spec.open_pose, dtype=float)
        self.t = 0.0

    def read(self) -> HandState:
        self.t += 1 / 30
        return HandState(self.t, self.q.copy(), np.zeros_like(self.q), np.full_like(self.q, 5.0))

    def command(self, q_ref):
        self.q = self._checked_target(q_ref)
        return self.q.copy()

    def close(self):
        pass


def test_a_real_hand_take_stores_no_wrist_and_says_so(tmp_path):
    spec = get_hand("leap")
    studio = Studio(Config(backend="leap", rerun="off", episode_rrd=False, out=tmp_path), hand=RealHand(spec))
    try:
        path, _ = record_take(studio, 12)
    finally:
        studio.close()
    with h5py.File(path, "r") as f:
        assert not any(k in f for k in WRIST_CHANNELS) and "sim" not in f
    ep = read_episode(path)
    assert ep.meta.absent_channels == WRIST_CHANNELS and ep.wrist_pos is None and ep.wrist_target is None
    assert ep.meta.task == "" and ep.n_frames == 11
    assert len(build_dataset(path, "teleop", eval_fraction=0.0).train) == 11
    from app.inspect_cmd import summarise

    assert summarise(tmp_path)["absent_channels"] == dict.fromkeys(WRIST_CHANNELS, 1)
    with pytest.raises(
        AbsentChannelError, match=rf"{path.name}: layout policy needs dataset 'observations/wrist_pos'"
    ):
        build_dataset(path, "policy", eval_fraction=0.0)


def test_rerun_off_writes_no_take_rrd(tmp_path):
    # --rerun off is no Rerun at all: before, each take still wrote its .rrd (~1.4 MB per s of take)
    studio = Studio(Config(task="grasp", rerun="off", out=tmp_path))
    try:
        assert studio.telemetry is None
        path, _ = record_take(studio, 10)
    finally:
        studio.close()
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]


def _partial_take(folder, name: str, frames: int = 4):
    """A take left as a crash leaves it: <name>.h5.partial (readable) and <name>.rrd.partial."""
    import warnings

    from crp.episode import EpisodeMeta, make_frame
    from crp.episode import Measurement as M

    spec = get_hand("leap")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "left as a partial file": what we want here
        rec = Recorder(folder)
        rec.start(EpisodeMeta.for_hand(spec, absent_channels=WRIST_CHANNELS), name=name)
        for i in range(frames):
            q = np.full(spec.n_joints, 0.1 * i)
            state = HandState(i / 30, q, q, q)
            rec.add_frame(make_frame(M(state), q_cmd=q, q_sent=q, wrist_target=None))
        rec.close()
    (folder / f"{name}.rrd.partial").write_bytes(b"rerun bytes up to the crash")


CTRL_C = """
import sys, threading, time
from pathlib import Path
import app.studio as st

out, port = Path(sys.argv[1]), int(sys.argv[2])
real_start = st.Studio.start

def start(self):  # what an operator's Record click does, once the studio is up
    real_start(self)
    self.session.start()

    def report():  # counts, not times: a loaded machine may tick at a few Hz
        while self.loop.stats.frames_recorded < 10:
            time.sleep(0.02)
        print("recording", flush=True)

    threading.Thread(target=report, daemon=True).start()
    return self

st.Studio.start = start
sys.exit(st.main(st.Config(rerun="save", rerun_path=out / "live" / "live.rrd", out=out, http_port=port)))
"""


def test_ctrl_c_while_recording_keeps_the_take_and_start_up_offers_the_unfinished(tmp_path):
    import signal
    import socket
    import subprocess
    import sys

    out = tmp_path / "rec"
    out.mkdir()
    _partial_take(out, "crashed")
    script = tmp_path / "studio.py"
    script.write_text(CTRL_C)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen(
        [sys.executable, str(script), str(out), str(port)], stdout=subprocess.PIPE, text=True
    )
    try:
        lines = []
        while not lines or lines[-1] != "recording":
            line = proc.stdout.readline()
            assert line, f"the studio ended before recording: {lines}"
            lines.append(line.strip())
        proc.send_signal(signal.SIGINT)  # 10 frames into the take
        rest, _ = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 0, rest
    # the start-up offer (stdin is no terminal here: it says how, and leaves them)
    assert f"{out}: 1 unfinished take(s) from a crash or a failed recording:" in lines
    assert any(x.startswith("crashed.h5.partial + crashed.rrd.partial (") for x in lines)
    assert any(f"`cat-studio recover {out}`" in x for x in lines)
    assert (out / "crashed.h5.partial").exists() and (out / "crashed.rrd.partial").exists()
    # Ctrl-C finished the take as Stop -> Keep does, unmarked, with its .rrd; nothing else is partial
    (kept,) = out.glob("grasp_*.h5")
    assert f"the take in progress was kept (unmarked): {kept}" in rest
    ep = read_episode(kept)
    # unmarked by the operator: the success is the sim scene's verdict, and says so
    assert ep.meta.metrics["success_source"] == "sim" and ep.n_frames >= 10
    assert kept.with_suffix(".rrd").exists()
    assert sorted(p.name for p in out.glob("*.partial")) == ["crashed.h5.partial", "crashed.rrd.partial"]


def test_the_ui_offers_to_recover_or_discard_unfinished_takes(tmp_path):
    import socket
    from types import SimpleNamespace

    _partial_take(tmp_path, "one")
    (tmp_path / "two.h5.partial").write_bytes(b"\x89HDF\r\n\x1a\n not an episode")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    studio = Studio(Config(task="grasp", rerun="off", out=tmp_path, http_port=port)).start()
    try:
        ui = studio.ui
        assert ui.unfinished.visible and ui.unfinished_recover.visible and ui.unfinished_discard.visible
        assert "2 unfinished take(s)" in ui.unfinished.content
        assert "one.h5.partial + one.rrd.partial" in ui.unfinished.content
        ui.handoff.connected(1)  # the first page gets control, the second watches
        ui.handoff.connected(2)
        assert ui.controller == 1
        ui._on_unfinished(SimpleNamespace(client_id=2), discard=False)  # a viewer: nothing happens
        assert (tmp_path / "one.h5.partial").exists()
        ui._on_unfinished(SimpleNamespace(client_id=1), discard=False)
        assert not ui.unfinished_recover.visible and not ui.unfinished_discard.visible
        assert "recovered: one.recovered.h5 + one.recovered.rrd" in ui.unfinished.content
        assert "two.corrupt (the episode was unreadable: moved aside)" in ui.unfinished.content
        assert read_episode(tmp_path / "one.recovered.h5").meta.recovered
        assert not list(tmp_path.glob("*.partial"))
    finally:
        studio.close()


def test_a_take_rrd_is_locked_while_written_and_goes_on_discard_even_when_its_sink_failed(
    tmp_path, monkeypatch
):
    from app import telemetry as T
    from crp.writer_process import file_in_use

    tel = T.Telemetry(get_hand("leap"), T.TelemetryConfig(mode="off"))
    try:
        partial, final = T.episode_rrd_paths(tmp_path / "take.h5")
        assert (partial.name, final.name) == ("take.rrd.partial", "take.rrd")
        tel.begin_episode(partial)
        assert tel.flush() and file_in_use(partial)  # recovery elsewhere leaves it alone
        # a full disk: Rerun's file writer is gone and its flush raises
        monkeypatch.setattr(T._Sink, "close", lambda self: OSError(28, "No space left on device"))
        tel.end_episode(keep=False)
        assert tel.flush()
        assert not partial.exists()  # deleted all the same: a discard frees the space
    finally:
        monkeypatch.undo()
        tel.close()


def test_a_mid_take_mode_switch_is_stored_per_frame_and_inspect_shows_it(tmp_path):
    """Before, a take stored only the mode at Record: a switch to Current guard mid-take was lost
    (the file said "Retargeting" throughout)."""
    from app.inspect_cmd import _text, summarise
    from crp.episode import CURRENT_GUARD

    studio = Studio(Config(task="grasp", object="foam_cup", rerun="off", episode_rrd=False, out=tmp_path))
    try:
        loop = studio.loop
        studio.session.start()
        loop.run_for(10)
        loop.set_mode(CURRENT_GUARD)
        loop.run_for(10)
        studio.session.stop()
        path = studio.session.finish(keep=True, tags="slip, retry,  slip ", note="cup slid\nat lift")
        studio.session.wait()
    finally:
        studio.close()
    ep = read_episode(path)
    # frame k carries tick k+1's command (the first tick only measures): ticks 1..9 ran Retargeting
    modes = ep.mode_per_frame()
    assert modes == [RETARGETING] * 9 + [CURRENT_GUARD] * 10
    assert [(g.start, g.mode, g.checkpoint) for g in ep.assist_segments()] == [
        (0, RETARGETING, ""),
        (9, CURRENT_GUARD, ""),
    ]
    assert ep.meta.assist_mode == RETARGETING  # the attribute keeps the mode at Record
    with h5py.File(path, "r") as f:  # tags and note as stored, read without our reader
        assert f.attrs["tags"] == '["slip", "retry"]' and f.attrs["note"] == "cup slid\nat lift"
        assert f["assist"].shape == (19,)
    s = summarise(tmp_path)
    assert s["tags"] == {"slip": 1, "retry": 1}
    (take,) = s["takes"]
    assert [m[2] for m in take["modes"]] == [RETARGETING, CURRENT_GUARD] and take["modes"][1][0] == 9
    text = _text(s)
    assert f"(frame 9): {CURRENT_GUARD}" in text and "tags: slip, retry" in text
    assert "note: cup slid at lift" in text


def test_a_studio_sim_take_has_the_scenes_metrics_and_says_they_are_ground_truth(studio_take):
    take, _ = studio_take
    m = read_episode(take).meta.metrics
    # the grasp scene's own metrics, as a collected episode has them (before: {} and "success n/a")
    for key in ("lift_height_m", "held_s", "deformed", "peak_force_n"):
        assert key in m and key in m["sim_ground_truth"]
    # marked a success by the operator: that is `success`; the scene's verdict is kept apart
    assert m["success"] is True and m["success_source"] == "operator"
    assert m["sim_success"] is False and "sim_success" in m["sim_ground_truth"]
    assert m["frames"] == 39 and m["duration_s"] == pytest.approx(39 / 30)
    assert m["mode_share"] == {RETARGETING: 1.0} and m["mode_switches"] == 0
    assert m["peak_current"] > 0 and m["current_unit"] == "mA"


def test_a_real_hand_take_has_the_metrics_that_need_no_ground_truth(tmp_path):
    spec = get_hand("leap")
    studio = Studio(Config(backend="leap", rerun="off", episode_rrd=False, out=tmp_path), hand=RealHand(spec))
    try:
        studio.session.start()
        studio.loop.run_for(7)
        studio.session.stop()
        path = studio.session.finish(keep=True)  # unmarked
        studio.session.wait()
    finally:
        studio.close()
    m = read_episode(path).meta.metrics
    assert "success" not in m and "sim_ground_truth" not in m
    assert m["frames"] == 6 and m["mode_share"] == {RETARGETING: 1.0}
    assert m["peak_current"] == 5.0 and m["peak_current_joint"] == spec.joint_names[0]


def test_bad_tags_leave_the_take_stopped_to_be_kept_once_fixed(tmp_path):
    from crp.errors import EpisodeError

    studio = Studio(Config(task="grasp", rerun="off", episode_rrd=False, out=tmp_path))
    try:
        studio.session.start()
        studio.loop.run_for(4)
        studio.session.stop()
        with pytest.raises(EpisodeError, match=r"tag 'x{65}' must be a non-empty text of at most 64"):
            studio.session.finish(keep=True, tags="ok, " + "x" * 65)
        path = studio.session.finish(keep=True, tags="ok")  # nothing recorded was lost
        studio.session.wait()
    finally:
        studio.close()
    ep = read_episode(path)
    assert ep.meta.tags == ("ok",) and ep.n_frames == 3
