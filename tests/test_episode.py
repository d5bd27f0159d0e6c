"""crp.episode: the HDF5 schema round trip and the validation errors."""

from __future__ import annotations

import json
import re
from pathlib import Path

import h5py
import numpy as np
import pytest

from crp.episode import (
    ATTRIBUTES,
    CHANNELS,
    CRP_CURRENT,
    RETARGETING,
    SCHEMA_VERSION,
    WRIST_CHANNELS,
    EpisodeError,
    EpisodeMeta,
    Frame,
    HandMismatchError,
    Measurement,
    MissingKeyError,
    SchemaVersionError,
    columns,
    make_frame,
    read_episode,
    read_meta,
    write_episode,
)
from hands.base import HandState
from hands.spec import get_hand


def _arrays(n: int, T: int, seed: int = 0, goal: bool = True) -> dict:
    rng = np.random.default_rng(seed)
    a = {
        "time": np.arange(T) / 30.0,
        "observations/qpos": rng.normal(size=(T, n)),
        "observations/qvel": rng.normal(size=(T, n)),
        "observations/current": rng.normal(size=(T, n)) * 100,
        "observations/wrist_pos": rng.normal(size=(T, 3)),
        "observations/wrist_quat": rng.normal(size=(T, 4)),
        "action": rng.normal(size=(T, n)),
        "q_ref": rng.normal(size=(T, n)),
        "wrist_target": rng.normal(size=(T, 7)),
        "sim/fingertip_forces": rng.uniform(size=(T, 4)),
        "sim/object_pose": rng.normal(size=(T, 2, 7)),
    }
    if goal:  # the optional datasets with it
        a["observations/goal"] = rng.normal(size=(T, 9))
        a["intent"] = rng.normal(size=(T, n))
        a["assist"] = [("Retargeting", "")] * (T // 2) + [("CRP w/ current", "ck.pt")] * (T - T // 2)
    return a


def _meta(**kw) -> EpisodeMeta:
    defaults = dict(
        task="grasp",
        object="foam_cup",
        operator="demonstrator",
        seed=42,
        assist_mode=CRP_CURRENT,
        checkpoint="ckpt/leap.pt",
        metrics={"success": True, "deformed": 0.25, "flags": [1, 0]},
    )
    defaults.update(kw)
    return EpisodeMeta.for_hand(get_hand("leap"), **defaults)


def test_round_trip_every_field_and_attribute(tmp_path):
    arrays = _arrays(16, 37)
    meta = _meta()
    path = write_episode(tmp_path / "ep.h5", meta, arrays)
    ep = read_episode(path)
    fields = {
        "time": ep.time,
        "observations/qpos": ep.qpos,
        "observations/qvel": ep.qvel,
        "observations/current": ep.current,
        "observations/wrist_pos": ep.wrist_pos,
        "observations/wrist_quat": ep.wrist_quat,
        "action": ep.action,
        "q_ref": ep.q_ref,
        "wrist_target": ep.wrist_target,
        "observations/goal": ep.goal,
        "sim/fingertip_forces": ep.sim["fingertip_forces"],
        "sim/object_pose": ep.sim["object_pose"],
    }
    for key, got in fields.items():
        np.testing.assert_array_equal(got, arrays[key], err_msg=key)
    m = ep.meta
    assert m.hand == "leap" and m.joint_names == get_hand("leap").joint_names
    assert (m.task, m.object, m.operator, m.seed) == ("grasp", "foam_cup", "demonstrator", 42)
    assert (m.assist_mode, m.checkpoint, m.current_unit, m.control_hz) == (
        CRP_CURRENT,
        "ckpt/leap.pt",
        "mA",
        30.0,
    )
    assert m.metrics == {"success": True, "deformed": 0.25, "flags": [1, 0]} and m.success is True
    assert m.schema_version == SCHEMA_VERSION and m.software_version and m.created.endswith("+00:00")
    assert not m.recovered
    assert ep.n_frames == 37 and ep.duration == pytest.approx(37 / 30)
    assert read_meta(path) == m


def test_goal_is_optional(tmp_path):
    path = write_episode(tmp_path / "ep.h5", _meta(), _arrays(16, 5, goal=False))
    assert read_episode(path).goal is None


def _corrupt(tmp_path, edit):
    path = write_episode(tmp_path / "ep.h5", _meta(), _arrays(16, 8))
    with h5py.File(path, "a") as f:
        edit(f)
    return path


def test_missing_dataset_names_file_and_key(tmp_path):
    path = _corrupt(tmp_path, lambda f: f.__delitem__("observations/current"))
    with pytest.raises(MissingKeyError, match=r"ep\.h5.*'observations/current'"):
        read_episode(path)


def test_missing_attribute_names_file_and_key(tmp_path):
    path = _corrupt(tmp_path, lambda f: f.attrs.__delitem__("control_hz"))
    with pytest.raises(MissingKeyError, match=r"ep\.h5.*'control_hz'"):
        read_episode(path)


def test_newer_schema_is_refused(tmp_path):
    path = _corrupt(tmp_path, lambda f: f.attrs.__setitem__("schema_version", SCHEMA_VERSION + 1))
    with pytest.raises(SchemaVersionError, match=rf"ep\.h5.*'schema_version' is {SCHEMA_VERSION + 1}"):
        read_episode(path)


def test_other_hand_and_wrong_joint_order(tmp_path):
    path = write_episode(tmp_path / "ep.h5", _meta(), _arrays(16, 4))
    with pytest.raises(HandMismatchError, match=r"ep\.h5.*'hand' is 'leap', expected 'dex3_left'"):
        read_episode(path, hand="dex3")
    assert read_episode(path, hand="leap").meta.hand == "leap"
    names = list(get_hand("leap").joint_names)
    names[0], names[1] = names[1], names[0]
    bad = tmp_path / "swap.h5"
    write_episode(bad, _meta(), _arrays(16, 4))
    with h5py.File(bad, "a") as f:
        f.attrs["joint_names"] = json.dumps(names)
    with pytest.raises(HandMismatchError, match=r"swap\.h5.*'joint_names'"):
        read_episode(bad)


def test_unknown_hand(tmp_path):
    path = _corrupt(tmp_path, lambda f: f.attrs.__setitem__("hand", "shadow"))
    with pytest.raises(HandMismatchError, match=r"ep\.h5.*'hand'.*shadow"):
        read_episode(path)


def test_bad_shapes_lengths_and_values(tmp_path):
    def short(f):
        del f["q_ref"]
        f["q_ref"] = np.zeros((7, 16))

    with pytest.raises(EpisodeError, match=r"'q_ref' has 7 frames, 'time' has 8"):
        read_episode(_corrupt(tmp_path, short))

    def narrow(f):
        del f["action"]
        f["action"] = np.zeros((8, 15))

    with pytest.raises(EpisodeError, match=r"'action' has shape \(8, 15\)"):
        read_episode(_corrupt(tmp_path, narrow))

    def nan(f):
        f["observations/qpos"][3, 2] = np.nan

    with pytest.raises(EpisodeError, match=r"'observations/qpos' holds non-finite"):
        read_episode(_corrupt(tmp_path, nan))


def test_not_hdf5_and_missing_file(tmp_path):
    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"not an hdf5 file at all")
    with pytest.raises(EpisodeError, match=r"junk\.h5: not a readable HDF5"):
        read_episode(junk)
    with pytest.raises(EpisodeError, match="no such file"):
        read_episode(tmp_path / "absent.h5")


