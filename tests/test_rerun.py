"""Re-running a recorded take in sim (eval.rerun, `cat-studio rerun`) and playing it back (app.playback).

The episodes are real rollouts of the grasp scene (novice on the foam cup, 10 s), recorded with the
project's own recorder, so a re-run is compared against what the scene really did.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from app.cli import main as cli
from app.playback import Playback, list_takes, takes_markdown
from app.ui_plots import FeelSink
from crp.episode import (
    CRP_CURRENT,
    CURRENT_GUARD,
    RETARGETING,
    SIM_MJ_MOCAP,
    SIM_MJ_QPOS,
    WRIST_CHANNELS,
    read_episode,
    write_episode,
)
from crp.recorder import Recorder
from eval.rerun import (
    AS_RECORDED,
    RERUN_DIR,
    Method,
    RerunError,
    SwitchingAssist,
    TakeRerun,
    build_assist,
    markdown_table,
)
from eval.rollout import run_episode
from hands.mjcf import WRIST_JOINT
from scenes import make_operator, make_scene

CKPT = Path(__file__).resolve().parents[1] / "crp" / "checkpoints" / "leap_grasp_teleop_wrist.pt"
SEED = 3


def collect(folder: Path, assist=None, seed: int = SEED) -> Path:
    scene = make_scene("grasp", seed=seed, object="foam_cup")
    rec = Recorder(folder)
    try:
        out = run_episode(scene, make_operator("novice", scene), assist, recorder=rec, seed=seed)
        rec.wait(30)
    finally:
        rec.close()
    return Path(out["path"])


@pytest.fixture(scope="module")
def take(tmp_path_factory) -> Path:
    return collect(tmp_path_factory.mktemp("takes"))


def arrays_of(ep, sl=slice(None)) -> dict:
    """An episode's datasets (as write_episode takes them), frames `sl`."""
    out = {"time": ep.time[sl], "observations/qpos": ep.qpos[sl], "observations/qvel": ep.qvel[sl]}
    out.update({"observations/current": ep.current[sl], "action": ep.action[sl], "q_ref": ep.q_ref[sl]})
    for key, value in (("observations/wrist_pos", ep.wrist_pos), ("observations/wrist_quat", ep.wrist_quat)):
        if value is not None:
            out[key] = value[sl]
    if ep.wrist_target is not None:
        out["wrist_target"] = ep.wrist_target[sl]
    out.update({f"sim/{k}": np.asarray(v)[sl] for k, v in ep.sim.items()})
    return out


def test_a_rerun_under_its_own_mode_reproduces_the_collected_episode(take):
    ep = read_episode(take)
    res = TakeRerun(take).run(Method(RETARGETING))
    again = read_episode(res.path)
    assert res.lead_in_frames == 0  # a collected episode starts at the scene's reset
    assert Path(res.path).parent == take.parent / RERUN_DIR
    assert again.n_frames == ep.n_frames
    np.testing.assert_array_equal(again.qpos, ep.qpos)
    np.testing.assert_array_equal(again.q_ref, ep.q_ref)
    for key in ("deformed", "deformation_mm", "peak_force_n", "lift_height_m", "dropped", "success"):
        assert res.metrics[key] == ep.meta.metrics[key], key
    assert ep.meta.metrics["deformed"]  # the novice crushes the cup under plain retargeting


def test_a_rerun_under_crp_changes_what_was_sent_and_says_so(take):
    ep = read_episode(take)
    results = TakeRerun(take).compare([Method(RETARGETING), Method(CRP_CURRENT, str(CKPT))])
    recorded, plain, crp = results
    assert not recorded.rerun and recorded.metrics == ep.meta.metrics
    again = read_episode(crp.path)
    np.testing.assert_array_equal(again.action, ep.action)  # the same operator...
    assert np.abs(again.q_ref - ep.q_ref).max() > 0.05  # ...another target sent
    assert set(again.mode_per_frame()) == {CRP_CURRENT}
    assert again.meta.checkpoint == str(CKPT)
    assert crp.metrics["peak_force_n"] != plain.metrics["peak_force_n"]
    table = markdown_table(results)
    assert "recorded (Retargeting)" in table and "CRP w/ current (leap_grasp_teleop_wrist.pt)" in table
    assert "peak N on object" in table.splitlines()[0]


def test_as_recorded_follows_the_switches_inside_a_take(tmp_path):
    spec = make_scene("grasp", seed=SEED, object="foam_cup").hand.spec
    pairs = [(RETARGETING, ""), (CURRENT_GUARD, ""), (RETARGETING, "")]
    switching = SwitchingAssist([0, 90, 200], [build_assist(m, c, spec) for m, c in pairs], pairs)
    take = collect(tmp_path, assist=switching)
    ep = read_episode(take)
    assert [(s.start, s.mode) for s in ep.assist_segments()] == [
        (0, RETARGETING),
        (90, CURRENT_GUARD),
        (200, RETARGETING),
    ]
    res = TakeRerun(take).run(Method(AS_RECORDED))
    again = read_episode(res.path)
    assert [(s.start, s.mode) for s in again.assist_segments()] == [
        (s.start, s.mode) for s in ep.assist_segments()
    ]
    np.testing.assert_array_equal(again.q_ref, ep.q_ref)


