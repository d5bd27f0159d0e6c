"""Shared helpers for task scenes built on `hands.models.build_hand_mjspec`, and their base class.

Building (on an `mujoco.MjSpec`, before compiling):
  `add_table`, `add_lights`, `add_object(mjspec, obj, name, pos)` -> `PlacedObject`,
  `in_palm_frame` (where a tool under the palm goes, whatever the model's palm frame).
After compiling (on the `mujoco.MjModel`):
  `BoundObject(model, placed)` reads/writes an object's pose, mass and pad compression;
  `hand_body_ids(model, spec)`; contact forces and deformation are in scenes.contacts.
Pose helpers: `rot6d(quat)`, `pose9(pos, quat)`, `quat_mul`, `quat_from_axis_angle`,
`yaw_quat`, `quat_to_mat`.
Scenes: `HandObjectScene`, the base of every task scene (build, reset, step, privileged force
reads through `SimHand`'s structure API); `check_stable` raises `SceneUnstableError`.

Frames: world z up; table top at z = `TABLE_TOP` (0). Quaternions are wxyz.
Contact bits: cores use contype=1/conaffinity=1 (collide with everything on
bit 1, MuJoCo's default); pads use contype=2/conaffinity=1, so pads touch
the hand, the table and other cores but never each other (no pad jitter).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from hands.errors import CatStudioError, SpecMismatchError
from hands.mjcf import PALM_BODY, WRIST_BODY, WRIST_TARGET
from hands.spec import HandSpec
from scenes.contacts import Deformation, max_contact_normal_force, max_normal_force_per_group
from scenes.objects import PAD_THICKNESS, ObjectSpec, ObjectSpecError

TABLE_TOP = 0.0  # m, world z of the table surface
PAD_DAMPING_RATIO = 0.7
MIN_PAD_MASS = 0.0005  # kg
# A pad is an explicit spring; keep omega * dt <= 1/sqrt(1.5) so the integrator stays stable.
PAD_STABILITY = 1.5
ROLLING_FRICTION = 0.01  # m, on the cores of round objects


# --- rotations ---------------------------------------------------------------
def quat_to_mat(quat: np.ndarray) -> np.ndarray:
    """(4,) wxyz -> (3, 3) rotation matrix."""
    mat = np.zeros(9)
    q = np.asarray(quat, dtype=np.float64)
    mujoco.mju_quat2Mat(mat, q / np.linalg.norm(q))
    return mat.reshape(3, 3)


def rot6d(quat: np.ndarray) -> np.ndarray:
    """(4,) wxyz -> (6,) continuous 6D rotation: the first two columns of R, column after column."""
    r = quat_to_mat(quat)
    return np.concatenate([r[:, 0], r[:, 1]])


def pose9(pos: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """(3,) m position + (4,) wxyz -> (9,) [position, rot6d]."""
    return np.concatenate([np.asarray(pos, dtype=np.float64), rot6d(quat)])


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b, wxyz."""
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64))
    return out