def test_writer_rejects_wrong_width(tmp_path):
    arrays = _arrays(16, 4)
    arrays["observations/qpos"] = np.zeros((4, 7))
    with pytest.raises(EpisodeError, match=r"observations/qpos rows have shape \(7,\), expected \(16,\)"):
        write_episode(tmp_path / "bad.h5", _meta(), arrays)


def test_recordings_readme_documents_the_written_layout(tmp_path):
    """recordings/README.md lists exactly the datasets (shape, unit, presence) and attributes (type)
    of the schema tables, and those are what the writer produces."""
    readme = (Path(__file__).resolve().parents[1] / "recordings" / "README.md").read_text()
    rows = re.findall(r"^\| `/([\w/]+)` \| (\([^)]*\)) \| ([^|]*?) \| (\w+) \|", readme, flags=re.M)
    documented = {
        key: (shape, unit, presence) for key, shape, unit, presence in rows if not key.startswith("sim")
    }
    # "(T,)" for time, "(T, n)", "(T, 3)", ... for the rest; the unit as written in the table
    expected = {
        c.key: (
            f"(T,{''.join(f' {d}' for d in c.shape)})",
            c.unit.replace("current_unit", "`current_unit`"),
            c.presence,
        )
        for c in CHANNELS
    }
    assert documented == expected
    attrs = dict(re.findall(r"^\| `(\w+)` \| (int|str|float|bool) \|", readme, flags=re.M))
    assert attrs == ATTRIBUTES
    path = write_episode(tmp_path / "ep.h5", _meta(), _arrays(16, 3))
    with h5py.File(path, "r") as f:
        assert set(f.attrs) == set(ATTRIBUTES)
        written = set()
        f.visititems(lambda name, obj: written.add(name) if isinstance(obj, h5py.Dataset) else None)
    assert {k for k in written if not k.startswith("sim/")} == set(expected)
    assert f"SCHEMA_VERSION = {SCHEMA_VERSION}" in readme
    assert "`sim/fingertip_force`" in readme and "`retarget`" in readme  # the old spellings are documented


