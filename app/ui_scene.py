"""The studio's 3D view: MuJoCo geoms -> trimesh meshes in viser, once; then body poses in batches.

Three copies of the hand are drawn: the simulated one (solid, with the scene's objects and
static geoms such as the table), a translucent ghost at the operator's command `q_cmd` and a
second ghost at the target sent (the CRP) while a CRP mode runs. A marker on each fingertip
of the simulated (or measured) hand turns from grey to red with how hard that finger presses
(contact force in sim, motor current on a real hand; `set_tip_colors`). Poses
come from forward kinematics on a private `MjData` filled from a snapshot of
the loop's state, so the UI thread never touches the simulation's data.

What is drawn of a body (`drawn_geoms`): its geoms in MuJoCo's visible groups 0-2 with some
opacity, in their material's colour where they have one (`geom_rgba`). A body that has
visual-only geoms (no contact, group 1 or 2: Menagerie's meshes, the built-in hands' shells from
hands.visuals) shows those instead of its colliding primitives, which only stand in for them in
the physics; colliding meshes (LEAP's rubber fingertips) are drawn either way. Shadows: the hand
and the objects cast them, the table and the hand receive them, the objects do not (so the hand
above an object never darkens it). A table (a world box named `table`) gets legs and the floor
grid goes under them.

That scratch `MjData` is shared by viser's callback threads (a fingertip drag
asks where the tips are) and the refresh thread (drawing the ghosts), so every
use of it runs under one lock, and callers only get copies: `site_positions`,
`body_pose`, `body_frame`, `hand_center` (each runs its own FK of the pose it
is given, so a drag never reads a ghost's pose).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import mujoco
import numpy as np
import trimesh

from app.feel import IDLE_RGB, press_rgb

GT = mujoco.mjtGeom
GHOST_CMD_RGB = (80, 160, 255)
GHOST_CRP_RGB = (255, 140, 40)
VISUAL_GROUPS = (1, 2)  # groups of visual-only geoms (MuJoCo's and Menagerie's conventions)
MAX_DRAWN_GROUP = 2  # MuJoCo's viewer shows groups 0-2 by default; Menagerie hides collision in 3
DEFAULT_GEOM_RGBA = (0.5, 0.5, 0.5, 1.0)  # MuJoCo's: a geom with this rgba takes its material's
TABLE_GEOM = "table"  # scenes.scene_utils.add_table
TABLE_LEG_HEIGHT = 0.7  # m, drawn only


@dataclass(frozen=True)
class SimSnapshot:
    """What the loop copies each tick for the view (cheap: a few small arrays).

    qpos (nq,), mocap_pos (nmocap, 3), mocap_quat (nmocap, 4): the sim state;
    q_cmd, q_ref (n,) rad: operator command and target sent; crp_active: a CRP mode ran.
    """

    qpos: np.ndarray
    mocap_pos: np.ndarray
    mocap_quat: np.ndarray
    q_cmd: np.ndarray
    q_ref: np.ndarray
    crp_active: bool


def geom_mesh(model: mujoco.MjModel, g: int, hull: bool = False) -> trimesh.Trimesh | None:
    """Geom `g` as a mesh in its own frame, or None for types not drawn (planes, height fields).

    hull: a mesh geom as its convex hull (the translucent ghosts: Menagerie's LEAP meshes hold
    some 200k vertices, three copies of them are more than a software-rendered page draws)."""
    t, size = model.geom_type[g], model.geom_size[g]
    if t == GT.mjGEOM_BOX:
        return trimesh.creation.box(extents=2 * size)
    if t == GT.mjGEOM_SPHERE:
        return trimesh.creation.icosphere(subdivisions=2, radius=size[0])
    if t == GT.mjGEOM_CAPSULE:
        return trimesh.creation.capsule(height=2 * size[1], radius=size[0], count=[12, 12])
    if t == GT.mjGEOM_CYLINDER:
        return trimesh.creation.cylinder(radius=size[0], height=2 * size[1], sections=16)
    if t == GT.mjGEOM_ELLIPSOID:
        mesh = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
        mesh.apply_scale(size)
        return mesh
    if t == GT.mjGEOM_MESH:
        mid = model.geom_dataid[g]
        v0, nv = model.mesh_vertadr[mid], model.mesh_vertnum[mid]
        f0, nf = model.mesh_faceadr[mid], model.mesh_facenum[mid]
        mesh = trimesh.Trimesh(model.mesh_vert[v0 : v0 + nv].copy(), model.mesh_face[f0 : f0 + nf].copy())
        return mesh.convex_hull if hull else mesh
    return None


def geom_rgba(model: mujoco.MjModel, g: int) -> np.ndarray:
    """(4,) the colour MuJoCo draws geom `g` in: its own rgba, or its material's where it has a
    material and left rgba at MuJoCo's default (Menagerie's geoms colour through materials)."""
    mat = int(model.geom_matid[g])
    if mat >= 0 and np.allclose(model.geom_rgba[g], DEFAULT_GEOM_RGBA):
        return model.mat_rgba[mat].copy()
    return model.geom_rgba[g].copy()


def is_visual_only(model: mujoco.MjModel, g: int) -> bool:
    """True for a geom that only draws: no contact bits, in a visual group."""
    return (
        not model.geom_contype[g]
        and not model.geom_conaffinity[g]
        and int(model.geom_group[g]) in VISUAL_GROUPS
    )


def drawn_geoms(model: mujoco.MjModel, body: int) -> list[int]:
    """The geoms of `body` the view draws (see the module docstring)."""
    geoms = [
        g
        for g in range(model.ngeom)
        if model.geom_bodyid[g] == body
        and model.geom_group[g] <= MAX_DRAWN_GROUP
        and geom_rgba(model, g)[3] > 0
    ]
    if not any(is_visual_only(model, g) for g in geoms):
        return geoms
    return [g for g in geoms if is_visual_only(model, g) or model.geom_type[g] == GT.mjGEOM_MESH]


def object_bodies(model: mujoco.MjModel, hand: set[int]) -> list[int]:
    """Bodies that are neither the world nor the hand's and draw something: the scene's objects."""
    return [b for b in range(1, model.nbody) if b not in hand and drawn_geoms(model, b)]


def hand_bodies(model: mujoco.MjModel, qpos_idx: np.ndarray) -> set[int]:
    """Bodies of the tree that carries the hand's joints (shares their root body)."""
    joint_of_qpos = {int(model.jnt_qposadr[j]): j for j in range(model.njnt)}
    roots = {int(model.body_rootid[model.jnt_bodyid[joint_of_qpos[int(a)]]]) for a in qpos_idx}
    return {b for b in range(1, model.nbody) if int(model.body_rootid[b]) in roots}


