"""What the built-in hands look like: visual-only geoms over their primitive collision shapes.

The built-in models collide with one box (the palm) and one capsule per finger link
(hands.builtin). `add_builtin_visuals` adds, per body, geoms that only draw, so the hand reads
as a hand in the studio and in MuJoCo's viewer:
- the palm: a block with rounded edges (a mesh, the collision box's exact extents) and a light
  cushion on its palm side (-z in the wrist frame);
- each link: a dark capsule where the collision capsule is, and a knuckle (a short cylinder
  along the hinge) at its joint;
- each fingertip: a light rubber cap over the last link's far half, and a pad on the side the
  finger closes toward.

Physics is untouched: every added geom has contype = conaffinity = 0 (no contact) and
density 0 (no mass, no inertia), and sits in `VISUAL_GROUP`, which the studio's view takes
for "draw these instead of the body's colliding geoms" (app/ui_scene.py `drawn_geoms`).
"""

from __future__ import annotations

import mujoco
import numpy as np
import trimesh

VISUAL_GROUP = 2  # MuJoCo's visual group, as in Menagerie (collision geoms sit in 0 or 3)
SHELL_RGBA = (0.13, 0.13, 0.15, 1.0)  # links: the dark printed shell of the servos' brackets
PALM_RGBA = (0.2, 0.2, 0.23, 1.0)
JOINT_RGBA = (0.05, 0.05, 0.06, 1.0)
SKIN_RGBA = (0.55, 0.56, 0.58, 1.0)  # fingertip caps, pads, palm cushion: grey rubber (a white cup shows)
PALM_EDGE = 0.008  # m, radius of the palm block's rounded edges


def rounded_box(half, radius: float) -> trimesh.Trimesh:
    """A box of half sizes `half` (3,) m whose edges and corners are rounded by `radius` m
    (the convex hull of eight spheres inset by `radius`, so its extents are the box's)."""
    half = np.asarray(half, dtype=float)
    radius = float(min(radius, *(0.999 * half)))
    ball = trimesh.creation.icosphere(subdivisions=2, radius=radius)
    corners = [s * (half - radius) for s in np.array(np.meshgrid(*[[-1, 1]] * 3)).reshape(3, -1).T]
    return trimesh.convex.convex_hull(np.concatenate([ball.vertices + c for c in corners]))


def _visual(body: mujoco.MjsBody, name: str, rgba, **kwargs) -> None:
    body.add_geom(
        name=name,
        group=VISUAL_GROUP,
        contype=0,
        conaffinity=0,
        density=0.0,
        rgba=list(rgba),
        **kwargs,
    )


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


def _z_to(axis: np.ndarray) -> np.ndarray:
    """wxyz quaternion turning +z onto unit `axis` (3,)."""
    quat = np.zeros(4)
    mujoco.mju_quatZ2Vec(quat, np.asarray(axis, dtype=float))
    return quat


def _add_palm(mjspec: mujoco.MjSpec, palm: mujoco.MjsBody, center, half) -> None:
    mesh = rounded_box(half, PALM_EDGE)
    mjspec.add_mesh(
        name="palm_shell",
        uservert=np.asarray(mesh.vertices, dtype=float).reshape(-1).tolist(),
        userface=np.asarray(mesh.faces, dtype=int).reshape(-1).tolist(),
    )
    _visual(palm, "palm_shell", PALM_RGBA, type=mujoco.mjtGeom.mjGEOM_MESH, meshname="palm_shell",
            pos=list(center))  # fmt: skip
    c, h = np.asarray(center, dtype=float), np.asarray(half, dtype=float)
    cushion = [0.8 * h[0], 0.8 * h[1], 0.0025]
    _visual(palm, "palm_cushion", SKIN_RGBA, type=mujoco.mjtGeom.mjGEOM_ELLIPSOID, size=cushion,
            pos=[c[0], c[1], c[2] - h[2] + 0.0015])  # fmt: skip


def _add_link(body: mujoco.MjsBody, name: str, seg, end: np.ndarray, pad_normal: np.ndarray | None):
    """Visuals of one finger link: `end` (3,) m is its collision capsule's far centre, body frame;
    `pad_normal` (3,) the unit direction the fingertip closes toward (None: not a fingertip)."""
    r = seg.radius
    axis = _unit(seg.axes[-1])
    _visual(body, f"{name}_knuckle", JOINT_RGBA, type=mujoco.mjtGeom.mjGEOM_CYLINDER,
            size=[1.08 * r, 0.9 * r, 0], pos=[0, 0, 0], quat=_z_to(axis).tolist())  # fmt: skip
    if pad_normal is None:
        _visual(body, f"{name}_shell", SHELL_RGBA, type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                size=[r, 0, 0], fromto=[0, 0, 0, *end.tolist()])  # fmt: skip
        return
    mid = 0.45 * end
    _visual(body, f"{name}_shell", SHELL_RGBA, type=mujoco.mjtGeom.mjGEOM_CAPSULE,
            size=[r, 0, 0], fromto=[0, 0, 0, *mid.tolist()])  # fmt: skip
    _visual(body, f"{name}_cap", SKIN_RGBA, type=mujoco.mjtGeom.mjGEOM_CAPSULE,
            size=[1.02 * r, 0, 0], fromto=[*mid.tolist(), *end.tolist()])  # fmt: skip
    d = _unit(end)
    side = np.cross(pad_normal, d)
    # the pad: a flattened ellipsoid along the link, proud of the skin by 0.05 r on the pad side
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.stack([d, side, pad_normal], axis=1).reshape(-1))
    _visual(body, f"{name}_pad", SKIN_RGBA, type=mujoco.mjtGeom.mjGEOM_ELLIPSOID,
            size=[0.9 * r, 0.8 * r, 0.35 * r], pos=(end - 0.6 * r * d + 0.7 * r * pad_normal).tolist(),
            quat=quat.tolist())  # fmt: skip


def add_builtin_visuals(mjspec: mujoco.MjSpec, table, spec) -> None:
    """Add the visual-only geoms to a built-in model `mjspec` built from `table` (hands.builtin's
    HandTable) for `spec`; bodies are found by the names hands.builtin gives them."""
    from hands.mjcf import PALM_BODY

    _add_palm(mjspec, mjspec.body(PALM_BODY), table.palm_center, table.palm_half)
    fingers = {f.name: f for f in table.fingers}
    for finger, joints in spec.fingers:
        segments = fingers[finger].segments
        last_joint = joints[-1]
        closing = np.sign(spec.closed_pose[last_joint] - spec.open_pose[last_joint]) or 1.0
        for k, seg in enumerate(segments):
            name = f"{finger}_link{k}"
            d = np.asarray(seg.direction, dtype=float)
            last = k == len(segments) - 1
            end = d * (seg.length - seg.radius if last else seg.length)
            pad = closing * _unit(np.cross(seg.axes[-1], d)) if last else None
            _add_link(mjspec.body(name), name, seg, end, pad)
