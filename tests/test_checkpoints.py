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
    found = find_checkpoints(FOLDER, spec)
    assert path in found[CRP_CURRENT if lay.current else CRP_NO_CURRENT]

    policy = CRPPolicy.load(path, hand_spec=spec, expect_layout=layout)
    q = np.asarray(spec.open_pose, dtype=float)
    for t in range(12):
        state = HandState(stamp=t / 30, q=q, dq=np.zeros(n), current=np.zeros(n))
        out = policy(state, q_cmd=q + 0.01 * t)
    assert out.shape == (n,) and np.all(np.isfinite(out))
    assert np.all(out >= spec.lower_array) and np.all(out <= spec.upper_array)


def test_every_checkpoint_in_the_folder_is_listed_here():
    assert sorted(p.name for p in FOLDER.glob("*.pt")) == sorted(SHIPPED)