def _no_wrist(arrays: dict) -> dict:
    return {k: v for k, v in arrays.items() if k not in WRIST_CHANNELS}


def test_absent_channels_are_not_written_and_read_back_as_none(tmp_path):
    path = write_episode(
        tmp_path / "real.h5", _meta(absent_channels=WRIST_CHANNELS), _no_wrist(_arrays(16, 6))
    )
    with h5py.File(path, "r") as f:
        assert json.loads(f.attrs["absent_channels"]) == list(WRIST_CHANNELS)
        assert not any(k in f for k in WRIST_CHANNELS)
    ep = read_episode(path)
    assert ep.meta.absent_channels == WRIST_CHANNELS
    assert ep.wrist_pos is None and ep.wrist_quat is None and ep.wrist_target is None
    assert ep.qpos.shape == (6, 16)


def test_writer_refuses_an_unlisted_missing_channel_and_a_listed_present_one(tmp_path):
    with pytest.raises(EpisodeError, match=r"lacks datasets \['observations/wrist_pos'.*absent_channels"):
        write_episode(tmp_path / "a.h5", _meta(), _no_wrist(_arrays(16, 3)))
    with pytest.raises(EpisodeError, match=r"\['wrist_target'\] were given but absent_channels lists them"):
        write_episode(tmp_path / "b.h5", _meta(absent_channels=("wrist_target",)), _arrays(16, 3))
    with pytest.raises(EpisodeError, match="'absent_channels'.*must name distinct channels"):
        _meta(absent_channels=("observations/qpos",))  # only the wrist channels may be absent


def test_reader_refuses_a_dataset_that_absent_channels_lists(tmp_path):
    path = write_episode(tmp_path / "ep.h5", _meta(absent_channels=WRIST_CHANNELS), _no_wrist(_arrays(16, 4)))
    with h5py.File(path, "a") as f:
        f["wrist_target"] = np.zeros((4, 7))
    with pytest.raises(
        EpisodeError, match=r"ep\.h5: dataset 'wrist_target' is present but .*absent_channels"
    ):
        read_episode(path)


