"""HandSpec registry: orders, ranges and gains match the hardware facts."""

import numpy as np
import pytest

from hands import HANDS, UnknownHandError, get_hand


def test_leap_joint_order_is_hardware_order():
    spec = get_hand("leap")
    assert spec.n_joints == 16
    # index 0-3, middle 4-7, ring 8-11, thumb 12-15; MCP side first in each finger
    assert spec.joint_names[0] == "index_mcp_side"
    assert spec.joint_names[1] == "index_mcp_fwd"
    assert [n.split("_")[0] for n in spec.joint_names[::4]] == ["index", "middle", "ring", "thumb"]
    assert spec.fingers[3] == ("thumb", (12, 13, 14, 15))
    # URDF ranges for the thumb (Menagerie's look shifted by one slot)
    assert spec.lower[13] == pytest.approx(-0.47) and spec.upper[13] == pytest.approx(2.443)
    assert spec.lower[14] == pytest.approx(-1.20) and spec.upper[14] == pytest.approx(1.90)


def test_leap_side_joints_run_softer_gains():
    spec = get_hand("leap")
    for i in (0, 4, 8):
        assert spec.kp[i] == pytest.approx(0.75 * spec.kp[i + 1])
        assert spec.dynamixel.p_gain[i] == 450 and spec.dynamixel.p_gain[i + 1] == 600


@pytest.mark.parametrize("side", ["left", "right"])
def test_dex3_joint_order_and_mirrored_ranges(side):
    spec = get_hand(f"dex3_{side}")
    assert spec.joint_names == ("thumb_0", "thumb_1", "thumb_2", "middle_0", "middle_1", "index_0", "index_1")
    assert spec.torque_limit[0] == pytest.approx(2.45)
    assert all(t == pytest.approx(1.4) for t in spec.torque_limit[1:])
    left = get_hand("dex3_left")
    if side == "right":
        assert spec.lower[3] == pytest.approx(-left.upper[3]) and spec.upper[3] == pytest.approx(
            -left.lower[3]
        )


@pytest.mark.parametrize("name", sorted(HANDS))
def test_poses_within_limits_and_clip(name):
    spec = HANDS[name]
    for pose in (spec.open_pose, spec.closed_pose):
        assert np.all(np.asarray(pose) >= spec.lower_array) and np.all(np.asarray(pose) <= spec.upper_array)
    wild = np.full(spec.n_joints, 10.0)
    assert np.array_equal(spec.clip(wild), spec.upper_array)


def test_unknown_hand_lists_choices():
    with pytest.raises(UnknownHandError, match="available: .*dex3_left.*leap"):
        get_hand("allegro")


def test_alias_dex3_is_left():
    assert get_hand("dex3") is HANDS["dex3_left"]


def test_joint_index_error_names_joint_and_choices():
    spec = get_hand("leap")
    assert spec.joint_index("thumb_ip") == 15
    with pytest.raises(KeyError, match="pinky_dip.*index_mcp_side"):
        spec.joint_index("pinky_dip")
