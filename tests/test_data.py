"""crp.data: the paper's preprocessing against hand-computed expectations on small arrays."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from crp.data import (
    LAYOUTS,
    AbsentChannelError,
    DatasetError,
    MinMax,
    action_chunks,
    action_frame,
    build_dataset,
    episode_arrays,
    history_windows,
    intent_velocity,
    motion_mask,
    observation_frame,
    quat_to_rot6d,
    rot6d_to_quat,
    smooth_current,
    split_episodes,
)
from crp.episode import (
    SCHEMA_VERSION,
    WRIST_CHANNELS,
    EpisodeMeta,
    HandMismatchError,
    MissingKeyError,
    SchemaVersionError,
    read_episode,
    write_episode,
)
from crp.episode_scan import InvalidEpisodesError
from hands.spec import get_hand

IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])


def _arrays(
    T: int, n: int, *, q_cmd=None, current=None, offset: float = 0.0, goal: bool = True, seed: int = 0
) -> dict:
    """Episode arrays; every signal is `offset` plus a small seeded ramp so ranges are known."""
    rng = np.random.default_rng(seed)
    ramp = offset + np.linspace(0.0, 1.0, T)[:, None] * np.ones((1, n))
    a = {
        "time": np.arange(T) / 30.0,
        "observations/qpos": ramp + 0.01 * rng.normal(size=(T, n)),
        "observations/qvel": np.zeros((T, n)),
        "observations/current": 100.0 * ramp if current is None else np.asarray(current, dtype=np.float64),
        "observations/wrist_pos": np.tile([0.1, 0.2, 0.3], (T, 1)) + offset,
        "observations/wrist_quat": np.tile(IDENTITY, (T, 1)),
        "action": ramp if q_cmd is None else np.asarray(q_cmd, dtype=np.float64),
        "q_ref": ramp,
        "wrist_target": np.tile([0.1, 0.2, 0.3, *IDENTITY], (T, 1)),
    }
    if goal:
        a["observations/goal"] = np.tile([0.5, 0.0, 0.1, 1, 0, 0, 0, 1, 0], (T, 1)).astype(np.float64)
    return a


def _write(path, hand: str = "leap", absent: tuple = (), **kw):
    """An episode file; `absent`: channels not measured (left out and listed in absent_channels)."""
    spec = get_hand(hand)
    T = kw.pop("T", 12)
    arrays = {k: v for k, v in _arrays(T, len(spec.joint_names), **kw).items() if k not in absent}
    return write_episode(path, EpisodeMeta.for_hand(spec, task="t", absent_channels=absent), arrays)


# --- per-frame and per-episode transforms -------------------------------------------------
def test_intent_velocity_is_the_per_tick_change_with_zero_first_frame():
    q_cmd = np.array([[0.0, 1.0], [1.0, 1.0], [3.0, 0.0], [3.0, 0.5]])
    np.testing.assert_array_equal(intent_velocity(q_cmd), [[0, 0], [1, 0], [2, -1], [0, 0.5]])
    np.testing.assert_array_equal(intent_velocity(q_cmd[:1]), [[0, 0]])


def test_smoothing_is_median_then_uniform_with_nearest_padding():
    # joint 0 by hand: median(5) of [0 0 10 0 0 4 4 4] (edges repeat) = [0 0 0 0 4 4 4 4] (spike gone);
    # uniform(5) of that with edges repeated = [0 0 .8 1.6 2.4 3.2 4 4].
    # Uniform first would smear the spike (t=0 would get 2.0) instead.
    x = np.array([0, 0, 10, 0, 0, 4, 4, 4], dtype=np.float64)
    current = np.stack([x, np.full(8, -3.0)], axis=1)  # joint 1 constant: stays constant, no mixing
    out = smooth_current(current)
    np.testing.assert_allclose(out[:, 0], [0, 0, 0.8, 1.6, 2.4, 3.2, 4, 4], atol=1e-12)
    np.testing.assert_allclose(out[:, 1], -3.0)
    # nearest (not zero or reflect) padding: a step keeps its plateau values at both ends
    step = np.repeat([[1.0], [7.0]], 5, axis=0)
    np.testing.assert_allclose(smooth_current(step)[[0, -1], 0], [1.0, 7.0])


def test_history_windows_repeat_the_first_frame_before_the_start():
    frames = np.arange(4, dtype=np.float64)[:, None] * np.array([[1.0, 10.0]])
    w = history_windows(frames, H=3)
    assert w.shape == (4, 3, 2)
    np.testing.assert_array_equal(w[:, :, 0], [[0, 0, 0], [0, 0, 1], [0, 1, 2], [1, 2, 3]])
    np.testing.assert_array_equal(w[:, :, 1], 10 * w[:, :, 0])
    # H longer than the episode: every window is padded
    np.testing.assert_array_equal(history_windows(frames[:2], H=4)[:, :, 0], [[0, 0, 0, 0], [0, 0, 0, 1]])


def test_action_chunks_hold_the_last_action_past_the_episode_end():
    actions = np.arange(5, dtype=np.float64)[:, None]
    c = action_chunks(actions, K=3)
    assert c.shape == (5, 3, 1)  # one chunk per frame, the final ones included
    np.testing.assert_array_equal(c[:, :, 0], [[0, 1, 2], [1, 2, 3], [2, 3, 4], [3, 4, 4], [4, 4, 4]])


def test_observation_frame_feature_order_per_layout():
    n = 2
    q, cur, v = np.array([1.0, 2.0]), np.array([30.0, 40.0]), np.array([-5.0, -6.0])
    wp, goal = np.array([0.1, 0.2, 0.3]), np.arange(9.0) + 100
    qi = np.array([7.0, 8.0])
    kw = dict(q=q, current=cur, v_intent=v, q_intent=qi, wrist_pos=wp, wrist_quat=IDENTITY, goal=goal)
    rot = [1, 0, 0, 0, 1, 0]  # identity: first two rotation-matrix columns
    np.testing.assert_array_equal(observation_frame("teleop", **kw), [-5, -6, 1, 2, 30, 40])
    np.testing.assert_array_equal(observation_frame("teleop_no_current", **kw), [-5, -6, 1, 2])
    cmd = [-5, -6, 7, 8, 1, 2, *wp, *rot]  # v_intent, q_intent, q, wrist
    np.testing.assert_allclose(observation_frame("teleop_wrist_cmd", **kw), [*cmd, 30, 40])
    np.testing.assert_allclose(observation_frame("teleop_wrist_cmd_no_current", **kw), cmd)
    np.testing.assert_allclose(observation_frame("policy", **kw), [1, 2, *wp, *rot, 30, 40, *goal])
    np.testing.assert_allclose(observation_frame("policy_no_current", **kw), [1, 2, *wp, *rot, *goal])
    for name in LAYOUTS:
        assert observation_frame(name, **kw).shape == (LAYOUTS[name].obs_dim(n),)
    with pytest.raises(DatasetError, match="teleop needs 'v_intent'"):
        observation_frame("teleop", q=q, current=cur)
    with pytest.raises(DatasetError, match="teleop_wrist_cmd needs 'q_intent'"):
        observation_frame("teleop_wrist_cmd", **{**kw, "q_intent": None})
    with pytest.raises(DatasetError, match="unknown observation layout 'tele'"):
        observation_frame("tele", q=q)
    wt = np.array([0.4, 0.5, 0.6, *IDENTITY])
    np.testing.assert_allclose(action_frame("policy", q_cmd=q, wrist_target=wt), [1, 2, 0.4, 0.5, 0.6, *rot])
    np.testing.assert_array_equal(action_frame("teleop", q_cmd=q, wrist_target=wt), q)


def test_rot6d_round_trip():
    rng = np.random.default_rng(3)
    quat = rng.normal(size=(5, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    back = rot6d_to_quat(quat_to_rot6d(quat))
    np.testing.assert_allclose(np.abs(np.sum(back * quat, axis=1)), 1.0, atol=1e-9)  # same rotation (±q)


def test_motion_mask_thresholds_the_largest_displacement_from_the_chunk_start():
    # chunk displacements by hand: [3-4-5 triangle -> 5], [0.5], [0]
    chunks = np.array(
        [
            [[0.0, 0.0], [3.0, 0.0], [3.0, 4.0]],
            [[1.0, 1.0], [1.5, 1.0], [1.0, 1.0]],
            [[2.0, 2.0], [2.0, 2.0], [2.0, 2.0]],
        ]
    )
    np.testing.assert_array_equal(motion_mask(chunks, 0.4), [True, True, False])
    np.testing.assert_array_equal(motion_mask(chunks, 0.5), [True, False, False])  # strictly greater
    np.testing.assert_array_equal(motion_mask(chunks, 4.99), [True, False, False])


# --- normalization ------------------------------------------------------------------------
def test_minmax_maps_to_unit_interval_and_unit_range_below_1e6():
    x = np.array([[0.0, 5.0, 1.0, 1.0], [2.0, 5.0, 1.0 + 5e-7, 1.0 + 2e-6], [4.0, 5.0, 1.0, 1.0]])
    mm = MinMax.fit(x)
    np.testing.assert_array_equal(mm.lo, [0, 5, 1, 1])
    np.testing.assert_array_equal(mm.hi, [4, 5, 1 + 5e-7, 1 + 2e-6])
    np.testing.assert_allclose(mm.scale, [4, 1, 1, 2e-6])  # constant and 5e-7 ranges -> unit range
    y = mm.normalize(x)
    np.testing.assert_allclose(y[:, 0], [-1, 0, 1])
    np.testing.assert_allclose(y[:, 1], [-1, -1, -1])  # constant: 2 * 0 / 1 - 1, finite
    np.testing.assert_allclose(y[:, 2], [-1, -1 + 1e-6, -1], atol=1e-12)  # tiny range stays tiny
    np.testing.assert_allclose(y[:, 3], [-1, 1, -1])  # 2e-6 is above the threshold: a real range
    np.testing.assert_allclose(mm.denormalize(y), x, rtol=0, atol=1e-12)
    again = MinMax.from_dict(mm.to_dict())
    np.testing.assert_array_equal(again.lo, mm.lo)
    np.testing.assert_array_equal(again.hi, mm.hi)
    with pytest.raises(DatasetError, match="zero samples"):
        MinMax.fit(np.zeros((0, 3)))


def test_statistics_come_from_the_training_split_only(tmp_path):
    # each episode occupies its own value band, so eval episodes would widen the statistics;
    # current: two 6-frame plateaus 100 * offset and 100 * (offset + 1), which smoothing keeps
    for k in range(5):
        cur = 1000.0 * k + 100.0 * (np.arange(12) >= 6)[:, None] * np.ones((1, 16))
        _write(tmp_path / f"ep{k}.h5", T=12, offset=10.0 * k, seed=k, current=cur)
    ds = build_dataset(tmp_path, "teleop", H=3, K=2, eval_fraction=0.2, seed=1)
    assert len(ds.eval_episodes) == 1 and len(ds.train_episodes) == 4
    train_off = [10.0 * int(p[-4]) for p in ds.train_episodes]  # ".../epK.h5"
    eval_off = 10.0 * int(ds.eval_episodes[0][-4])
    n = 16
    q_lo, q_hi = ds.normalization.obs.lo[n : 2 * n], ds.normalization.obs.hi[n : 2 * n]
    assert np.all(q_lo > min(train_off) - 0.1) and np.all(q_hi < max(train_off) + 1.1)
    np.testing.assert_allclose(ds.normalization.current.lo, 100 * min(train_off), rtol=1e-6)
    np.testing.assert_allclose(ds.normalization.current.hi, 100 * (max(train_off) + 1), rtol=1e-6)
    # train samples lie in [-1, 1]
    for arr in (ds.train.obs, ds.train.action, ds.train.current):
        assert arr.min() >= -1 - 1e-6 and arr.max() <= 1 + 1e-6
    # eval current, normalized with the train-only range [100 lo, 100 (hi + 1)], by hand
    lo, hi = 100 * min(train_off), 100 * (max(train_off) + 1)
    # (the smoothed step by hand: uniform(5) turns it into a ramp over frames 4..7)
    raw_eval = 100 * eval_off + 100.0 * np.array([0, 0, 0, 0, 0.2, 0.4, 0.6, 0.8, 1, 1, 1, 1])
    np.testing.assert_allclose(ds.eval.current[:, 0], 2 * (raw_eval - lo) / (hi - lo) - 1, atol=1e-5)


def test_samples_against_hand_computed_windows_and_chunks(tmp_path):
    T = 6
    q_cmd = np.zeros((T, 16))
    q_cmd[:, 0] = [0.0, 1.0, 3.0, 6.0, 6.0, 8.0]
    _write(tmp_path / "one.h5", T=T, q_cmd=q_cmd)
    ds = build_dataset(tmp_path, "teleop", H=3, K=2, eval_fraction=0.0)
    assert len(ds.train) == T and len(ds.eval) == 0  # one sample per frame
    obs = ds.normalization.obs.denormalize(ds.train.obs.astype(np.float64))
    act = ds.normalization.action.denormalize(ds.train.action.astype(np.float64))
    # v_intent of joint 0 = [0 1 2 3 0 2]; window t = v[t-2..t], v[0] repeated before the start
    expect_v = [[0, 0, 0], [0, 0, 1], [0, 1, 2], [1, 2, 3], [2, 3, 0], [3, 0, 2]]
    np.testing.assert_allclose(obs[:, :, 0], expect_v, atol=1e-5)
    # chunk t = q_cmd[t..t+1], the last command held at the end
    expect_a = [[0, 1], [1, 3], [3, 6], [6, 6], [6, 8], [8, 8]]
    np.testing.assert_allclose(act[:, :, 0], expect_a, atol=1e-5)
    # the current label is the smoothed current at the window's last frame
    cur = ds.normalization.current.denormalize(ds.train.current.astype(np.float64))
    raw = 100.0 * np.linspace(0, 1, T)[:, None] * np.ones((1, 16))
    np.testing.assert_allclose(cur, smooth_current(raw), rtol=1e-5, atol=1e-3)
    assert ds.train.obs.dtype == np.float32 and np.all(ds.train.episode == 0)


def test_relative_actions_are_offsets_from_q_at_the_chunk_start(tmp_path):
    """action_ref="relative": each chunk entry's joints minus the measured q of the chunk's first
    frame (the window's last), normalized with the statistics of those offsets; the absolute
    build of the same files gives back the same targets once q is added."""
    for i in range(3):
        _write(tmp_path / f"e{i}.h5", T=14, offset=0.2 * i, seed=i)
    kw = dict(H=3, K=4, eval_fraction=0.34, seed=2)
    rel = build_dataset(tmp_path, "teleop", action_ref="relative", **kw)
    ab = build_dataset(tmp_path, "teleop", **kw)
    assert rel.normalization.action_ref == "relative" and ab.normalization.action_ref == "absolute"
    splits = ((rel.train, ab.train, rel.train_episodes), (rel.eval, ab.eval, rel.eval_episodes))
    for split_r, split_a, names in splits:
        q = np.concatenate([read_episode(n).qpos for n in names])
        offsets = rel.normalization.action.denormalize(split_r.action.astype(np.float64))
        targets = ab.normalization.action.denormalize(split_a.action.astype(np.float64))
        np.testing.assert_allclose(offsets + q[:, None, :], targets, atol=1e-5)
        np.testing.assert_array_equal(split_r.obs, split_a.obs)  # only the action changes
    # the statistics are the training offsets' own range: every normalized entry in [-1, 1]
    assert rel.train.action.min() == pytest.approx(-1.0, abs=1e-6)
    assert rel.train.action.max() == pytest.approx(1.0, abs=1e-6)
    d = rel.normalization.to_dict()
    assert d["action_ref"] == "relative" and "action_ref" not in ab.normalization.to_dict()
    back = type(rel.normalization).from_dict(d)
    assert back.relative and not type(ab.normalization).from_dict(ab.normalization.to_dict()).relative
    with pytest.raises(DatasetError, match="unknown action reference 'delta'"):
        build_dataset(tmp_path, "teleop", action_ref="delta", **kw)


def test_command_actions_are_offsets_from_the_intent_stream_at_the_chunk_start(tmp_path):
    """action_ref="command": the chunk's joints minus the operator's command (the stream
    `intent_from` names) at the chunk's first frame; a layout without the command is refused."""
    n = get_hand("leap").n_joints
    for i in range(3):
        path = _write(tmp_path / f"e{i}.h5", T=14, offset=0.2 * i, seed=i)
        with h5py.File(path, "a") as f:  # the operator pushes on past the label
            f["intent"] = f["action"][()] + np.linspace(0, 0.4, 14)[:, None] * np.ones(n)
    kw = dict(H=3, K=4, eval_fraction=0.34, seed=2)
    ab = build_dataset(tmp_path, "teleop_wrist_cmd", intent_from="intent", **kw)
    for source in ("intent", "command"):
        cmd = build_dataset(tmp_path, "teleop_wrist_cmd", intent_from=source, action_ref="command", **kw)
        assert cmd.normalization.relative and cmd.normalization.to_dict()["action_ref"] == "command"
        for split_c, split_a, names in (
            (cmd.train, ab.train, cmd.train_episodes),
            (cmd.eval, ab.eval, cmd.eval_episodes),
        ):
            eps = [read_episode(p) for p in names]
            stream = np.concatenate([e.intent if source == "intent" else e.action for e in eps])
            offsets = cmd.normalization.action.denormalize(split_c.action.astype(np.float64))
            targets = ab.normalization.action.denormalize(split_a.action.astype(np.float64))
            np.testing.assert_allclose(offsets + stream[:, None, :], targets, atol=1e-5)
    for layout in ("policy", "teleop_wrist"):  # no command observed: the offsets' origin is unseen
        with pytest.raises(DatasetError, match=f"action_ref='command' needs .* {layout} does not"):
            build_dataset(tmp_path, layout, action_ref="command", **kw)


def test_cmd_layouts_see_the_command_from_the_chosen_stream_and_the_label_stays_the_action(tmp_path):
    """teleop_wrist_cmd: q_intent and v_intent come from one stream, /action (intent_from="command")
    or /intent ("intent"); the label is /action either way."""
    n, T = get_hand("leap").n_joints, 9
    rng = np.random.default_rng(2)
    action = np.cumsum(rng.normal(0, 0.02, (T, n)), axis=0)
    intent = action + np.linspace(0, 0.3, T)[:, None]  # the operator pushes on past the correction
    path = _write(tmp_path / "split.h5", T=T, q_cmd=action)
    with h5py.File(path, "a") as f:
        f["intent"] = intent
    ep = read_episode(path)
    for source, stream in (("command", action), ("intent", intent)):
        obs, act, _ = episode_arrays(ep, "teleop_wrist_cmd", intent_from=source)
        np.testing.assert_allclose(obs[:, :n], intent_velocity(stream))
        np.testing.assert_allclose(obs[:, n : 2 * n], stream)
        np.testing.assert_allclose(obs[:, 2 * n : 3 * n], ep.qpos)
        np.testing.assert_allclose(act, action)
    # the paper's layout from the same episode is the cmd layout without the command's columns
    plain, _, _ = episode_arrays(ep, "teleop_wrist", intent_from="intent")
    cmd, _, _ = episode_arrays(ep, "teleop_wrist_cmd", intent_from="intent")
    np.testing.assert_array_equal(np.delete(cmd, np.s_[n : 2 * n], axis=1), plain)


def test_streamed_build_equals_the_per_episode_windows_concatenated(tmp_path):
    """build_dataset reads one episode at a time and fills its arrays in place; the samples are
    exactly the per-episode windows and chunks of the training split, concatenated in order."""
    files = [_write(tmp_path / f"e{i}.h5", T=15 + 3 * i, offset=0.1 * i, seed=i) for i in range(5)]
    for eps in (None, 0.01):
        ds = build_dataset(tmp_path, "teleop_wrist", H=4, K=3, eval_fraction=0.4, seed=1, motion_eps=eps)
        for split, names in ((ds.train, ds.train_episodes), (ds.eval, ds.eval_episodes)):
            obs, act, cur, idx = [], [], [], []
            for name in names:
                o, a, c = episode_arrays(read_episode(name), "teleop_wrist")
                keep = motion_mask(action_chunks(a, 3), eps) if eps is not None else slice(None)
                norm = ds.normalization
                obs.append(history_windows(norm.obs.normalize(o).astype(np.float32), 4)[keep])
                act.append(action_chunks(norm.action.normalize(a).astype(np.float32), 3)[keep])
                cur.append(norm.current.normalize(c[keep]).astype(np.float32))
                idx.append(np.full(len(cur[-1]), ds.episodes.index(name)))
            np.testing.assert_array_equal(split.obs, np.concatenate(obs))
            np.testing.assert_array_equal(split.action, np.concatenate(act))
            np.testing.assert_array_equal(split.current, np.concatenate(cur))
            np.testing.assert_array_equal(split.episode, np.concatenate(idx))
    assert sorted(ds.episodes) == sorted(str(f) for f in files)


def test_invalid_files_are_listed_before_a_layout_error_of_a_valid_one(tmp_path):
    _write(tmp_path / "a_no_wrist.h5", absent=WRIST_CHANNELS)  # valid, but teleop_wrist needs the wrist
    (tmp_path / "b_broken.h5").write_bytes(b"not an hdf5 file")
    with pytest.raises(InvalidEpisodesError, match="b_broken.h5"):
        build_dataset(tmp_path, "teleop_wrist", eval_fraction=0.0)
    # (a teleop_wrist layout observes the wrist: the absent channel is named, not a vague error)
    with pytest.raises(
        AbsentChannelError,
        match=r"a_no_wrist\.h5: layout teleop_wrist needs dataset 'observations/wrist_pos'",
    ):
        build_dataset(tmp_path, "teleop_wrist", eval_fraction=0.0, skip_invalid=True)


# --- split --------------------------------------------------------------------------------
def test_split_is_seeded_disjoint_and_eighty_twenty():
    tr, ev = split_episodes(10, 0.2, seed=7)
    assert len(ev) == 2 and len(tr) == 8
    assert set(tr).isdisjoint(ev) and set(tr) | set(ev) == set(range(10))
    tr2, ev2 = split_episodes(10, 0.2, seed=7)
    np.testing.assert_array_equal(tr, tr2)
    np.testing.assert_array_equal(ev, ev2)
    assert len({tuple(split_episodes(10, 0.2, seed=s)[1]) for s in range(8)}) > 1  # the seed matters
    assert len(split_episodes(3, 0.2, seed=0)[1]) == 1  # at least one eval episode
    with pytest.raises(DatasetError, match="at least 2 episodes"):
        split_episodes(1, 0.2, seed=0)
    with pytest.raises(DatasetError, match="eval_fraction"):
        split_episodes(10, 1.0, seed=0)


def test_dataset_split_never_mixes_an_episode(tmp_path):
    for k in range(10):
        _write(tmp_path / f"ep{k:02d}.h5", T=8 + k, seed=k)
    ds = build_dataset(tmp_path, "teleop_no_current", H=4, K=3, eval_fraction=0.2, seed=5)
    assert len(ds.eval_episodes) == 2 and set(ds.train_episodes).isdisjoint(ds.eval_episodes)
    assert set(ds.train_episodes) | set(ds.eval_episodes) == set(ds.episodes)
    train_ids, eval_ids = set(ds.train.episode.tolist()), set(ds.eval.episode.tolist())
    assert train_ids.isdisjoint(eval_ids)
    assert {ds.episodes[i] for i in eval_ids} == set(ds.eval_episodes)
    lengths = {f"ep{k:02d}.h5": 8 + k for k in range(10)}
    assert len(ds.eval) == sum(lengths[p.rsplit("/", 1)[1]] for p in ds.eval_episodes)
    again = build_dataset(tmp_path, "teleop_no_current", H=4, K=3, eval_fraction=0.2, seed=5)
    assert again.eval_episodes == ds.eval_episodes and again.manifest_hash == ds.manifest_hash


# --- small-motion filter --------------------------------------------------------------------
def test_small_motion_filter_drops_static_chunks(tmp_path):
    # joint 0 of q_cmd: 0 for t < 10, then 0.1, 0.2, ... ; K = 3. Displacement of chunk t by hand:
    # t <= 7: 0; t = 8: 0.1; t = 9..17: 0.2; t = 18: 0.1 (last held); t = 19: 0.
    T = 20
    q_cmd = np.zeros((T, 16))
    q_cmd[10:, 0] = 0.1 * np.arange(1, T - 9)
    _write(tmp_path / "idle.h5", T=T, q_cmd=q_cmd)
    kept = {
        eps: build_dataset(tmp_path, "policy", H=2, K=3, eval_fraction=0.0, motion_eps=eps)
        for eps in (None, 0.05, 0.15)
    }
    assert len(kept[None].train) == 20
    assert len(kept[0.05].train) == 11 and len(kept[0.15].train) == 9
    with pytest.raises(DatasetError, match="no training samples left"):
        build_dataset(tmp_path, "policy", H=2, K=3, eval_fraction=0.0, motion_eps=0.25)
    # the survivors are exactly chunks 9..17: their first action is q_cmd[9..17]
    ds = kept[0.15]
    first = ds.normalization.action.denormalize(ds.train.action[:, 0].astype(np.float64))[:, 0]
    np.testing.assert_allclose(first, q_cmd[9:18, 0], atol=1e-6)


# --- layouts ------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "hand,widths",
    [
        # n, then (obs, act) for teleop, teleop_no_current, policy, policy_no_current,
        # teleop_wrist, teleop_wrist_no_current, teleop_wrist_cmd, teleop_wrist_cmd_no_current:
        # 3n, 2n, n + 9 + n + 9, n + 9 + 9, 3n + 9, 2n + 9, 4n + 9, 3n + 9;
        # actions n, n, n + 9, n + 9, n, n, n, n
        ("leap", {"teleop": (48, 16), "teleop_no_current": (32, 16),
                  "policy": (50, 25), "policy_no_current": (34, 25),
                  "teleop_wrist": (57, 16), "teleop_wrist_no_current": (41, 16),
                  "teleop_wrist_cmd": (73, 16), "teleop_wrist_cmd_no_current": (57, 16)}),
        ("dex3", {"teleop": (21, 7), "teleop_no_current": (14, 7),
                  "policy": (32, 16), "policy_no_current": (25, 16),
                  "teleop_wrist": (30, 7), "teleop_wrist_no_current": (23, 7),
                  "teleop_wrist_cmd": (37, 7), "teleop_wrist_cmd_no_current": (30, 7)}),
    ],
)  # fmt: skip
def test_all_layouts_have_the_documented_widths(tmp_path, hand, widths):
    for k in range(3):
        _write(tmp_path / f"ep{k}.h5", hand=hand, T=7, seed=k)
    n = len(get_hand(hand).joint_names)
    assert set(widths) == set(LAYOUTS)
    for name, (D, A) in widths.items():
        assert (LAYOUTS[name].obs_dim(n), LAYOUTS[name].act_dim(n)) == (D, A)
        ds = build_dataset(tmp_path, name, H=4, K=5, eval_fraction=0.34, seed=0)
        assert (ds.obs_dim, ds.act_dim) == (D, A)
        assert ds.train.obs.shape[1:] == (4, D) and ds.train.action.shape[1:] == (5, A)
        assert ds.train.current.shape[1:] == (n,) and ds.eval.obs.shape[1:] == (4, D)
        assert ds.normalization.obs.lo.shape == (D,) and ds.normalization.action.lo.shape == (A,)
        assert ds.hand == get_hand(hand).name and ds.layout == name


