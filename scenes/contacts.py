"""Hand-object contact forces and the permanent deformation they leave (privileged sim reads).

`contact_normal_forces(model, data, bodies_a, bodies_b)` lists the normal force of every contact
between two sets of bodies; `max_contact_normal_force` takes the largest over geom masks in one
pass, `max_normal_force_per_group` the largest per geom group (every object at once);
`Deformation(bound, hand_bodies)` tracks the peak hand contact force on a fragile object and
applies its permanent set (pads sink in, colour turns red). Forces are N, lengths m.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import mujoco
import numpy as np

if TYPE_CHECKING:
    from scenes.scene_utils import BoundObject

DEFORMED_SET = 0.0005  # m of permanent set above which an object counts as deformed
RED = np.array([0.85, 0.1, 0.1, 1.0])


def contact_normal_forces(
    model: mujoco.MjModel, data: mujoco.MjData, bodies_a: np.ndarray, bodies_b: np.ndarray
) -> np.ndarray:
    """(k,) N, normal force of every active contact between a body in `bodies_a` and one in `bodies_b`."""
    n = data.ncon
    if n == 0:
        return np.zeros(0)
    geom = data.contact.geom[:n]
    b1 = model.geom_bodyid[geom[:, 0]]
    b2 = model.geom_bodyid[geom[:, 1]]
    hit = (np.isin(b1, bodies_a) & np.isin(b2, bodies_b)) | (np.isin(b2, bodies_a) & np.isin(b1, bodies_b))
    out = np.zeros(6)
    forces = []
    for i in np.flatnonzero(hit):
        mujoco.mj_contactForce(model, data, int(i), out)
        forces.append(abs(out[0]))
    return np.asarray(forces)


def max_contact_normal_force(
    model: mujoco.MjModel, data: mujoco.MjData, geoms_a: np.ndarray, geoms_b: np.ndarray
) -> float:
    """N, the largest normal force of the active contacts between a geom in mask `geoms_a` and one in
    mask `geoms_b` (bool (ngeom,)), 0 without any: `contact_normal_forces(...).max()` in one pass.

    With elliptic cones a contact's normal force is its first constraint row, exactly what
    `mj_contactForce` returns as element 0 (a contact outside the constraint, efc_address < 0,
    carries none); other cones take the per-contact path.
    """
    n = data.ncon
    if n == 0:
        return 0.0
    geom = data.contact.geom[:n]
    g1, g2 = geom[:, 0], geom[:, 1]
    hit = (geoms_a[g1] & geoms_b[g2]) | (geoms_a[g2] & geoms_b[g1])
    if not hit.any():
        return 0.0
    if model.opt.cone != mujoco.mjtCone.mjCONE_ELLIPTIC:
        out, best = np.zeros(6), 0.0
        for i in np.flatnonzero(hit):
            mujoco.mj_contactForce(model, data, int(i), out)
            best = max(best, abs(out[0]))
        return best
    adr = data.contact.efc_address[:n][hit]
    adr = adr[adr >= 0]
    return float(np.abs(data.efc_force[adr]).max()) if adr.size else 0.0


def max_normal_force_per_group(
    model: mujoco.MjModel, data: mujoco.MjData, geoms_a: np.ndarray, group: np.ndarray, n_groups: int
) -> np.ndarray:
    """(n_groups,) N: per group g, `max_contact_normal_force(model, data, geoms_a, group == g)`,
    all in one pass over the contacts. geoms_a: bool (ngeom,); group: int (ngeom,), a geom's group
    in 0..n_groups-1 or -1 for none (groups are disjoint: one object's geoms each)."""
    out = np.zeros(n_groups)
    n = data.ncon
    if n == 0:
        return out
    geom = data.contact.geom[:n]
    g1, g2 = geom[:, 0], geom[:, 1]
    # the group of the contact's other geom where one side is in geoms_a (a hand geom is in no group)
    other = np.where(geoms_a[g1], group[g2], np.where(geoms_a[g2], group[g1], -1))
    hit = other >= 0
    if not hit.any():
        return out
    if model.opt.cone != mujoco.mjtCone.mjCONE_ELLIPTIC:
        f6 = np.zeros(6)
        for i in np.flatnonzero(hit):
            mujoco.mj_contactForce(model, data, int(i), f6)
            out[other[i]] = max(out[other[i]], abs(f6[0]))
        return out
    adr = data.contact.efc_address[:n]
    hit &= adr >= 0
    np.maximum.at(out, other[hit], np.abs(data.efc_force[adr[hit]]))
    return out


class Deformation:
    """Permanent deformation of one object from the peak hand contact force on it.

    Every `update` reads the largest normal force between the hand and the
    object. Above `yield_force` the permanent set grows to
    (peak - yield) * plastic_per_newton (m), never shrinking; it shifts the
    pads' spring rest position inward (the object visibly squashes and keeps a
    lower, deformed stiffness range) and blends the colour to red. Objects
    without a yield force only record the peak force.
    """

    def __init__(self, bound: BoundObject, hand_bodies: np.ndarray):
        self.bound = bound
        self.hand_bodies = np.asarray(hand_bodies)
        self.spec = bound.spec
        self.base_rgba: np.ndarray | None = None
        self._geoms: tuple[np.ndarray, np.ndarray] | None = None  # (hand, object) masks, per model
        self.reset()

    def reset(self, model: mujoco.MjModel | None = None) -> None:
        self.peak_force = 0.0  # N, largest hand contact force seen
        self.set = 0.0  # m, permanent set
        if model is not None:
            self._apply(model)

    @property
    def deformed(self) -> bool:
        return self.set > DEFORMED_SET

    def update(self, model: mujoco.MjModel, data: mujoco.MjData) -> float:
        """Read this instant's largest hand contact force (N) on the object and grow the set."""
        if self._geoms is None:
            self._geoms = (
                np.isin(model.geom_bodyid, self.hand_bodies),
                np.isin(model.geom_bodyid, self.bound.bodies),
            )
        return self.record(model, max_contact_normal_force(model, data, *self._geoms))

    def record(self, model: mujoco.MjModel, force: float) -> float:
        """Take `force` (N) as this instant's largest hand contact force on the object (read by the
        caller, as `update` would) and grow the set; returns it."""
        self.peak_force = max(self.peak_force, force)
        if self.spec.yield_force is not None and force > self.spec.yield_force:
            new_set = (force - self.spec.yield_force) * self.spec.plastic_per_newton
            if new_set > self.set:
                self.set = min(new_set, 0.9 * self.spec.travel if self.spec.soft else new_set)
                self._apply(model)
        return force

    def _apply(self, model: mujoco.MjModel) -> None:
        b = self.bound
        if b.pad_qpos.size:
            model.qpos_spring[b.pad_qpos] = -self.set
        if self.base_rgba is None:
            self.base_rgba = model.geom_rgba[b.geoms].copy()
        travel = self.spec.travel if self.spec.soft else 0.005
        w = min(1.0, self.set / (0.5 * travel)) if self.set > 0 else 0.0
        model.geom_rgba[b.geoms] = (1 - w) * self.base_rgba + w * RED
