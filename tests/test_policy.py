"""crp.policy and crp.checkpoint: aggregation, the per-tick call, round trips and typed errors."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from crp.checkpoint import load_checkpoint, save_checkpoint
from crp.data import LAYOUTS, MinMax, Normalization, observation_frame
from crp.errors import CheckpointError, CheckpointMismatchError, PolicyError
from crp.model import CRPModel, ModelConfig
from crp.policy import ChunkAggregator, CRPPolicy
from hands.base import HandState
from hands.spec import get_hand

torch.set_num_threads(1)
SMALL = dict(feature_dim=16, conv_channels=16, d_model=16, n_layers=1, n_heads=2, ff_dim=32, latent_dim=4)


def make_checkpoint(path: Path, layout: str = "teleop", hand: str = "leap", seed: int = 0, **norm_kw) -> Path:
    """An untrained small model with seeded weights and plausible normalization statistics."""
    spec, lay = get_hand(hand), LAYOUTS[layout]
    n = spec.n_joints
    cfg = ModelConfig(
        obs_dim=lay.obs_dim(n), act_dim=lay.act_dim(n), n_current=n, use_current_head=lay.current, **SMALL
    )
    torch.manual_seed(seed)
    model = CRPModel(cfg)
    rng = np.random.default_rng(seed)
    act_lo = np.concatenate([spec.lower_array, -np.ones(cfg.act_dim - n)])
    act_hi = np.concatenate([spec.upper_array, np.ones(cfg.act_dim - n)])
    norm = Normalization(
        obs=MinMax(lo=-rng.uniform(0.5, 2, cfg.obs_dim), hi=rng.uniform(0.5, 2, cfg.obs_dim)),
        action=MinMax(lo=norm_kw.get("act_lo", act_lo), hi=norm_kw.get("act_hi", act_hi)),
        current=MinMax(lo=-np.ones(n), hi=np.ones(n)),
        action_ref=norm_kw.get("action_ref", "absolute"),
    )
    return save_checkpoint(
        path,
        model=model,
        normalization=norm.to_dict(),
        layout=layout,
        hand=spec.name,
        joint_names=spec.joint_names,
        manifest_hash="test",
        train_config={"seed": seed},
        epoch=0,
        metrics={},
    )


def states(hand: str, T: int, seed: int = 0) -> list[tuple[HandState, np.ndarray]]:
    """T ticks of (measured state, operator command) inside the joint limits."""
    spec = get_hand(hand)
    rng = np.random.default_rng(seed)
    lo, hi = spec.lower_array, spec.upper_array
    out = []
    for t in range(T):
        q = lo + (hi - lo) * rng.uniform(0.2, 0.8, spec.n_joints)
        q_cmd = np.clip(q + rng.normal(0, 0.05, spec.n_joints), lo, hi)
        out.append(
            (HandState(stamp=t / 30, q=q, dq=np.zeros_like(q), current=rng.normal(0, 50, q.shape)), q_cmd)
        )
    return out


# --- aggregation -----------------------------------------------------------------------------


def _chunks(T: int, K: int) -> list[np.ndarray]:
    """Chunk predicted at tick t holds 100 t + k at entry k (one action dim, then its negative)."""
    return [np.stack([100.0 * t + np.arange(K), -(100.0 * t + np.arange(K))], axis=1) for t in range(T)]


@pytest.mark.parametrize(
    ("M", "expected"),
    [
        (1, 400.0),  # newest only: c4[0]
        (2, (400 + 0.5 * 301) / 1.5),  # 367.0
        (3, (400 + 0.5 * 301 + 0.25 * 202) / 1.75),  # 343.43
        (4, (400 + 0.5 * 301 + 0.25 * 202 + 0.125 * 103) / 1.875),  # 327.4
    ],
)
def test_aggregation_matches_a_hand_computed_example(M, expected):
    agg = ChunkAggregator(K=5, M=M, alpha=0.5)
    outs = [agg.push(c) for c in _chunks(5, 5)]
    assert outs[4] == pytest.approx([expected, -expected])
    assert outs[0] == pytest.approx([0.0, 0.0])  # after reset only the newest prediction exists
    if M >= 2:
        assert outs[1] == pytest.approx([(100 + 0.5 * 1) / 1.5, -(100 + 0.5 * 1) / 1.5])


def test_aggregation_alpha_one_is_a_plain_mean_and_reset_forgets():
    agg = ChunkAggregator(K=4, M=3, alpha=1.0)
    for c in _chunks(3, 4):
        out = agg.push(c)
    assert out[0] == pytest.approx((200 + 101 + 2) / 3)
    agg.reset()
    assert agg.push(_chunks(1, 4)[0])[0] == 0.0
    with pytest.raises(PolicyError, match="M must be in 1..K=4"):
        ChunkAggregator(K=4, M=5)
    with pytest.raises(PolicyError, match="alpha"):
        ChunkAggregator(K=4, M=2, alpha=0.0)
    with pytest.raises(PolicyError, match="expected K=4"):
        agg.push(np.zeros((3, 2)))


# --- checkpoints -----------------------------------------------------------------------------


def test_checkpoint_round_trip_reproduces_predictions_exactly(tmp_path):
    path = make_checkpoint(tmp_path / "a.pt", "policy", "dex3_left", seed=3)
    ckpt = load_checkpoint(path, expect_hand=get_hand("dex3_left"), expect_layout="policy")
    torch.manual_seed(3)
    cfg = ckpt.model_config
    original = CRPModel(cfg).eval()  # same seed, same weights as the saved one
    obs = torch.randn(5, cfg.H, cfg.obs_dim)
    with torch.no_grad():
        assert torch.equal(ckpt.build_model()(obs).chunk, original(obs).chunk)
    assert (
        ckpt.hand == "dex3_left"
        and ckpt.layout == "policy"
        and ckpt.joint_names == get_hand("dex3_left").joint_names
    )


def test_loading_for_another_hand_or_layout_is_a_clear_error(tmp_path):
    path = make_checkpoint(tmp_path / "leap.pt", "teleop", "leap")
    with pytest.raises(CheckpointMismatchError, match="is for hand 'leap', expected hand 'dex3_left'"):
        CRPPolicy.load(path, hand_spec=get_hand("dex3_left"))
    with pytest.raises(CheckpointMismatchError, match="layout 'teleop', expected 'teleop_no_current'"):
        CRPPolicy.load(path, expect_layout="teleop_no_current")
    spec = get_hand("leap")
    swapped = replace(spec, joint_names=(spec.joint_names[1], spec.joint_names[0], *spec.joint_names[2:]))
    with pytest.raises(CheckpointMismatchError, match="joint order differs"):
        load_checkpoint(path, expect_hand=swapped)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="cannot be read"):
        load_checkpoint(tmp_path / "junk.pt")
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")


# --- the per-tick call -----------------------------------------------------------------------


WRIST = (np.array([0.0, -0.15, 0.3]), np.array([1.0, 0.0, 0.0, 0.0]))


def _reference_run(path: Path, ticks, M: int, alpha: float) -> list[np.ndarray]:
    """The policy's computation spelled out with the eager model (no jit, no shared buffers);
    layouts that observe the wrist see `WRIST`."""
    ckpt = load_checkpoint(path)
    model, spec = ckpt.build_model(), get_hand(ckpt.hand)
    norm = Normalization.from_dict(ckpt.normalization)
    frames, outs, prev = [], [], None
    agg = ChunkAggregator(ckpt.K, M, alpha)
    for state, q_cmd in ticks:
        v = np.zeros(spec.n_joints) if prev is None else q_cmd - prev
        prev = q_cmd
        frame = observation_frame(
            ckpt.layout,
            q=state.q,
            current=state.current,
            v_intent=v,
            q_intent=q_cmd,
            wrist_pos=WRIST[0],
            wrist_quat=WRIST[1],
        )
        frames.append(norm.obs.normalize(frame))
        window = [frames[0]] * (ckpt.H - len(frames)) + frames[-ckpt.H :]
        with torch.no_grad():
            chunk = model(torch.tensor(np.stack(window)[None], dtype=torch.float32)).chunk[0].numpy()
        outs.append(
            np.clip(norm.action.denormalize(agg.push(chunk.astype(np.float64))), spec.lower, spec.upper)
        )
    return outs


@pytest.mark.parametrize(
    "layout",
    ["teleop", "teleop_no_current", "teleop_wrist", "teleop_wrist_cmd", "teleop_wrist_cmd_no_current"],
)
def test_policy_tick_matches_the_spelled_out_computation(tmp_path, layout):
    path = make_checkpoint(tmp_path / "p.pt", layout, "leap", seed=1)
    ticks = states("leap", 14, seed=1)  # longer than H: the window slides
    expected = _reference_run(path, ticks, M=3, alpha=0.6)
    kw = {"wrist": WRIST} if LAYOUTS[layout].observes_wrist else {}
    for jit, fast in ((False, False), (True, False), (False, True), (True, True)):
        policy = CRPPolicy.load(path, M=3, alpha=0.6, jit=jit, fast=fast)
        got = [policy(s, q_cmd=c, **kw) for s, c in ticks]
        for t, (a, b) in enumerate(zip(got, expected)):
            np.testing.assert_allclose(a, b, atol=1e-5, err_msg=f"tick {t}, jit={jit}, fast={fast}")
        policy.reset()  # a reset policy repeats its first run
        np.testing.assert_allclose(policy(*ticks[0][:1], q_cmd=ticks[0][1], **kw), expected[0], atol=1e-5)
        assert policy.wrist_target is None


def test_a_relative_checkpoint_adds_the_q_of_each_prediction_back(tmp_path):
    """action_ref="relative": prediction m ticks old is an offset from the q measured m ticks ago;
    the tick adds that q back to each before the average (fast and reference ticks alike)."""
    spec = get_hand("leap")
    n = spec.n_joints
    lo, hi = -0.3 * np.ones(n), 0.3 * np.ones(n)
    rel = make_checkpoint(tmp_path / "rel.pt", seed=4, act_lo=lo, act_hi=hi, action_ref="relative")
    # the same net, its offsets read as targets
    ab = make_checkpoint(tmp_path / "abs.pt", seed=4, act_lo=lo, act_hi=hi)
    ticks = states("leap", 12, seed=4)
    w = 0.5 ** np.arange(3)
    for fast in (True, False):
        p_rel, p_abs = CRPPolicy.load(rel, fast=fast), CRPPolicy.load(ab, fast=fast)
        assert p_rel.norm.relative and not p_abs.norm.relative
        qs = []
        for t, (state, q_cmd) in enumerate(ticks):
            qs.insert(0, state.q)
            k = min(t + 1, 3)
            # p_abs (joints unclamped: offsets lie inside the limits' span) gives the average of the
            # offsets; the relative policy adds the weighted q of the ticks they were predicted at
            offset_avg = p_abs(state, q_cmd=q_cmd)
            q_avg = (w[:k, None] * np.stack(qs[:k])).sum(axis=0) / w[:k].sum()
            want = np.clip(offset_avg + q_avg, spec.lower_array, spec.upper_array)
            got = p_rel(state, q_cmd=q_cmd)
            np.testing.assert_allclose(got, want, atol=1e-5, err_msg=f"tick {t}, fast={fast}")


def test_a_command_checkpoint_adds_the_command_of_each_prediction_back(tmp_path):
    """action_ref="command": prediction m ticks old is an offset from the operator's command of
    that tick; the tick adds it back before the average (fast and reference ticks alike)."""
    spec = get_hand("leap")
    n = spec.n_joints
    lo, hi = -0.3 * np.ones(n), 0.3 * np.ones(n)
    kw = dict(seed=4, act_lo=lo, act_hi=hi)
    cmd = make_checkpoint(tmp_path / "cmd.pt", "teleop_wrist_cmd", action_ref="command", **kw)
    ab = make_checkpoint(tmp_path / "abs.pt", "teleop_wrist_cmd", **kw)  # the same net, offsets as targets
    ticks = states("leap", 12, seed=4)
    w = 0.5 ** np.arange(3)
    for fast in (True, False):
        p_cmd, p_abs = CRPPolicy.load(cmd, fast=fast), CRPPolicy.load(ab, fast=fast)
        cmds = []
        for t, (state, q_cmd) in enumerate(ticks):
            cmds.insert(0, q_cmd)
            k = min(t + 1, 3)
            offset_avg = p_abs(state, q_cmd=q_cmd, wrist=WRIST)
            c_avg = (w[:k, None] * np.stack(cmds[:k])).sum(axis=0) / w[:k].sum()
            want = np.clip(offset_avg + c_avg, spec.lower_array, spec.upper_array)
            got = p_cmd(state, q_cmd=q_cmd, wrist=WRIST)
            np.testing.assert_allclose(got, want, atol=1e-5, err_msg=f"tick {t}, fast={fast}")
    bad = make_checkpoint(tmp_path / "bad.pt", "teleop_wrist", action_ref="command", **kw)
    with pytest.raises(PolicyError, match="action_ref 'command' with layout teleop_wrist"):
        CRPPolicy.load(bad)


SHIPPED = sorted((Path(__file__).resolve().parents[1] / "crp" / "checkpoints").glob("*.pt"))


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_fast_tick_gives_the_reference_q_ref_on_a_shipped_checkpoint(path):
    """crp.inference.FirstRows and the fast tick against the reference tick (the model's own
    forward on the whole chunk): 50 seeded random ticks, the same q_ref within float32 rounding."""
    fast, ref = CRPPolicy.load(path), CRPPolicy.load(path, fast=False)
    rng = np.random.default_rng(5)
    wrist = WRIST
    for t, (state, q_cmd) in enumerate(states(fast.hand_name, 50, seed=3)):
        if fast._lay.observes_wrist:
            pos = wrist[0] + rng.normal(0, 0.01, 3)
            quat = wrist[1] + rng.normal(0, 0.05, 4)
            wrist = (pos, quat / np.linalg.norm(quat))
        kw = {"wrist": wrist} if fast._lay.observes_wrist else {}
        np.testing.assert_allclose(
            fast(state, q_cmd=q_cmd, **kw),
            ref(state, q_cmd=q_cmd, **kw),
            rtol=0,
            atol=1e-5,
            err_msg=f"tick {t}",
        )


@pytest.mark.parametrize(
    ("cfg", "rows"),
    [
        (dict(n_layers=1, n_heads=2), 1),
        (dict(n_layers=2, n_heads=4, conv_kernel=5), 3),
        (dict(n_layers=3, n_heads=1, K=6, H=4), 6),
    ],
)
def test_first_rows_are_the_models_chunk_rows(cfg, rows):
    from crp.inference import FirstRows

    small = {**SMALL, **cfg}
    torch.manual_seed(2)
    model = CRPModel(ModelConfig(obs_dim=7, act_dim=5, n_current=3, **small)).eval()
    for p in model.parameters():  # trained-looking biases: every folded bias matters
        p.data.add_(0.1 * torch.randn_like(p))
    obs = torch.randn(1, model.cfg.H, 7)
    with torch.no_grad():
        want = model(obs).chunk[0, :rows]
        got = FirstRows(model, rows).eval()(obs)
    torch.testing.assert_close(got, want, rtol=0, atol=2e-6)
    with pytest.raises(PolicyError, match="rows must be in 1..K"):
        FirstRows(model, model.cfg.K + 1)


def test_policy_clamps_to_the_joint_limits(tmp_path):
    spec = get_hand("dex3_left")
    wide = dict(act_lo=spec.lower_array - 5.0, act_hi=spec.upper_array + 5.0)
    policy = CRPPolicy.load(make_checkpoint(tmp_path / "w.pt", "teleop", "dex3_left", **wide))
    outs = np.stack([policy(s, q_cmd=c) for s, c in states("dex3_left", 6)])
    assert np.all(outs >= spec.lower_array) and np.all(outs <= spec.upper_array)
    assert np.any(np.isclose(outs, spec.lower_array) | np.isclose(outs, spec.upper_array))


def test_policy_layout_needs_goal_and_wrist_and_sets_a_wrist_target(tmp_path):
    policy = CRPPolicy.load(make_checkpoint(tmp_path / "g.pt", "policy", "leap"))
    state, _ = states("leap", 1)[0]
    wrist = (np.array([0.0, 0.0, 0.3]), np.array([1.0, 0.0, 0.0, 0.0]))
    with pytest.raises(PolicyError, match="needs wrist"):
        policy(state, goal=np.zeros(9))
    with pytest.raises(PolicyError, match="goal is missing"):
        policy(state, wrist=wrist)
    q = policy(state, goal=np.r_[0.1, 0.0, 0.2, 1, 0, 0, 0, 1, 0], wrist=wrist)
    assert q.shape == (16,) and np.all(np.isfinite(q))
    pos, quat = policy.wrist_target
    assert pos.shape == (3,) and quat.shape == (4,) and np.linalg.norm(quat) == pytest.approx(1.0)


def test_non_finite_input_or_output_raises_the_typed_error(tmp_path):
    path = make_checkpoint(tmp_path / "n.pt", "teleop", "leap")
    policy = CRPPolicy.load(path)
    state, q_cmd = states("leap", 1)[0]
    bad_q = replace(state, q=np.where(np.arange(16) == 3, np.nan, state.q))
    with pytest.raises(PolicyError, match=r"state.q is non-finite at indices \[3\]"):
        policy(bad_q, q_cmd=q_cmd)
    with pytest.raises(PolicyError, match="state.current is non-finite"):
        policy(replace(state, current=np.full(16, np.inf)), q_cmd=q_cmd)
    with pytest.raises(PolicyError, match=r"q_cmd has shape \(3,\)"):
        policy(state, q_cmd=np.zeros(3))
    # Non-finite weights make a non-finite chunk: caught after the network, before the hand.
    ckpt = load_checkpoint(path)
    ckpt.weights["head.bias"][0] = float("nan")
    broken = CRPPolicy(ckpt, get_hand("leap"))
    with pytest.raises(PolicyError, match="non-finite CRP"):
        broken(state, q_cmd=q_cmd)
    assert issubclass(PolicyError, Exception)
