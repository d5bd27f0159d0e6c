"""Recipe "push" of the corrective demonstrators (scenes.corrective.PushDisturbance): in contact the
executed closure is pushed past the corrected command now and then, the label stays the correction."""

from __future__ import annotations

import numpy as np

from crp.episode import read_episode
from crp.recorder import Recorder
from eval.rollout import run_episode
from scenes import corrective, make_operator, make_scene
from scenes.grasp import digit_synergy


def test_push_needs_contact_and_rises_holds_and_eases_back_to_zero():
    assert not corrective.PushDisturbance(None, 1 / 30).active  # the other recipes never push
    rng = np.random.default_rng(0)
    push = corrective.PushDisturbance(rng, 1 / 30)
    push.active = True
    assert all(push.update(False) == 0.0 for _ in range(3000))  # never without contact
    trace = [push.update(True) for _ in range(600)]
    assert max(trace) > 0.0
    start = next(i for i, d in enumerate(trace) if d > 0.0)
    end = next(i for i in range(start, len(trace)) if trace[i] == 0.0)
    one = np.array(trace[start:end])
    assert corrective.PUSH_AMP[0] <= one.max() <= corrective.PUSH_AMP[1] + 1e-12
    peak = int(np.argmax(one))
    assert np.all(np.diff(one[: peak + 1]) >= -1e-12) and np.all(np.diff(one[peak:]) <= 1e-12)
    lo = corrective.PUSH_RISE[0] + corrective.PUSH_HOLD[0] + corrective.PUSH_EASE[0]
    hi = corrective.PUSH_RISE[1] + corrective.PUSH_HOLD[1] + corrective.PUSH_EASE[1]
    assert lo - 1 / 15 <= len(one) / 30 <= hi + 1 / 15  # one rise, hold and ease


def _episode(tmp_path, kind: str, seed: int):
    scene = make_scene("grasp", object="foam_cup")
    with Recorder(tmp_path / kind) as rec:
        res = run_episode(scene, make_operator(kind, scene), recorder=rec, seed=seed, name=f"s{seed}")
        rec.wait()
    return read_episode(res["path"]), scene


def test_pushed_execution_keeps_the_correction_as_the_label(tmp_path):
    seed = 1000002  # a foam-cup demo of the push set with a push in its hold (see the README)
    push, scene = _episode(tmp_path, "corrective_push", seed)
    split, _ = _episode(tmp_path, "corrective_split", seed)
    syn = digit_synergy(scene.hand.spec)
    label = np.array([syn.closure_of(a) for a in push.action])
    sent = np.array([syn.closure_of(q) for q in push.q_ref])
    pushed = np.flatnonzero(sent - label > 1e-9)
    assert pushed.size > 5, "no push in this demo"
    first = int(pushed[0])
    assert (sent - label).max() > 0.05  # pushed well past the label
    # until the first push both recipes are the same person on the same seed, tick for tick
    np.testing.assert_array_equal(push.action[:first], split.action[:first])
    np.testing.assert_array_equal(push.intent[:first], split.intent[:first])
    # during a push the label holds where the correction was (or opens with the intent), while
    # the hand is sent further closed and its current shows it
    gaps = np.flatnonzero(np.diff(pushed) > 1)
    run = pushed[: gaps[0] + 1] if gaps.size else pushed  # the first push
    assert label[run].max() <= label[first - 1] + 0.01  # the operator's own noise: ~0.002 closure
    mcp = scene.hand.spec.joint_index("index_mcp_fwd")
    peak = run[np.argmax(sent[run] - label[run])]
    assert push.current[peak + 3, mcp] > push.current[first - 1, mcp]
    # away from pushes what is sent is the label (the rollout sends q_exec only when given)
    calm = np.setdiff1d(np.arange(len(label)), np.concatenate([pushed, pushed + 1, pushed - 1]))
    np.testing.assert_allclose(push.q_ref[calm], push.action[calm], atol=1e-9)