# --- bad inputs ---------------------------------------------------------------------------
def test_episode_of_another_hand_names_file_and_key(tmp_path):
    _write(tmp_path / "leap0.h5")
    with pytest.raises(
        InvalidEpisodesError, match=r"leap0\.h5.*'hand' is 'leap', expected 'dex3_left'"
    ) as info:
        build_dataset(tmp_path, "teleop", eval_fraction=0.0, hand="dex3")
    assert isinstance(info.value.invalid[0].error, HandMismatchError)
    _write(tmp_path / "zdex.h5", hand="dex3")  # a folder mixing hands
    with pytest.raises(HandMismatchError, match=r"zdex\.h5.*'hand' is 'dex3_left'"):
        build_dataset(tmp_path, "teleop", eval_fraction=0.0)


def test_missing_keys_name_file_and_key(tmp_path):
    path = _write(tmp_path / "nocur.h5")
    with h5py.File(path, "a") as f:
        del f["observations/current"]
    with pytest.raises(InvalidEpisodesError, match=r"nocur\.h5.*'observations/current'") as info:
        build_dataset(path, "teleop_no_current", eval_fraction=0.0)
    assert isinstance(info.value.invalid[0].error, MissingKeyError)
    nogoal = _write(tmp_path / "nogoal.h5", goal=False)
    assert len(build_dataset(nogoal, "teleop", eval_fraction=0.0).train) == 12  # teleop needs no goal
    with pytest.raises(MissingKeyError, match=r"nogoal\.h5.*'observations/goal'"):
        build_dataset(nogoal, "policy", eval_fraction=0.0)