def _as_schema_1(path: Path, *, sim_name: str = "fingertip_force", mode: str = "retarget") -> None:
    """Rewrite a fresh file the way schema 1 stored it: no absent_channels, old names."""
    with h5py.File(path, "a") as f:
        f.attrs["schema_version"] = 1
        del f.attrs["absent_channels"]
        f.attrs["assist_mode"] = mode
        f.move("sim/fingertip_forces", f"sim/{sim_name}")


def test_schema_1_files_still_load_with_the_new_names(tmp_path):
    arrays = _arrays(16, 5)
    path = write_episode(tmp_path / "old.h5", _meta(assist_mode=RETARGETING), arrays)
    _as_schema_1(path)
    ep = read_episode(path)
    assert ep.meta.schema_version == 1 and ep.meta.absent_channels == ()
    assert ep.meta.assist_mode == RETARGETING  # "retarget" in the file
    np.testing.assert_array_equal(ep.sim["fingertip_forces"], arrays["sim/fingertip_forces"])
    assert "fingertip_force" not in ep.sim
    np.testing.assert_array_equal(ep.wrist_pos, arrays["observations/wrist_pos"])


def test_a_schema_1_file_without_its_wrist_is_a_missing_key(tmp_path):
    path = write_episode(
        tmp_path / "old.h5", _meta(absent_channels=WRIST_CHANNELS), _no_wrist(_arrays(16, 4))
    )
    _as_schema_1(path)  # schema 1 had no absent channels: everything but the goal was required
    with pytest.raises(MissingKeyError, match=r"old\.h5: missing dataset 'observations/wrist_pos'"):
        read_episode(path)


def test_writer_refuses_old_spellings(tmp_path):
    arrays = _arrays(16, 3)
    arrays["sim/fingertip_force"] = arrays.pop("sim/fingertip_forces")
    with pytest.raises(EpisodeError, match="'sim/fingertip_force' is the old name of 'sim/fingertip_forces'"):
        write_episode(tmp_path / "a.h5", _meta(), arrays)
    with pytest.raises(EpisodeError, match="assist_mode 'retarget' is not one of"):
        write_episode(tmp_path / "b.h5", _meta(assist_mode="retarget"), _arrays(16, 3))


def _state(i: float, n: int = 16) -> HandState:
    v = np.full(n, float(i))
    return HandState(i / 30, v, v + 1, v * 10)


def test_make_frame_names_the_sim_entries_and_columns_stack_them():
    obs = {"cup_pos": [0.1, 0.2, 0.3], "label": "cup", "big": np.zeros(65), "none": np.zeros(0), "time": 1.5}
    frames = [
        make_frame(
            Measurement(
                _state(i),
                wrist_pose=(np.full(3, i), np.array([1.0, 0, 0, 0])),
                fingertip_forces=np.full(4, i),
                goal=np.full(9, i),
                observation=obs,
            ),
            q_cmd=np.full(16, i + 2),
            q_sent=np.full(16, i + 3),
            wrist_target=(np.zeros(3), np.array([0, 1.0, 0, 0])),
            intent=np.full(16, i + 1),
            assist=("Retargeting", ""),
        )  # fmt: skip
        for i in range(3)
    ]
    cols = columns(frames)
    assert set(cols) == {c.key for c in CHANNELS} | {
        "sim/fingertip_forces", "sim/obs_cup_pos", "sim/obs_time",
    }  # fmt: skip
    np.testing.assert_array_equal(cols["action"][:, 0], [2, 3, 4])
    np.testing.assert_array_equal(cols["q_ref"][:, 0], [3, 4, 5])
    np.testing.assert_array_equal(cols["intent"][:, 0], [1, 2, 3])
    np.testing.assert_array_equal(cols["time"], np.arange(3) / 30)
    np.testing.assert_array_equal(cols["wrist_target"][1], [0, 0, 0, 0, 1, 0, 0])
    assert cols["sim/obs_cup_pos"].shape == (3, 3) and cols["sim/obs_time"].shape == (3,)