def quat_from_axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation of `angle` rad about `axis` (3,), wxyz."""
    out = np.zeros(4)
    mujoco.mju_axisAngle2Quat(out, np.asarray(axis, dtype=np.float64), float(angle))
    return out


def yaw_quat(yaw: float) -> np.ndarray:
    """Rotation about world z by `yaw` rad, wxyz."""
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


# --- building ----------------------------------------------------------------
def add_table(mjspec: mujoco.MjSpec, half_size=(0.4, 0.4, 0.02), center_xy=(0.0, 0.0)) -> None:
    """A static table whose top is at z = TABLE_TOP. half_size in m."""
    mjspec.worldbody.add_geom(
        name="table",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=list(half_size),
        pos=[center_xy[0], center_xy[1], TABLE_TOP - half_size[2]],
        rgba=[0.45, 0.35, 0.25, 1.0],
        friction=[0.8, 0.005, 0.0001],
    )


def add_lights(mjspec: mujoco.MjSpec) -> None:
    """One key light from above and a fill light, enough for offscreen renders and the viewer."""
    mjspec.worldbody.add_light(name="key_light", pos=[0.3, -0.3, 1.2], dir=[-0.25, 0.25, -1.0])
    mjspec.worldbody.add_light(name="fill_light", pos=[-0.5, 0.5, 1.0], dir=[0.5, -0.5, -1.0])


def in_palm_frame(mjspec: mujoco.MjSpec, pos_in_wrist) -> tuple[np.ndarray, np.ndarray]:
    """Where a body added under the hand's `palm` goes so that it sits at `pos_in_wrist` (3,) m
    with the wrist's axes: (pos (3,) m, quat (4,) wxyz) in the palm's frame.

    The built-in models' palm frame is the wrist frame (this returns the input and the identity);
    a Menagerie palm is the model's base link, turned and offset in the wrist frame.
    """
    model = mjspec.copy().compile()
    palm = model.body(PALM_BODY).id
    if model.body_parentid[palm] != model.body(WRIST_BODY).id:
        raise SpecMismatchError(f"{mjspec.modelname}: body {PALM_BODY!r} is not a child of {WRIST_BODY!r}")
    q = model.body_quat[palm]
    pos = quat_to_mat(q).T @ (np.asarray(pos_in_wrist, dtype=np.float64) - model.body_pos[palm])
    return pos, np.array([q[0], -q[1], -q[2], -q[3]]) + 0.0  # + 0.0: no negative zeros


@dataclass(frozen=True)
class PlacedObject:
    """Names of what `add_object` added: the core body (with a free joint) and its pads."""

    name: str
    spec: ObjectSpec
    core_body: str
    free_joint: str
    pad_bodies: tuple[str, ...]
    pad_joints: tuple[str, ...]
    pad_mass: float  # kg each


def pad_mass_for(obj: ObjectSpec, physics_hz: float) -> float:
    """kg: the smallest pad mass that keeps the pad spring stable at this physics rate."""
    dt = 1.0 / physics_hz
    return max(MIN_PAD_MASS, PAD_STABILITY * obj.stiffness * dt * dt)


def _pad_layout(obj: ObjectSpec) -> list[tuple[float, float, tuple[float, float, float]]]:
    """Per pad: (angle rad about z, radial distance of the pad body centre, box half-size)."""
    t = PAD_THICKNESS
    n = obj.n_pads
    if obj.shape == "box":
        if n != 4:
            raise ObjectSpecError(f"object {obj.name}: a box has 4 pads (one per side face), found {n}")
        hx, hy, hz = obj.size
        return [
            (0.0, hx - t / 2, (t / 2, 0.9 * (hy - t), 0.85 * hz)),
            (np.pi / 2, hy - t / 2, (t / 2, 0.9 * (hx - t), 0.85 * hz)),
            (np.pi, hx - t / 2, (t / 2, 0.9 * (hy - t), 0.85 * hz)),
            (3 * np.pi / 2, hy - t / 2, (t / 2, 0.9 * (hx - t), 0.85 * hz)),
        ]
    if obj.shape == "cylinder":
        rx = ry = obj.size[0]
        hh = 0.85 * obj.size[1]
    elif obj.shape == "sphere":
        rx = ry = obj.size[0]
        hh = 0.6 * obj.size[0]
    else:  # ellipsoid
        rx, ry = obj.size[0], obj.size[1]
        hh = 0.6 * obj.size[2]
    pads = []
    for i in range(n):
        a = 2 * np.pi * i / n
        r = 1.0 / np.sqrt((np.cos(a) / rx) ** 2 + (np.sin(a) / ry) ** 2)
        half_w = 0.95 * (r - t) * np.tan(np.pi / n)
        pads.append((a, r - t / 2, (t / 2, half_w, hh)))
    return pads


_GEOM = {
    "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
    "sphere": mujoco.mjtGeom.mjGEOM_SPHERE,
    "ellipsoid": mujoco.mjtGeom.mjGEOM_ELLIPSOID,
    "box": mujoco.mjtGeom.mjGEOM_BOX,
}


def add_object(
    mjspec: mujoco.MjSpec,
    obj: ObjectSpec,
    name: str,
    pos,
    quat=(1.0, 0.0, 0.0, 0.0),
    physics_hz: float = 600.0,
) -> PlacedObject:
    """Add `obj` as a free body named `name` at `pos` (m, world) to the worldbody.

    Soft objects get `obj.n_pads` pads on radial slide joints (spring
    `obj.stiffness` N/m, range [-travel, 0]: negative = pressed in). The pad
    masses come out of `obj.mass`, so the total mass stays `obj.mass`.
    """
    size = list(obj.core_size) + [0.0] * (3 - len(obj.core_size))
    friction = [obj.friction, 0.005, 0.0001]
    core = mjspec.worldbody.add_body(name=name, pos=list(pos), quat=list(quat))
    free = core.add_freejoint(name=f"{name}_free")
    pads, joints = [], []
    m_pad = pad_mass_for(obj, physics_hz) if obj.soft else 0.0
    core_mass = obj.mass - m_pad * (obj.n_pads if obj.soft else 0)
    if core_mass < 0.2 * obj.mass:
        raise ObjectSpecError(
            f"object {obj.name}: pads need {m_pad * obj.n_pads:.4f} kg for stability at "
            f"{physics_hz} Hz but the object weighs {obj.mass} kg; lower stiffness or n_pads"
        )
    round_ = obj.shape in ("sphere", "ellipsoid")
    core.add_geom(
        name=f"{name}_core",
        type=_GEOM[obj.shape],
        size=size,
        rgba=list(obj.rgba),
        # Rolling friction (m) keeps round objects from rolling off at the slightest touch.
        friction=[obj.friction, 0.005, ROLLING_FRICTION] if round_ else friction,
        condim=6 if round_ else 4,
        mass=core_mass,
        contype=1,
        conaffinity=1,
    )
    if obj.soft:
        damping = 2 * PAD_DAMPING_RATIO * np.sqrt(obj.stiffness * m_pad)
        for i, (angle, radius, half) in enumerate(_pad_layout(obj)):
            pad = core.add_body(
                name=f"{name}_pad{i}",
                pos=[radius * np.cos(angle), radius * np.sin(angle), 0.0],
                quat=list(yaw_quat(angle)),
            )
            pad.add_joint(
                name=f"{name}_pad{i}_slide",
                type=mujoco.mjtJoint.mjJNT_SLIDE,
                axis=[1.0, 0.0, 0.0],
                stiffness=obj.stiffness,
                damping=damping,
                springref=0.0,
                limited=mujoco.mjtLimited.mjLIMITED_TRUE,
                range=[-obj.travel, 0.0],
            )
            pad.add_geom(
                name=f"{name}_pad{i}_geom",
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=list(half),
                rgba=list(obj.rgba),
                friction=friction,
                condim=4,
                mass=m_pad,
                contype=2,
                conaffinity=1,
            )
            pads.append(f"{name}_pad{i}")
            joints.append(f"{name}_pad{i}_slide")
    return PlacedObject(name, obj, name, free.name, tuple(pads), tuple(joints), m_pad)


# --- after compiling ----------------------------------------------------------
def _id(model: mujoco.MjModel, kind: mujoco.mjtObj, name: str) -> int:
    i = mujoco.mj_name2id(model, kind, name)
    if i < 0:
        raise ObjectSpecError(f"compiled model has no {kind.name.removeprefix('mjOBJ_').lower()} {name!r}")
    return i


class BoundObject:
    """A placed object's handles in a compiled model: pose, mass, pad compression."""

    def __init__(self, model: mujoco.MjModel, placed: PlacedObject):
        self.placed = placed
        self.spec = placed.spec
        self.name = placed.name
        self.body = _id(model, mujoco.mjtObj.mjOBJ_BODY, placed.core_body)
        jnt = _id(model, mujoco.mjtObj.mjOBJ_JOINT, placed.free_joint)
        self.qpos_adr = int(model.jnt_qposadr[jnt])
        self.dof_adr = int(model.jnt_dofadr[jnt])
        self.pad_joints = np.array([_id(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in placed.pad_joints], int)
        self.pad_qpos = (
            model.jnt_qposadr[self.pad_joints].astype(int) if len(self.pad_joints) else np.zeros(0, int)
        )
        self.pad_dof = (
            model.jnt_dofadr[self.pad_joints].astype(int) if len(self.pad_joints) else np.zeros(0, int)
        )
        self.bodies = np.array(
            [self.body] + [_id(model, mujoco.mjtObj.mjOBJ_BODY, b) for b in placed.pad_bodies]
        )
        self.geoms = np.flatnonzero(np.isin(model.geom_bodyid, self.bodies))
        self.core_geom = _id(model, mujoco.mjtObj.mjOBJ_GEOM, f"{placed.name}_core")
        self.base_mass = float(model.body_mass[self.body])
        self.base_inertia = model.body_inertia[self.body].copy()

    def pos(self, data: mujoco.MjData) -> np.ndarray:
        """(3,) m, world position of the core."""
        return data.qpos[self.qpos_adr : self.qpos_adr + 3].copy()

    def quat(self, data: mujoco.MjData) -> np.ndarray:
        """(4,) wxyz, world orientation of the core."""
        return data.qpos[self.qpos_adr + 3 : self.qpos_adr + 7].copy()

    def velocity(self, data: mujoco.MjData) -> np.ndarray:
        """(6,) linear (m/s, world) and angular (rad/s, local) velocity of the core."""
        return data.qvel[self.dof_adr : self.dof_adr + 6].copy()

    def pose9(self, data: mujoco.MjData) -> np.ndarray:
        return pose9(self.pos(data), self.quat(data))

    def set_pose(self, data: mujoco.MjData, pos, quat=(1.0, 0.0, 0.0, 0.0)) -> None:
        """Teleport the object (call mj_forward afterwards); zeroes its velocity and pad state."""
        data.qpos[self.qpos_adr : self.qpos_adr + 3] = pos
        data.qpos[self.qpos_adr + 3 : self.qpos_adr + 7] = quat
        data.qvel[self.dof_adr : self.dof_adr + 6] = 0.0
        data.qpos[self.pad_qpos] = 0.0
        data.qvel[self.pad_dof] = 0.0

    def compression(self, data: mujoco.MjData) -> np.ndarray:
        """(n_pads,) m, how far each pad is pressed in (>= 0)."""
        return -data.qpos[self.pad_qpos].copy()

    def set_core_mass(self, model: mujoco.MjModel, mass: float) -> None:
        """Set the core's mass (kg), scaling its inertia with it (e.g. water poured in)."""
        if mass <= 0:
            raise ObjectSpecError(f"object {self.name}: core mass must be > 0, got {mass}")
        model.body_mass[self.body] = mass
        model.body_inertia[self.body] = self.base_inertia * (mass / self.base_mass)


def hand_body_ids(model: mujoco.MjModel, spec: HandSpec) -> np.ndarray:
    """Bodies of the hand: the subtree of the deepest common ancestor of the hand's joints (the palm)."""
    chains = []
    for jname in spec.joint_names:
        body = int(model.jnt_bodyid[_id(model, mujoco.mjtObj.mjOBJ_JOINT, jname)])
        chain = []
        while body != 0:
            chain.append(body)
            body = int(model.body_parentid[body])
        chains.append(chain[::-1])  # root first
    common = 0
    for level in zip(*chains):
        if len(set(level)) != 1:
            break
        common = level[0]
    if common == 0:
        raise ObjectSpecError(f"hand {spec.name}: its joints share no body below the world")
    inside = np.zeros(model.nbody, bool)
    inside[common] = True
    for b in range(common + 1, model.nbody):  # MuJoCo orders bodies parent-before-child
        inside[b] = inside[model.body_parentid[b]]
    return np.flatnonzero(inside)


# --- a scene base for "a hand on a wrist, objects, maybe a table" ---------------
class SceneUnstableError(CatStudioError, FloatingPointError):
    """The simulation of a scene diverged or went unstable (a FloatingPointError for older catchers)."""


def check_stable(model: mujoco.MjModel, data: mujoco.MjData, scene: str, t: float) -> None:
    """Raise SceneUnstableError if the simulation of `scene` diverged (non-finite state) or went
    unstable: MuJoCo meets a non-finite or huge acceleration by resetting the whole state to the
    model's defaults and carrying on (a warning on stdout), so every object would jump back to
    where the model puts it and nothing measured after it would mean anything."""
    if not (np.all(np.isfinite(data.qpos)) and np.all(np.isfinite(data.qvel))):
        raise SceneUnstableError(f"scene {scene}: simulation diverged at t = {t:.3f} s")
    bad = data.warning[mujoco.mjtWarning.mjWARN_BADQACC]
    if bad.number > 0:
        dof = int(bad.lastinfo)
        body = model.body(int(model.dof_bodyid[dof])).name if 0 <= dof < model.nv else "?"
        raise SceneUnstableError(
            f"scene {scene}: simulation unstable at t = {t:.3f} s (huge acceleration at DOF {dof}, "
            f"body {body!r}; MuJoCo reset the state)"
        )


class HandObjectScene:
    """Mixin-style base of every task scene: one SimHand, a table, objects with deformation tracking.

    Subclasses (which also derive from `scenes.base.Scene`) set `hand_name` and
    call `_build(...)`, implement `_add_objects(mjspec) -> list[PlacedObject]`
    (what they add to the model; objects outside `PlacedObject`, such as a tool
    on the hand, return nothing), `_place(rng)` (this seed's start: object
    poses via `BoundObject.set_pose`, model changes, another `hand.reset` where
    the hand starts elsewhere), `_update()` (task bookkeeping after each control
    period) and may override `_finished()`. Class attributes: `table` (False:
    no table), `seed_salt` (mixed into the seed of `self.rng`, so that tasks
    draw unrelated streams), `wrist_start_pos` / `wrist_start_quat`.

    Privileged, sim-only (for the demonstrator and metrics, never for
    evaluation operators): `contact_force(name)` N, the largest hand contact
    force on an object during the last control period's final physics step.
    Visible (`observation()`): joint positions, wrist pose, object poses,
    permanent deformation (m), time.
    """

    hand_name = "leap"
    table = True
    seed_salt: tuple[int, ...] = ()
    wrist_start_pos = (0.0, -0.15, 0.3)
    wrist_start_quat = (1.0, 0.0, 0.0, 0.0)

    def _build(self, *, physics_hz: float = 600.0, noise: bool = True, source: str = "builtin") -> None:
        """Build the model: the hand from `source` (hands.models.SOURCES), the table, the lights and
        the subclass's objects; then the SimHand at `physics_hz` (Hz) with current noise or not."""
        from hands.models import build_hand_mjspec
        from hands.sim import SimHand
        from hands.spec import get_hand

        self.spec = get_hand(self.hand_name)
        self.source = source
        mjspec = build_hand_mjspec(self.spec, source)
        if self.table:
            add_table(mjspec)
        add_lights(mjspec)
        self.physics_hz = physics_hz
        placed = self._add_objects(mjspec)
        for body in (WRIST_BODY, WRIST_TARGET):
            mjspec.body(body).pos = list(self.wrist_start_pos)
            mjspec.body(body).quat = list(self.wrist_start_quat)
        self.hand = SimHand(self.spec, mjspec=mjspec, physics_hz=physics_hz, noise=noise)
        self.model, self.data = self.hand.model, self.hand.data
        self.objects = {p.name: BoundObject(self.model, p) for p in placed}
        self.hand_bodies = hand_body_ids(self.model, self.spec)
        self.table_geom = _id(self.model, mujoco.mjtObj.mjOBJ_GEOM, "table") if self.table else None
        self.deformation = {n: Deformation(b, self.hand_bodies) for n, b in self.objects.items()}
        self._force = {n: 0.0 for n in self.objects}
        # per-tick force reads in one pass: hand geoms, and each object's index for its geoms
        self._hand_geoms = np.isin(self.model.geom_bodyid, self.hand_bodies)
        self._object_of_geom = np.full(self.model.ngeom, -1)
        for i, b in enumerate(self.objects.values()):
            self._object_of_geom[np.isin(self.model.geom_bodyid, b.bodies)] = i
        self._object_geoms = {n: self._object_of_geom == i for i, n in enumerate(self.objects)}
        self._digit_geoms: tuple[np.ndarray, np.ndarray] | None = None
        self.seed = 0

    # subclass hooks
    def _add_objects(self, mjspec: mujoco.MjSpec) -> list[PlacedObject]:
        raise NotImplementedError

    def _place(self, rng: np.random.Generator) -> None:
        raise NotImplementedError

    def _update(self) -> None:
        """Task bookkeeping after each control period (read sim state here)."""

    def _finished(self) -> bool:
        return False

    # Scene API
    def reset(self, seed: int) -> None:
        self.seed = int(seed)
        # default_rng([seed]) draws the same stream as default_rng(seed): unsalted scenes kept theirs
        self.rng = np.random.default_rng([self.seed, *self.seed_salt])
        self.hand.reset(seed=self.seed)
        for d in self.deformation.values():
            d.reset(self.model)
        self._place(self.rng)
        mujoco.mj_forward(self.model, self.data)
        self._force = {n: 0.0 for n in self.objects}
        self.steps = 0

    def ground_truth(self) -> dict[str, dict[str, float | bool]]:
        """{object: {"force_n", "set_mm", "deformed", "peak_force_n", "deforming"}} from the deformation
        tracking (Scene.ground_truth); "deforming": the force now is above the object's yield force
        and its peak, so the permanent set grows this tick."""
        out = {}
        for name, d in self.deformation.items():
            force, yield_n = float(self._force[name]), d.spec.yield_force
            out[name] = {
                "force_n": force,
                "set_mm": 1e3 * d.set,
                "deformed": bool(d.deformed),
                "peak_force_n": float(d.peak_force),
                "deforming": bool(yield_n is not None and force > yield_n and force >= d.peak_force),
            }
        return out

    def step(self, cmd) -> np.ndarray:
        q_sent = self.hand.command(cmd.q_ref)
        self.hand.set_wrist_target(cmd.wrist_pos, cmd.wrist_quat)
        self.hand.step(1)
        forces = max_normal_force_per_group(
            self.model, self.data, self._hand_geoms, self._object_of_geom, len(self.objects)
        )
        for (name, d), force in zip(self.deformation.items(), forces.tolist()):
            self._force[name] = d.record(self.model, force)  # what d.update would read, all at once
        self.steps += 1
        self._update()
        return q_sent

    @property
    def time(self) -> float:
        """s since reset."""
        return self.steps * self.hand.dt

    @property
    def done(self) -> bool:
        return self.time >= self.time_limit - 1e-9 or self._finished()

    def contact_force(self, name: str) -> float:
        """Privileged: N, largest hand contact force on object `name` at the end of the last tick."""
        return self._force[name]

    def digit_forces(self, name: str) -> tuple[float, float]:
        """Privileged: N, largest contact force on object `name` from the non-thumb fingers and the thumb.

        Read from the current sim state (the end of the last tick); a finger's bodies are those of
        `SimHand.finger_bodies` (from the spec's joints, so any model source works).
        """
        if self._digit_geoms is None:
            groups = self.hand.finger_bodies()
            thumb = groups.pop("thumb")
            bodies = (np.concatenate(list(groups.values())), thumb)
            self._digit_geoms = tuple(np.isin(self.model.geom_bodyid, b) for b in bodies)
        obj = self._object_geoms[name]
        fingers, thumb = (max_contact_normal_force(self.model, self.data, g, obj) for g in self._digit_geoms)
        return fingers, thumb

    def in_hand(self, name: str, threshold: float = 0.02) -> bool:
        """Sim state: does the hand touch object `name` with more than `threshold` N?"""
        return self._force[name] > threshold

    def on_table(self, name: str) -> bool:
        """Sim state: does object `name` touch the table?"""
        if self.table_geom is None:
            raise ObjectSpecError(f"scene {self.name} has no table")
        b = self.objects[name]
        d = self.data
        for i in range(d.ncon):
            g1, g2 = d.contact.geom[i]
            if (g1 == self.table_geom and g2 in b.geoms) or (g2 == self.table_geom and g1 in b.geoms):
                return True
        return False

    def in_wrist_frame(self, name: str) -> np.ndarray:
        """(3,) m, object position in the wrist frame (for slip checks)."""
        pos, quat = self.hand.wrist_pose()
        return quat_to_mat(quat).T @ (self.objects[name].pos(self.data) - pos)

    def observation(self) -> dict:
        state = self.hand.read()
        pos, quat = self.hand.wrist_pose()
        obs = {"time": self.time, "hand_q": state.q, "wrist_pos": pos, "wrist_quat": quat}
        for name, b in self.objects.items():
            obs[f"{name}_pos"] = b.pos(self.data)
            obs[f"{name}_quat"] = b.quat(self.data)
        obs["deformation"] = np.array([d.set for d in self.deformation.values()])
        return obs

    def _check_finite(self) -> None:
        check_stable(self.model, self.data, self.name, self.time)
