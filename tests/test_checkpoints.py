"""The shipped CRP checkpoints in crp/checkpoints/: each loads, fits its hand spec and layout, runs a tick."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from app.studio import CRP_CURRENT, CRP_NO_CURRENT, find_checkpoints
from crp.checkpoint import MAX_BYTES, load_checkpoint
from crp.data import LAYOUTS
from crp.policy import CRPPolicy
from hands.base import HandState
from hands.spec import get_hand

torch.set_num_threads(1)
FOLDER = Path(__file__).resolve().parents[1] / "crp" / "checkpoints"
# file name -> (hand, observation layout); how each is made: crp/checkpoints/README.md
SHIPPED = {
    "dex3_left_board_wipe_teleop.pt": ("dex3_left", "teleop"),
    "dex3_left_board_wipe_teleop_no_current.pt": ("dex3_left", "teleop_no_current"),
    "leap_grasp_teleop.pt": ("leap", "teleop"),
    "leap_grasp_teleop_no_current.pt": ("leap", "teleop_no_current"),
    "leap_grasp_teleop_wrist.pt": ("leap", "teleop_wrist"),
    "leap_grasp_teleop_wrist_no_current.pt": ("leap", "teleop_wrist_no_current"),
}


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_shipped_checkpoint_fits_its_hand_and_layout(name):
    hand, layout = SHIPPED[name]
    path = FOLDER / name
    assert path.is_file(), f"{path} is missing (see crp/checkpoints/README.md for how it is made)"
    assert path.stat().st_size < MAX_BYTES
    spec = get_hand(hand)
    ckpt = load_checkpoint(path, expect_hand=spec, expect_layout=layout)
    lay, n = LAYOUTS[layout], spec.n_joints
    assert ckpt.joint_names == spec.joint_names
    assert (ckpt.model_config.obs_dim, ckpt.model_config.act_dim) == (lay.obs_dim(n), lay.act_dim(n))
    assert ckpt.model_config.use_current_head == lay.current
    assert ckpt.manifest_hash and np.isfinite(ckpt.metrics["eval_ref"])
    # The studio sorts it into the right CRP mode for this hand.
    found = find_checkpoints(FOLDER, spec, has_wrist=lay.observes_wrist)
    assert path in found[CRP_CURRENT if lay.current else CRP_NO_CURRENT]

    policy = CRPPolicy.load(path, hand_spec=spec, expect_layout=layout)
    q = np.asarray(spec.open_pose, dtype=float)
    wrist = (np.array([0.0, 0.0, 0.3]), np.array([1.0, 0.0, 0.0, 0.0])) if lay.observes_wrist else None
    for t in range(12):
        state = HandState(stamp=t / 30, q=q, dq=np.zeros(n), current=np.zeros(n))
        out = policy(state, q_cmd=q + 0.01 * t, wrist=wrist)
    assert out.shape == (n,) and np.all(np.isfinite(out))
    assert np.all(out >= spec.lower_array) and np.all(out <= spec.upper_array)


def test_the_studio_lists_only_the_checkpoints_of_its_own_hand():
    right = find_checkpoints(FOLDER, get_hand("dex3_right"))
    assert right[CRP_CURRENT] == [] and right[CRP_NO_CURRENT] == []  # the shipped Dex3 ones are left-hand
    leap = find_checkpoints(FOLDER, get_hand("leap"))  # a real LEAP: no wrist, no wrist models
    assert [p.name for p in leap[CRP_CURRENT]] == ["leap_grasp_teleop.pt"]
    assert [p.name for p in leap[CRP_NO_CURRENT]] == ["leap_grasp_teleop_no_current.pt"]
    sim = find_checkpoints(FOLDER, get_hand("leap"), has_wrist=True)  # on its arm: the wrist ones first
    assert [p.name for p in sim[CRP_CURRENT]] == ["leap_grasp_teleop_wrist.pt", "leap_grasp_teleop.pt"]
    assert [p.name for p in sim[CRP_NO_CURRENT]] == [
        "leap_grasp_teleop_wrist_no_current.pt",
        "leap_grasp_teleop_no_current.pt",
    ]


def test_every_checkpoint_in_the_folder_is_listed_here():
    assert sorted(p.name for p in FOLDER.glob("*.pt")) == sorted(SHIPPED)


@pytest.mark.parametrize("name", sorted(n for n in SHIPPED if n.startswith("leap_")))
def test_shipped_leap_model_follows_the_grasp_slider_in_free_space(name):
    """The studio's control loop on a simulated LEAP with the shipped model as its assistance mode:
    a grasp-slider drag to 0.7 over 3 s, then let go; the hand ends near where the slider is.
    A wrist model runs on the hand in the free-space scene (the wrist pose of its demos).
    (Over 8 s the first with-current model does not follow: README, "Shipped checkpoints".)"""
    from eval.grasp_checks import FOLLOW_TO, FOLLOW_TOL, free_follow
    from teleop.assist import load_crp_assist

    mode = CRP_NO_CURRENT if "no_current" in name else CRP_CURRENT
    assist = load_crp_assist(FOLDER / name, mode, get_hand("leap"))
    closure = free_follow(mode, assist, on_arm="_wrist" in name)
    assert abs(closure - FOLLOW_TO) < FOLLOW_TOL, closure
