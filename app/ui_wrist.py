"""Numeric wrist fields for the Task panel: where the wrist target is, typed in instead of dragged.

Position in metres (world frame) and orientation as roll / pitch / yaw in degrees (rotations
about the world x, y and z axes, applied in that order: R = Rz(yaw) Ry(pitch) Rx(roll)). A value
typed by the client in control moves the wrist there (the studio's minimum-jerk wrist move); the
fields follow the wrist target when something else moves it (a gizmo drag, Approach, Lift).
"""

from __future__ import annotations

import numpy as np

POS_STEP_M = 0.005
ANGLE_STEP_DEG = 1.0
SHOW_TOL_M = 5e-4  # the fields are rewritten only when the target moved more than this
SHOW_TOL_DEG = 0.2


def rpy_deg_to_quat(rpy_deg) -> np.ndarray:
    """(4,) wxyz of R = Rz(yaw) Ry(pitch) Rx(roll), angles in degrees."""
    r, p, y = np.radians(np.asarray(rpy_deg, dtype=np.float64)) / 2.0
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    q = np.array(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )
    return q / np.linalg.norm(q)


def quat_to_rpy_deg(quat) -> np.ndarray:
    """(3,) roll, pitch, yaw in degrees of a wxyz quaternion (the inverse of `rpy_deg_to_quat`)."""
    w, x, y, z = np.asarray(quat, dtype=np.float64) / np.linalg.norm(quat)
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.degrees([roll, pitch, yaw])


class WristFields:
    """Two vector fields in the current GUI folder. on_move(event, (pos (3,), quat (4,))) is called
    when a client types a value; `show(pose)` puts the target's pose in the fields."""

    def __init__(self, gui, pose, on_move):
        pos, quat = (np.asarray(v, dtype=np.float64) for v in pose)
        self.on_move = on_move
        self.pos = gui.add_vector3("Wrist position (m)", tuple(np.round(pos, 4)), step=POS_STEP_M)
        self.rpy = gui.add_vector3(
            "Wrist roll/pitch/yaw (deg)", tuple(np.round(quat_to_rpy_deg(quat), 1)), step=ANGLE_STEP_DEG
        )
        # what `show` last wrote: a field holding anything else has a client's typing that `_typed`
        # has not taken yet, and `show` must not overwrite it (viser sets the value before it runs
        # the callback, and the UI's refresh thread calls `show` in between now and then)
        self._shown = (self.pos.value, self.rpy.value)
        self.pos.on_update(self._typed)
        self.rpy.on_update(self._typed)

    def pose(self) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(self.pos.value, dtype=np.float64), rpy_deg_to_quat(self.rpy.value)

    def _typed(self, event) -> None:
        if event.client_id is None:
            return  # `show` wrote it
        pose = self.pose()
        self._shown = (self.pos.value, self.rpy.value)  # taken: `show` may write again
        self.on_move(event, pose)

    def show(self, pose) -> None:
        if (self.pos.value, self.rpy.value) != self._shown:
            return  # a client's typing on its way to `_typed`
        pos, quat = (np.asarray(v, dtype=np.float64) for v in pose)
        if np.max(np.abs(pos - np.asarray(self.pos.value))) > SHOW_TOL_M:
            self.pos.value = tuple(np.round(pos, 4))
        rpy = quat_to_rpy_deg(quat)
        diff = (rpy - np.asarray(self.rpy.value) + 180.0) % 360.0 - 180.0
        if np.max(np.abs(diff)) > SHOW_TOL_DEG:
            self.rpy.value = tuple(np.round(rpy, 1))
        self._shown = (self.pos.value, self.rpy.value)


__all__ = ["WristFields", "quat_to_rpy_deg", "rpy_deg_to_quat"]
