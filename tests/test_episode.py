"""crp.episode: the HDF5 schema round trip and the validation errors."""

from __future__ import annotations

import json
import re
from pathlib import Path

import h5py
import numpy as np
import pytest

from crp.episode import (
    OPTIONAL,
    REQUIRED,
    SCHEMA_VERSION,
    EpisodeError,
    EpisodeMeta,
    HandMismatchError,
    MissingKeyError,
    SchemaVersionError,
    read_episode,
    read_meta,
    write_episode,
)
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
    if goal:
        a["observations/goal"] = rng.normal(size=(T, 9))
    return a


def _meta(**kw) -> EpisodeMeta:
    defaults = dict(
        task="grasp",
        object="foam_cup",
        operator="demonstrator",
        seed=42,
        assist_mode="crp_current",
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
        "crp_current",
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
    with pytest.raises(SchemaVersionError, match=r"ep\.h5.*'schema_version' is 2"):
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
    """recordings/README.md lists exactly the datasets (with shapes) and attributes the writer produces."""
    readme = (Path(__file__).resolve().parents[1] / "recordings" / "README.md").read_text()
    rows = dict(re.findall(r"^\| `/([\w/]+)` \| (\([^)]*\))", readme, flags=re.M))
    # "(T,)" for time, "(T, n)", "(T, 3)", ... for the rest
    expected = {k: f"(T,{''.join(f' {d}' for d in v)})" for k, v in {**REQUIRED, **OPTIONAL}.items()}
    assert {k: v for k, v in rows.items() if not k.startswith("sim")} == expected
    attrs = set(re.findall(r"^\| `(\w+)` \| (?:int|str|float|bool) \|", readme, flags=re.M))
    path = write_episode(tmp_path / "ep.h5", _meta(), _arrays(16, 3))
    with h5py.File(path, "r") as f:
        assert attrs == set(f.attrs)
        written = set()
        f.visititems(lambda name, obj: written.add(name) if isinstance(obj, h5py.Dataset) else None)
    assert {k for k in written if not k.startswith("sim/")} == set(expected)
    assert f"SCHEMA_VERSION = {SCHEMA_VERSION}" in readme