def test_a_frame_without_wrist_leaves_the_wrist_channels_out():
    frames = [make_frame(Measurement(_state(i)), q_cmd=np.zeros(16), q_sent=np.zeros(16), wrist_target=None)
              for i in range(2)]  # fmt: skip
    assert set(columns(frames)) == {c.key for c in CHANNELS} - set(WRIST_CHANNELS) - {
        "observations/goal",
        "intent",
        "assist",
    }


def test_columns_refuse_a_channel_that_comes_and_goes():
    with_goal = make_frame(Measurement(_state(0), goal=np.zeros(9)), q_cmd=np.zeros(16), q_sent=np.zeros(16),
                           wrist_target=None)  # fmt: skip
    without = make_frame(Measurement(_state(1)), q_cmd=np.zeros(16), q_sent=np.zeros(16), wrist_target=None)
    with pytest.raises(EpisodeError, match="'observations/goal' in some ticks and not in others"):
        columns([with_goal, without])
    with pytest.raises(EpisodeError, match="q_ref is None"):
        Frame(0.0, *[np.zeros(16)] * 4, None, None, None, None, None)


def test_the_assist_mode_round_trips_per_frame_and_older_files_read_as_one_run(tmp_path):
    arrays = _arrays(16, 6)
    path = write_episode(tmp_path / "ep.h5", _meta(tags=("slip",), note="n"), arrays)
    ep = read_episode(path)
    assert ep.mode_per_frame() == [RETARGETING] * 3 + [CRP_CURRENT] * 3
    assert ep.meta.assist_table == ((RETARGETING, ""), (CRP_CURRENT, "ck.pt"))
    assert (ep.meta.tags, ep.meta.note) == (("slip",), "n")
    # a file from before /assist, assist_table, tags and note: one run of its assist_mode attribute
    with h5py.File(path, "a") as f:
        del f["assist"]
        for key in ("assist_table", "tags", "note"):
            del f.attrs[key]
    old = read_episode(path)
    assert old.assist is None and old.meta.tags == () and old.meta.note == ""
    assert [(g.start, g.stop, g.mode) for g in old.assist_segments()] == [(0, 6, old.meta.assist_mode)]


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda f: f["assist"].__setitem__(2, 5.0), r"'assist' frame 2 holds 5\.0, expected a row .*0\.\.1"),
        (lambda f: f["assist"].__setitem__(0, 0.5), r"'assist' frame 0 holds 0\.5"),
        (lambda f: f.__delitem__("assist"), r"'assist_table' has 2 rows but dataset 'assist' is missing"),
        (lambda f: f.attrs.__setitem__("assist_table", '[["Telepathy", ""]]'), r"'Telepathy' is not one of"),
        (lambda f: f.attrs.__setitem__("tags", '["a", "a"]'), r"'tags'.*distinct names"),
        (lambda f: f.attrs.__setitem__("tags", '["a,b"]'), r"tag 'a,b' must be .* without commas"),
    ],
)
def test_a_bad_assist_or_tag_is_refused_naming_file_and_key(tmp_path, edit, message):
    path = write_episode(tmp_path / "bad.h5", _meta(), _arrays(16, 6))
    with h5py.File(path, "a") as f:
        edit(f)
    with pytest.raises(EpisodeError, match=rf"bad\.h5.*{message}"):
        read_episode(path)


def test_a_frame_with_an_unknown_mode_is_refused():
    with pytest.raises(EpisodeError, match=r"assist mode 'Telepathy' is not one of"):
        make_frame(Measurement(_state(0)), q_cmd=np.zeros(16), q_sent=np.zeros(16), wrist_target=None,
                   assist=("Telepathy", ""))  # fmt: skip
