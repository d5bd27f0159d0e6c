"""The wrist fields' angle convention (app.ui_wrist): roll/pitch/yaw in degrees <-> wxyz."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from app.ui_wrist import quat_to_rpy_deg, rpy_deg_to_quat


def mat_of(quat) -> np.ndarray:
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, np.asarray(quat, dtype=np.float64))
    return m.reshape(3, 3)


def rot(axis: int, deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    i, j = (axis + 1) % 3, (axis + 2) % 3  # cyclic: x -> (y, z), y -> (z, x), z -> (x, y)
    r = np.eye(3)
    r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
    return r


@pytest.mark.parametrize(
    "rpy", [(0, 0, 0), (30, 0, 0), (0, -40, 0), (0, 0, 120), (170, 20, -75), (-90, 45, 10)]
)
def test_rpy_is_z_then_y_then_x_about_the_world_axes_and_round_trips(rpy):
    q = rpy_deg_to_quat(rpy)
    expected = rot(2, rpy[2]) @ rot(1, rpy[1]) @ rot(0, rpy[0])
    np.testing.assert_allclose(mat_of(q), expected, atol=1e-12)
    np.testing.assert_allclose(quat_to_rpy_deg(q), rpy, atol=1e-9)


class _Field:
    """A viser vector field as WristFields uses it: a value and its update callbacks."""

    def __init__(self, value):
        self.value, self.callbacks = value, []

    def on_update(self, cb):
        self.callbacks.append(cb)


class _Gui:
    def add_vector3(self, name, value, step):
        return _Field(value)


class _Event:
    client_id = 7


def test_a_typed_value_is_not_overwritten_before_its_callback_takes_it():
    """viser sets a field's value when the client's message arrives and runs the callback after;
    the UI's refresh (`show`) in between must not write the wrist's pose over the typing."""
    from app.ui_wrist import WristFields

    moves = []
    start = (np.array([0.0, -0.15, 0.30]), np.array([1.0, 0.0, 0.0, 0.0]))
    fields = WristFields(_Gui(), start, lambda event, pose: moves.append(pose))
    fields.pos.value = (0.0, -0.15, 0.27)  # the client typed z - 3 cm
    fields.show(start)  # the refresh thread runs first
    assert fields.pos.value == (0.0, -0.15, 0.27)
    fields.pos.callbacks[0](_Event())  # then viser runs the callback
    np.testing.assert_allclose(moves[-1][0], [0.0, -0.15, 0.27])
    fields.show(start)  # taken: the fields follow the wrist again (it has not moved yet)
    assert fields.pos.value == (0.0, -0.15, 0.3)
