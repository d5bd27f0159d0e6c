"""MuJoCo models of the hands, built with `mujoco.MjSpec` from a kinematic table.

`build_hand_mjspec(spec, source)` returns an uncompiled `MjSpec` in which the
hand hangs under a free-floating `wrist` body. A mocap body `wrist_target`
pulls the wrist through a soft weld (`wrist_weld`), so whoever moves the
target moves the hand and contacts push back. The wrist body carries a
gravity compensation force equal to the whole hand's weight, so a standalone
hand stays put when nobody moves it; the finger links themselves feel gravity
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
from hands.spec import HandSpec

WRIST_BODY = "wrist"
WRIST_JOINT = "wrist_free"
WRIST_TARGET = "wrist_target"
WRIST_WELD = "wrist_weld"
PALM_BODY = "palm"
DEFAULT_WRIST_POS = (0.0, 0.0, 0.3)  # m, world frame

# Weld softness: time constant 20 ms, critically damped. Stiff enough that the
# hand tracks the target, soft enough that a table pushes back without blowups.
WELD_SOLREF = (0.02, 1.0)
FINGER_FRICTION = (1.0, 0.005, 0.0001)  # sliding, torsional, rolling: rubbery pads
SOURCES = ("builtin", "menagerie")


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


def add_wrist(mjspec: mujoco.MjSpec, pos=DEFAULT_WRIST_POS) -> mujoco.MjsBody:
    """Add the mocap `wrist_target`, the free `wrist` body and their weld; returns the wrist body.

    The wrist's gravity compensation is set by `balance_wrist` once the hand
    hangs under it.
    """
    mjspec.worldbody.add_body(name=WRIST_TARGET, pos=list(pos), mocap=True)
    wrist = mjspec.worldbody.add_body(name=WRIST_BODY, pos=list(pos))
    wrist.add_freejoint(name=WRIST_JOINT)
    wrist.explicitinertial = True
    wrist.mass = 0.05  # the flange; the hand's own links carry the rest
    wrist.inertia = [1e-5, 1e-5, 1e-5]
    eq = mjspec.add_equality(
        name=WRIST_WELD,
        type=mujoco.mjtEq.mjEQ_WELD,
        objtype=mujoco.mjtObj.mjOBJ_BODY,
        name1=WRIST_BODY,
        name2=WRIST_TARGET,
    )
    # anchor 0, relative pose identity, torquescale 1: wrist pose = target pose.
    eq.data = [0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 1, 0]
    eq.solref = list(WELD_SOLREF)
    return wrist


def balance_wrist(mjspec: mujoco.MjSpec) -> None:
    """Make the wrist body's gravity compensation carry the whole hand.

    Compiles a copy once to find the hand's mass and centre of mass at the
    open pose, then puts the wrist's inertial frame there with
    gravcomp = total / wrist mass (MuJoCo allows gravcomp > 1).
    """
    model = mjspec.copy().compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    wrist_id = model.body(WRIST_BODY).id
    total = float(model.body_subtreemass[wrist_id])
    com_world = data.subtree_com[wrist_id]
    # wrist frame = world frame at qpos0 up to translation (its quat is identity)
    com_local = com_world - data.xpos[wrist_id]
    wrist = mjspec.body(WRIST_BODY)
    wrist.ipos = com_local.tolist()
    wrist.gravcomp = total / wrist.mass


def _configure(mjspec: mujoco.MjSpec) -> None:
    mjspec.compiler.degree = False  # all angles here are rad
    opt = mjspec.option
    opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    opt.impratio = 10.0  # stiffer friction: grasped objects do not creep out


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


def _build_builtin(spec: HandSpec) -> mujoco.MjSpec:
    table = builtin_table(spec)
    mjspec = mujoco.MjSpec()
    mjspec.modelname = f"{spec.name}_builtin"
    _configure(mjspec)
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
    add_servo_actuators(mjspec, spec)
    balance_wrist(mjspec)
    return mjspec


def add_servo_actuators(mjspec: mujoco.MjSpec, spec: HandSpec) -> None:
    """One position actuator per spec joint, in spec order, named like the joint.

    The servo's position loop as seen at the joint: kp and kd from the spec,
    targets limited to the joint range, effort clipped at the torque limit.
    """
    for i, name in enumerate(spec.joint_names):
        act = mjspec.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=spec.kp[i], kv=spec.kd[i])
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.ctrlrange = [spec.lower[i], spec.upper[i]]
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.forcerange = [-spec.torque_limit[i], spec.torque_limit[i]]


def build_hand_mjspec(spec: HandSpec, source: str = "builtin") -> mujoco.MjSpec:
    """The hand `spec` under a mocap-driven wrist, as an uncompiled `MjSpec`.

    source: "builtin" (this project's model, no download) or "menagerie"
    (the official model via the `mujoco_menagerie` package, see hands.menagerie).
    """
    if source == "builtin":
        return _build_builtin(spec)
    if source == "menagerie":
        from hands.menagerie import build_menagerie_mjspec

        return build_menagerie_mjspec(spec)
    raise HandError(f"unknown model source {source!r}; available: {', '.join(SOURCES)}")