def test_a_take_started_mid_scene_gets_a_lead_in_to_its_first_pose(take, tmp_path):
    ep = read_episode(take)
    start = 75  # the novice is over the cup, closing
    mid = write_episode(
        tmp_path / "mid.h5", replace(ep.meta, metrics={}, assist_table=()), arrays_of(ep, slice(start, None))
    )
    res = TakeRerun(mid).run(Method(RETARGETING))
    again = read_episode(res.path)
    assert res.lead_in_frames > 0 and res.lead_in_s == pytest.approx(res.lead_in_frames / 30.0)
    assert again.n_frames == res.lead_in_frames + ep.n_frames - start
    # where the lead-in ends, the wrist is where the take began, and from there the take's stream runs
    assert np.linalg.norm(again.wrist_pos[res.lead_in_frames] - ep.wrist_pos[start]) < 0.01
    np.testing.assert_array_equal(again.action[res.lead_in_frames :], ep.action[start:])
    assert set(again.mode_per_frame()[: res.lead_in_frames]) == {RETARGETING}


def test_a_real_hand_take_needs_a_scene_and_says_it_is_a_sim_rerun(take, tmp_path):
    ep = read_episode(take)
    arrays = {k: v for k, v in arrays_of(ep).items() if not k.startswith("sim/") and k not in WRIST_CHANNELS}
    meta = replace(ep.meta, task="", object="", metrics={}, assist_table=(), absent_channels=WRIST_CHANNELS)
    real = write_episode(tmp_path / "real.h5", meta, arrays)
    with pytest.raises(RerunError, match="names no sim task"):
        TakeRerun(real)
    rerun = TakeRerun(real, task="grasp", object="foam_cup")
    res = rerun.run(Method(RETARGETING), record=False)
    assert "sim re-run of a real-hand take" in res.note
    assert res.frames == ep.n_frames + res.lead_in_frames and res.peak_tip_force_n is None


def test_the_cli_compares_and_refuses_bad_input(take, tmp_path, capsys):
    out = tmp_path / "re"
    assert cli(["rerun", str(take), "--mode", RETARGETING, "--out", str(out), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert [r["label"] for r in doc["results"]] == ["recorded (Retargeting)", RETARGETING]
    assert Path(doc["results"][1]["path"]).parent == out
    assert doc["table_by_outcome"].splitlines()[0] == "|  | recorded | re-run: Retargeting |"
    assert cli(["rerun", str(take), "--mode", "Retargetting"]) == 2
    assert "--mode 'Retargetting': expected one of" in capsys.readouterr().err
    assert cli(["rerun", str(take), "--checkpoint", str(tmp_path / "nope.pt")]) == 2
    assert "--checkpoint" in capsys.readouterr().err


def test_playback_draws_the_recorded_scene_and_follows_the_playhead(take):
    scene = make_scene("grasp", seed=SEED, object="foam_cup")
    ep = read_episode(take)
    model, spec = scene.hand.sim.model, scene.hand.spec
    qpos_idx = np.array([model.jnt_qposadr[model.joint(n).id] for n in spec.joint_names])
    sink = FeelSink(spec, spec.control_hz, sim=True)
    play = Playback(ep, model, qpos_idx, None, sink, full=True)
    assert play.full and play.duration == pytest.approx(10.0)
    play.seek(4.0)
    snap = play.snapshot()
    np.testing.assert_array_equal(snap.qpos, ep.sim[SIM_MJ_QPOS][120])
    np.testing.assert_array_equal(snap.mocap_pos, ep.sim[SIM_MJ_MOCAP][120, :, :3])
    np.testing.assert_array_equal(snap.q_cmd, ep.action[120])
    rows = play.plot_rows()
    assert rows[-1, 0] == pytest.approx(4.0) and len(rows) == 121  # the last 5 s reach back to 0
    np.testing.assert_allclose(sink.column(rows, "q", 0)[-1], ep.qpos[120][list(spec.fingers[0][1])].mean())
    play.play()
    play.advance(100.0)
    play.advance(100.5)
    assert play.t == pytest.approx(4.5) and play.playing
    play.advance(200.0)  # past the end: it stops on the last frame
    assert not play.playing and play.index == ep.n_frames - 1
    # another scene's take: the hand only, the wrist where it was measured
    hand_only = Playback(
        ep, model, qpos_idx, int(model.jnt_qposadr[model.joint(WRIST_JOINT).id]), sink, full=False
    )
    hand_only.seek(4.0)
    q = hand_only.snapshot().qpos
    np.testing.assert_array_equal(q[qpos_idx], ep.qpos[120])
    adr = int(model.jnt_qposadr[model.joint(WRIST_JOINT).id])
    np.testing.assert_array_equal(q[adr : adr + 3], ep.wrist_pos[120])


def test_the_list_shows_takes_and_names_an_unreadable_file(take, tmp_path):
    folder = take.parent
    (folder / "broken.h5").write_bytes(b"not hdf5")
    rows = list_takes(folder)
    by_name = {r.path.name: r for r in rows}
    assert by_name["broken.h5"].meta is None and by_name["broken.h5"].error
    assert by_name[take.name].meta.task == "grasp"
    text = takes_markdown(rows)
    assert "INVALID" in text and "grasp/foam_cup" in text and "failure, deformed" in text
    (folder / "broken.h5").unlink()


def test_replay_opens_the_studio_on_the_take_s_own_scene(take, capsys):
    from app.replay_cmd import Config as ReplayConfig
    from app.replay_cmd import studio_config

    cfg = studio_config(ReplayConfig(path=take, http_port=0, open_browser=False))
    assert (cfg.hand, cfg.task, cfg.object, cfg.seed) == ("leap", "grasp", "foam_cup", SEED)
    assert cfg.out == take.parent.resolve() and cfg.replay == take.resolve()
    rerun = take.parent / RERUN_DIR / "copy.h5"  # a re-run opens in its take's folder
    rerun.parent.mkdir(exist_ok=True)
    shutil.copy(take, rerun)
    assert studio_config(ReplayConfig(path=rerun, http_port=0)).out == take.parent.resolve()
    assert cli(["replay", str(take.parent / "nope.h5")]) == 2
    assert "PATH" in capsys.readouterr().err
    rerun.unlink()