class SceneView:
    """Owns the viser scene nodes of the sim and its two ghosts.

    model:    the sim's MjModel (read only);
    qpos_idx: (n,) qpos addresses of the hand's joints in spec order.
    """

    def __init__(self, server, model: mujoco.MjModel, qpos_idx: np.ndarray):
        self.server = server
        self.model = model
        self._data = mujoco.MjData(model)  # scratch FK state: only under self._lock
        self._lock = threading.Lock()
        self.qpos_idx = np.asarray(qpos_idx)
        self.hand = sorted(hand_bodies(model, self.qpos_idx))
        self.objects = object_bodies(model, set(self.hand))
        floor = self._add_table_legs()
        server.scene.add_grid(
            "/ground", width=2.0, height=2.0, cell_size=0.05, position=(0.0, 0.0, floor), shadow_opacity=0.2
        )
        server.scene.configure_default_lights(enabled=True, cast_shadow=True)
        self.frames = self._add_copy("/sim", range(model.nbody), opacity=None, rgb=None)
        self.ghost_cmd = self._add_copy("/ghost_cmd", self.hand, opacity=0.25, rgb=GHOST_CMD_RGB)
        self.ghost_crp = self._add_copy("/ghost_crp", self.hand, opacity=0.3, rgb=GHOST_CRP_RGB)
        self.updates = 0
        self.tip_sites: np.ndarray | None = None
        self.tip_markers: list = []
        self.tip_rgb: list[tuple[int, int, int]] = []

    def add_tip_markers(self, sites, radius: float = 0.011) -> None:
        """A sphere on each of `sites` (ids, one per finger), drawn over the hand (no depth test)."""
        self.tip_sites = np.asarray(sites)
        for i in range(len(self.tip_sites)):
            self.tip_markers.append(
                self.server.scene.add_icosphere(
                    f"/tips/tip{i}",
                    radius=radius,
                    color=IDLE_RGB,
                    subdivisions=2,
                    opacity=0.85,
                    cast_shadow=False,
                )
            )
            self.tip_rgb.append(IDLE_RGB)

    def set_tip_colors(self, levels) -> None:
        """levels (n_fingers,) 0..1: colour each marker; only changed colours are sent."""
        for i, (marker, level) in enumerate(zip(self.tip_markers, levels)):
            rgb = press_rgb(float(level), 1.0)
            if rgb != self.tip_rgb[i]:
                marker.color = rgb
                self.tip_rgb[i] = rgb

    def _add_table_legs(self) -> float:
        """Four legs under the scene's table (drawn only); returns the floor's z, m (0: no table)."""
        g = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, TABLE_GEOM)
        if g < 0 or self.model.geom_bodyid[g] != 0 or self.model.geom_type[g] != GT.mjGEOM_BOX:
            return 0.0
        half, center = self.model.geom_size[g], self.model.geom_pos[g]
        bottom = float(center[2] - half[2])
        leg = np.array([0.025, 0.025, TABLE_LEG_HEIGHT / 2])
        rgb = tuple(int(c) for c in 0.8 * 255 * geom_rgba(self.model, g)[:3])
        for i, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))):
            pos = center + np.array([sx * (half[0] - 0.05), sy * (half[1] - 0.05), 0.0])
            pos[2] = bottom - leg[2]
            self.server.scene.add_box(
                f"/table_legs/leg{i}", color=rgb, dimensions=2 * leg, position=pos, receive_shadow=True
            )
        return bottom - TABLE_LEG_HEIGHT

    def _add_copy(self, root: str, bodies, opacity, rgb) -> dict[int, object]:
        m = self.model
        frames = {}
        for b in bodies:
            geoms = drawn_geoms(m, b)
            meshes = [(g, geom_mesh(m, g, hull=opacity is not None)) for g in geoms]
            meshes = [(g, mesh) for g, mesh in meshes if mesh is not None]
            if not meshes:
                continue
            name = m.body(b).name or f"body{b}"
            frame = self.server.scene.add_frame(f"{root}/{name}", show_axes=False)
            solid = opacity is None
            for g, mesh in meshes:
                rgba = geom_rgba(m, g)
                color = tuple(int(c) for c in (np.asarray(rgb) if rgb else 255 * rgba[:3]))
                alpha = float(rgba[3])
                self.server.scene.add_mesh_simple(
                    f"{root}/{name}/g{g}",
                    vertices=np.asarray(mesh.vertices, dtype=np.float32),
                    faces=np.asarray(mesh.faces, dtype=np.uint32),
                    color=color,
                    opacity=opacity if opacity is not None else (alpha if alpha < 1 else None),
                    position=m.geom_pos[g],
                    wxyz=m.geom_quat[g],
                    cast_shadow=solid and b != 0,  # b 0: the world's static geoms (the table)
                    receive_shadow=solid and b not in self.objects,
                )
            frames[b] = frame
        return frames

    # --- forward kinematics of a given pose (copies out, under the lock) ----------------------------
    def _fk(self, snap: SimSnapshot, q: np.ndarray | None) -> mujoco.MjData:
        """FK of the snapshot with the hand at `q` (None: as in the snapshot). Hold self._lock."""
        d = self._data
        d.qpos[:] = snap.qpos
        d.mocap_pos[:] = snap.mocap_pos
        d.mocap_quat[:] = snap.mocap_quat
        if q is not None:
            d.qpos[self.qpos_idx] = q
        mujoco.mj_kinematics(self.model, d)
        return d

    def site_positions(self, snap: SimSnapshot, sites, q: np.ndarray | None = None) -> np.ndarray:
        """(len(sites), 3) m, world positions of `sites` (ids) with the hand at `q` (None: snapshot)."""
        with self._lock:
            return self._fk(snap, q).site_xpos[np.asarray(sites)].copy()

    def body_pose(self, snap: SimSnapshot, body: int, q: np.ndarray | None = None):
        """World pose of `body`: (pos (3,) m, quat (4,) wxyz), hand at `q` (None: snapshot)."""
        with self._lock:
            d = self._fk(snap, q)
            return d.xpos[body].copy(), d.xquat[body].copy()

    def body_frame(self, snap: SimSnapshot, body: int, q: np.ndarray | None = None):
        """World frame of `body`: (origin (3,) m, rotation (3, 3), columns = body axes in world)."""
        with self._lock:
            d = self._fk(snap, q)
            return d.xpos[body].copy(), d.xmat[body].reshape(3, 3).copy()

    def hand_center(self, snap: SimSnapshot) -> np.ndarray:
        """(3,) m, mean world position of the hand's bodies in the snapshot."""
        with self._lock:
            return self._fk(snap, None).xpos[self.hand].mean(axis=0)

    def focus(self, snap: SimSnapshot) -> tuple[np.ndarray, np.ndarray | None]:
        """(hand centre (3,), objects' centre (3,) or None without objects) m, world, in the snapshot."""
        with self._lock:
            d = self._fk(snap, None)
            hand = d.xpos[self.hand].mean(axis=0)
            return hand, (d.xpos[self.objects].mean(axis=0) if self.objects else None)

    def _poses(self, snap: SimSnapshot, q: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        d = self._fk(snap, q)
        return d.xpos.copy(), d.xquat.copy()

    @staticmethod
    def _place(frames: dict, poses: tuple[np.ndarray, np.ndarray]) -> None:
        xpos, xquat = poses
        for b, frame in frames.items():
            frame.position = xpos[b]
            frame.wxyz = xquat[b]

    def update(self, snap: SimSnapshot) -> None:
        """Move every node to the snapshot's poses in one atomic batch."""
        with self._lock:  # FK first, then the scene nodes: never viser's lock inside ours
            cmd, crp, sim = (
                self._poses(snap, snap.q_cmd),
                self._poses(snap, snap.q_ref),
                self._poses(snap, None),
            )
            tips = None if self.tip_sites is None else self._data.site_xpos[self.tip_sites].copy()
        with self.server.atomic():
            if tips is not None:
                for marker, pos in zip(self.tip_markers, tips):
                    marker.position = pos
            self._place(self.ghost_cmd, cmd)
            self._place(self.ghost_crp, crp)
            self._place(self.frames, sim)
            for frame in self.ghost_crp.values():
                frame.visible = snap.crp_active
        self.updates += 1
