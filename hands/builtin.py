"""The built-in MuJoCo models of the hands, built with `mujoco.MjSpec` from a kinematic table.

`build_builtin_mjspec(spec)` (reached through `hands.models.build_hand_mjspec(spec,
"builtin")`) returns an uncompiled `MjSpec` in which the hand hangs under a
free-floating `wrist` body. A mocap body `wrist_target` pulls the wrist through
a soft weld (`wrist_weld`), so whoever moves the target moves the hand and
contacts push back (hands.mjcf). The wrist body carries a gravity compensation
force equal to the whole hand's weight, so a standalone hand stays put when
nobody moves it; the finger links themselves feel gravity
and their servos hold it (as on the real hands).

Wrist frame (the `wrist` body, both hands, both sources), at the open pose q = 0:
- origin at the wrist, the back of the palm;
- fingers extend along +x, fingertips about 0.19 m (LEAP) / 0.21 m (Dex3)
  ahead of the wrist;
- the palm faces -z (palm normal along wrist -z): fingers close toward -z;
- +y points to the thumb side of a right hand (index at +y, ring at -y on
  LEAP); the left Dex3 is the mirror image (index at -y).
- LEAP's thumb sticks out along +y at q = 0 and swings under the palm
  (toward -z) as `thumb_cmc` grows; Dex3's thumb sticks out of the palm
  (along -z) and folds toward the fingertips (+x).

Scenes add their objects to the returned spec's worldbody, then compile.
Names: joints and position actuators are `spec.joint_names` in spec order,
fingertip sites `spec.fingertip_sites`; bodies `wrist`, `palm`,
`{finger}_link{k}` (k = 0 nearest the palm; the last one carries the site).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from hands.errors import HandError
from hands.mjcf import FINGER_FRICTION, PALM_BODY, add_servo_actuators, add_wrist, balance_wrist, configure
from hands.spec import HandSpec
from hands.visuals import add_builtin_visuals


@dataclass(frozen=True)
class Segment:
    """One rigid link of a finger, at the open pose, in the wrist frame.

    joints:    names of the hinges at the link's proximal end, applied in order
    axes:      (3,) hinge axis per joint, wrist frame (positive = spec's positive)
    direction: (3,) unit vector from the proximal joint to the next one
    length:    m, joint-to-joint (for the last link: joint to the skin at the tip)
    radius:    m, capsule radius
    mass:      kg
    """

    joints: tuple[str, ...]
    axes: tuple[tuple[float, float, float], ...]
    direction: tuple[float, float, float]
    length: float
    radius: float
    mass: float


@dataclass(frozen=True)
class FingerTable:
    name: str
    base: tuple[float, float, float]  # m, first joint in the wrist frame
    segments: tuple[Segment, ...]


@dataclass(frozen=True)
class HandTable:
    """Kinematics, masses and joint dynamics of one built-in hand."""

    palm_center: tuple[float, float, float]  # m, wrist frame
    palm_half: tuple[float, float, float]  # m, box half sizes
    palm_mass: float  # kg
    fingers: tuple[FingerTable, ...]
    damping: float  # N*m*s/rad, joint viscous friction
    frictionloss: float  # N*m, joint dry friction
    armature: float  # kg*m^2, reflected rotor inertia


_X, _Y, _Z = (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)
_NEG_X, _NEG_Z = (-1.0, 0.0, 0.0), (0.0, 0.0, -1.0)


def _leap_table() -> HandTable:
    # LEAP: proximal 0.05 m, medial 0.035 m, distal 0.03 m -> fingertip ~0.1 m
    # from the MCP; each link carries an XC330 (23 g) plus its bracket.
    fingers = []
    for finger, y in (("index", 0.045), ("middle", 0.0), ("ring", -0.045)):
        fingers.append(
            FingerTable(
                finger,
                (0.095, y, 0.0),
                (
                    Segment((f"{finger}_mcp_side", f"{finger}_mcp_fwd"), (_Z, _Y), _X, 0.050, 0.011, 0.050),
                    Segment((f"{finger}_pip",), (_Y,), _X, 0.035, 0.011, 0.035),
                    Segment((f"{finger}_dip",), (_Y,), _X, 0.030, 0.011, 0.016),
                ),
            )
        )
    # Thumb: sticks out along +y at q = 0; cmc swings it under the palm
    # (toward -z), axl rolls it about its own axis, mcp/ip curl it toward +x.
    fingers.append(
        FingerTable(
            "thumb",
            (0.035, 0.060, -0.015),
            (
                Segment(("thumb_cmc", "thumb_axl"), (_NEG_X, _Y), _Y, 0.020, 0.012, 0.045),
                Segment(("thumb_mcp",), (_NEG_Z,), _Y, 0.045, 0.011, 0.040),
                Segment(("thumb_ip",), (_NEG_Z,), _Y, 0.045, 0.011, 0.020),
            ),
        )
    )
    return HandTable(
        palm_center=(0.0475, 0.0, 0.0),
        palm_half=(0.0475, 0.060, 0.013),
        palm_mass=0.20,
        fingers=tuple(fingers),
        damping=0.01,
        frictionloss=0.003,  # ~9 mA of the 550 mA range
        armature=0.001,
    )


def _dex3_right_table() -> HandTable:
    # Geometry after Menagerie's right Dex3-1 (g1_with_hands.xml), re-expressed
    # in the wrist frame (Menagerie x -> +x, y -> -z, z -> +y).
    fingers = [
        FingerTable(
            "thumb",
            (0.067, 0.0, 0.003),
            (
                Segment(("thumb_0",), (_NEG_Z,), _NEG_Z, 0.0193, 0.012, 0.086),
                Segment(("thumb_1",), (_Y,), _NEG_Z, 0.0458, 0.011, 0.059),
                Segment(("thumb_2",), (_Y,), _NEG_Z, 0.050, 0.010, 0.020),
            ),
        )
    ]
    for finger, y in (("middle", -0.0285), ("index", 0.0285)):
        fingers.append(
            FingerTable(
                finger,
                (0.1192, y, 0.0046),
                (
                    Segment((f"{finger}_0",), (_Y,), _X, 0.0458, 0.011, 0.059),
                    Segment((f"{finger}_1",), (_Y,), _X, 0.050, 0.010, 0.020),
                ),
            )
        )
    return HandTable(
        palm_center=(0.065, 0.0, 0.0),
        palm_half=(0.055, 0.045, 0.012),
        palm_mass=0.35,
        fingers=tuple(fingers),
        damping=0.02,
        frictionloss=0.01,
        armature=0.003,  # small finger motors; Menagerie's 0.01 is its G1-wide default
    )


def _mirror(table: HandTable, flip: set[str]) -> HandTable:
    """Mirror a right-hand table across the wrist's xz plane (y -> -y).

    Hinge axes are pseudo-vectors: a mirrored hinge has axis (-ax, ay, -az).
    Joints in `flip` are then negated so their angles follow the left hand's
    sign convention (Dex3's left ranges are the right's negated).
    """

    def m(v):
        return (v[0], -v[1], v[2])

    fingers = []
    for f in table.fingers:
        segs = []
        for s in f.segments:
            axes = []
            for name, a in zip(s.joints, s.axes):
                sign = -1.0 if name in flip else 1.0
                axes.append((-a[0] * sign, a[1] * sign, -a[2] * sign))
            segs.append(Segment(s.joints, tuple(axes), m(s.direction), s.length, s.radius, s.mass))
        fingers.append(FingerTable(f.name, m(f.base), tuple(segs)))
    return HandTable(
        m(table.palm_center),
        table.palm_half,
        table.palm_mass,
        tuple(fingers),
        table.damping,
        table.frictionloss,
        table.armature,
    )


def builtin_table(spec: HandSpec) -> HandTable:
    """The kinematic table of `spec`'s built-in model."""
    if spec.name == "leap":
        return _leap_table()
    if spec.name == "dex3_right":
        return _dex3_right_table()
    if spec.name == "dex3_left":
        return _mirror(_dex3_right_table(), flip=set(spec.joint_names[1:]))
    raise HandError(f"no built-in model for hand {spec.name!r}; available: leap, dex3_left, dex3_right")


def _add_finger(mjspec, palm, finger: FingerTable, spec: HandSpec, table: HandTable, site: str) -> list:
    parent, pos, bodies = palm, np.asarray(finger.base), []
    n_seg = len(finger.segments)
    for k, seg in enumerate(finger.segments):
        body = parent.add_body(name=f"{finger.name}_link{k}", pos=pos.tolist())
        for name, axis in zip(seg.joints, seg.axes):
            i = spec.joint_index(name)
            body.add_joint(
                name=name,
                type=mujoco.mjtJoint.mjJNT_HINGE,
                axis=list(axis),
                range=[spec.lower[i], spec.upper[i]],
                limited=mujoco.mjtLimited.mjLIMITED_TRUE,
                damping=table.damping,
                frictionloss=table.frictionloss,
                armature=table.armature,
            )
        d = np.asarray(seg.direction, dtype=float)
        last = k == n_seg - 1
        # the last capsule ends one radius short so its skin ends at `length`
        end = d * (seg.length - seg.radius if last else seg.length)
        body.add_geom(
            name=f"{finger.name}_link{k}_geom",
            type=mujoco.mjtGeom.mjGEOM_CAPSULE,
            fromto=[0, 0, 0, *end.tolist()],
            size=[seg.radius, 0, 0],
            mass=seg.mass,
            friction=list(FINGER_FRICTION),
            condim=4,
            rgba=[0.15, 0.15, 0.17, 1],
        )
        if last:
            # centre of the rounded tip, one radius inside the skin
            body.add_site(name=site, pos=end.tolist(), size=[0.004, 0, 0], rgba=[1, 0.3, 0.1, 1])
        bodies.append(body)
        parent, pos = body, d * seg.length
    return bodies


def build_builtin_mjspec(spec: HandSpec) -> mujoco.MjSpec:
    table = builtin_table(spec)
    mjspec = mujoco.MjSpec()
    mjspec.modelname = f"{spec.name}_builtin"
    configure(mjspec)
    wrist = add_wrist(mjspec)
    palm = wrist.add_body(name=PALM_BODY)
    palm.add_geom(
        name="palm_geom",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        pos=list(table.palm_center),
        size=list(table.palm_half),
        mass=table.palm_mass,
        friction=list(FINGER_FRICTION),
        condim=4,
        rgba=[0.25, 0.25, 0.28, 1],
    )
    tables = {f.name: f for f in table.fingers}
    for (finger, _), site in zip(spec.fingers, spec.fingertip_sites):
        bodies = _add_finger(mjspec, palm, tables[finger], spec, table, site)
        # the second link of a finger overlaps the palm edge at its joint
        for body in bodies[1:2]:
            mjspec.add_exclude(bodyname1=PALM_BODY, bodyname2=body.name)
    add_builtin_visuals(mjspec, table, spec)  # drawing only: no contacts, no mass (hands.visuals)
    add_servo_actuators(mjspec, spec)
    balance_wrist(mjspec)
    return mjspec