@pytest.mark.parametrize("layout", ["policy", "policy_no_current"])
def test_a_layout_needing_an_absent_channel_is_refused_naming_file_and_channel(tmp_path, layout):
    real = _write(tmp_path / "real_take.h5", absent=WRIST_CHANNELS)  # a real hand: no wrist measured
    assert len(build_dataset(real, "teleop", eval_fraction=0.0).train) == 12  # teleop needs no wrist
    with pytest.raises(
        AbsentChannelError, match=r"real_take\.h5: layout policy\w* needs dataset 'observations/wrist_pos'"
    ):
        build_dataset(real, layout, eval_fraction=0.0)
    only_target = _write(tmp_path / "t.h5", absent=("wrist_target",))  # the action needs it too
    with pytest.raises(AbsentChannelError, match=r"t\.h5: layout \w+ needs dataset 'wrist_target'"):
        build_dataset(only_target, layout, eval_fraction=0.0)


def test_newer_schema_names_file_and_key(tmp_path):
    path = _write(tmp_path / "future.h5")
    with h5py.File(path, "a") as f:
        f.attrs["schema_version"] = SCHEMA_VERSION + 1
    with pytest.raises(InvalidEpisodesError, match=r"future\.h5.*'schema_version'") as info:
        build_dataset(tmp_path, "teleop", eval_fraction=0.0)
    assert isinstance(info.value.invalid[0].error, SchemaVersionError)


def test_empty_folder_and_bad_arguments(tmp_path):
    with pytest.raises(DatasetError, match="no episode files"):
        build_dataset(tmp_path, "teleop")
    with pytest.raises(DatasetError, match="no such episode file or folder"):
        build_dataset(tmp_path / "absent", "teleop")
    _write(tmp_path / "a.h5")
    with pytest.raises(DatasetError, match="unknown observation layout"):
        build_dataset(tmp_path, "teleop_plus")
    with pytest.raises(DatasetError, match="H and K must be >= 1"):
        build_dataset(tmp_path, "teleop", H=0, eval_fraction=0.0)
    with pytest.raises(DatasetError, match="at least 2 episodes"):
        build_dataset(tmp_path, "teleop")
