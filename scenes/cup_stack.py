"""`cup_stack` (LEAP): foam cups; pick each and stack it on the previous one.

Layout: the base cup stands on a coaster (a low, narrow stand) at the origin; the
other cups stand on thin posts in a row along world y (the posts, like the grasp
scene's pedestals, let the LEAP thumb, which hangs ~12.5 cm under the wrist, clear the
table). The operator moves the 6-DoF wrist and the hand: pick a cup, lift it above the
stack, lower it onto the top cup, open, retreat, next cup.

Four cups by default, as in the paper (`n_cups`, 2..4). A tower of solid foam-cup cylinders
is top-heavy and springy, so the demonstrator sets each cup down over the middle of the seen
top cup and the base (aiming at the top alone let each release's small drag add up into a
lean) and opens its hand slowly (3 s); over 40 seeds it completes four cups in 37 (three cups:
20 of 20). `n_cups` is in the metrics.

Everything in `metrics()` comes from simulation state:
  n_stacked:        cups in the tower on the coaster (the base counts), each resting
                    within XY_TOL of the base axis at its level and not touched by the hand
  success:          n_stacked == n_cups
  time_s:           first time the tower was complete and released, else the time at the end
  n_deformed:       cups with a permanent set (scenes.contacts.Deformation); `deformed`: any
  n_grasp_failures: transports that ended in a drop (a lifted cup lost the hand away from the
                    stack) or a slip: the cup slid > SLIP_TOL along its axis through the hand
                    links that held it at pickup (`grip_shift`). A cup that only pivots
                    about the grip or turns about its own axis has not slipped;
                    `grasp_failure`: any
Done at success (after SETTLE s) or at `time_limit`.
"""

from __future__ import annotations

import mujoco
import numpy as np

from hands.errors import CatStudioError
from scenes.base import Scene
from scenes.grasp import (
    CUP_SHIFT,
    DigitForceClosure,
    StallClosure,
    digit_synergy,
    pedestal_height,
    pick_phases,
    top_grasp_wrist,
)
from scenes.objects import get_object
from scenes.operators import Phase, PhaseOperator, Synergy
from scenes.scene_utils import (
    HandObjectScene,
    PlacedObject,
    add_object,
    quat_from_axis_angle,
    quat_mul,
    quat_to_mat,
    yaw_quat,
)

N_CUPS = 4  # default tower height, the paper's
CUP = "foam_cup"
ROW_Y = (0.0, 0.13, 0.26, -0.13)  # m, world y of the cups' start positions (base first)
POST_RADIUS = 0.015  # m, the other cups' posts
COASTER_RADIUS = 0.03  # m, the base cup's stand (narrower than the cup: the thumb clears it)
XY_TOL = 0.02  # m, a stacked cup's axis within this of the base's axis
Z_TOL = 0.012  # m, and its centre within this of its level
SLIP_TOL = 0.015  # m
LIFTED = 0.02  # m above its start: the cup is in transport
SETTLE = 0.5  # s the complete tower must stand released before `done`
TOUCH_GRACE = 0.2  # s


class CupStackError(CatStudioError, ValueError):
    """Bad cup_stack configuration."""


class CupStackScene(HandObjectScene, Scene):
    """`n_cups` foam cups; stack each on the previous one, on the base cup. `source`: where the LEAP
    model comes from ("builtin" or "menagerie", hands.models)."""

    name = "cup_stack"
    hand_name = "leap"
    time_limit = 60.0
    object_name = CUP

    def __init__(
        self, physics_hz: float = 600.0, noise: bool = True, n_cups: int = N_CUPS, source: str = "builtin"
    ):
        if not 2 <= n_cups <= len(ROW_Y):
            raise CupStackError(f"cup_stack: n_cups must be in 2..{len(ROW_Y)}, got {n_cups}")
        self.n_cups = int(n_cups)
        self.cup = get_object(CUP)
        self.names = [f"cup{i}" for i in range(self.n_cups)]
        self.stand_h = pedestal_height(self.cup, CUP_SHIFT)
        self._build(physics_hz=physics_hz, noise=noise, source=source)
        self.stand_ids = [
            mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, f"stand{i}") for i in range(self.n_cups)
        ]
        # per body: the index of the cup it belongs to (-1: none), whether it is the hand's
        self._cup_of_body = np.full(self.model.nbody, -1)
        for i, name in enumerate(self.names):
            self._cup_of_body[self.objects[name].bodies] = i
        self._hand_body = np.zeros(self.model.nbody, bool)
        self._hand_body[self.hand_bodies] = True

    # --- building ---------------------------------------------------------------
    def _add_objects(self, mjspec) -> list[PlacedObject]:
        placed = []
        hh = self.cup.half_height
        for i, name in enumerate(self.names):
            radius = COASTER_RADIUS if i == 0 else POST_RADIUS
            mjspec.worldbody.add_geom(
                name=f"stand{i}",
                type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                size=[radius, self.stand_h / 2, 0],
                pos=[0, ROW_Y[i], self.stand_h / 2],
                rgba=[0.3, 0.55, 0.3, 1.0] if i == 0 else [0.5, 0.5, 0.55, 1.0],
                friction=[0.8, 0.005, 0.0001],
            )
            placed.append(
                add_object(
                    mjspec, self.cup, name, [0, ROW_Y[i], self.stand_h + hh], physics_hz=self.physics_hz
                )
            )
        return placed

    def _place(self, rng: np.random.Generator) -> None:
        hh = self.cup.half_height
        self.start = {}
        for i, name in enumerate(self.names):
            xy = np.array([0.0, ROW_Y[i]]) + rng.uniform(-0.01, 0.01, 2)
            self.model.geom_pos[self.stand_ids[i]] = [xy[0], xy[1], self.stand_h / 2]
            pos = np.array([xy[0], xy[1], self.stand_h + hh + 0.0005])
            self.objects[name].set_pose(self.data, pos, yaw_quat(rng.uniform(-np.pi, np.pi)))
            self.start[name] = pos
        self.touch_age = {n: 1e9 for n in self.names}
        # (links, their heights on the cup) at pickup, while carried
        self.carry = {n: None for n in self.names}
        self.armed = {n: True for n in self.names}
        self.n_grasp_failures = 0
        self.stacked_since = None
        self.completed_at = None
        self.n_stacked = 1

    # --- bookkeeping from sim state ---------------------------------------------------
    def level_z(self, k: int) -> float:
        """m, world z of the centre of a cup at tower level k (0 = base)."""
        return float(self.start[self.names[0]][2] + 2 * self.cup.half_height * k)

    def _tower(self) -> int:
        base = self.objects[self.names[0]].pos(self.data)
        if np.linalg.norm(base[:2] - self.start[self.names[0]][:2]) > XY_TOL:
            return 0
        count, level = 1, 1
        rest = [n for n in self.names[1:]]
        while rest:
            hit = None
            for n in rest:
                p = self.objects[n].pos(self.data)
                ok_xy = np.linalg.norm(p[:2] - base[:2]) <= XY_TOL
                ok_z = abs(p[2] - (base[2] + 2 * self.cup.half_height * level)) <= Z_TOL
                if ok_xy and ok_z and self.touch_age[n] > TOUCH_GRACE:
                    hit = n
                    break
            if hit is None:
                break
            rest.remove(hit)
            count += 1
            level += 1
        return count

    def _contact_bodies(self) -> tuple[np.ndarray, np.ndarray]:
        """The two bodies of every active contact now ((ncon,) each)."""
        geom = self.data.contact.geom[: self.data.ncon]
        return self.model.geom_bodyid[geom[:, 0]], self.model.geom_bodyid[geom[:, 1]]

    def touching_links(self, name: str) -> np.ndarray:
        """Hand bodies in contact with cup `name` now."""
        b1, b2 = self._contact_bodies()
        k, cup_of = self.names.index(name), self._cup_of_body
        links = np.concatenate([b1[cup_of[b2] == k], b2[cup_of[b1] == k]])
        return np.unique(links[self._hand_body[links]])

    def link_heights(self, name: str, links: np.ndarray) -> np.ndarray:
        """m, heights of hand bodies `links` along cup `name`'s axis, from its centre."""
        b = self.objects[name]
        axis = quat_to_mat(b.quat(self.data))[:, 2]
        return (self.data.xpos[links] - b.pos(self.data)) @ axis

    def on_other_cup(self, name: str) -> bool:
        """Does cup `name` touch another cup (it has been set down on the tower)?"""
        b1, b2 = self._contact_bodies()
        k = self.names.index(name)
        c1, c2 = self._cup_of_body[b1], self._cup_of_body[b2]
        return bool(np.any(((c1 == k) & (c2 >= 0) & (c2 != k)) | ((c2 == k) & (c1 >= 0) & (c1 != k))))

    def grip_shift(self, name: str) -> float:
        """m, how far the cup has slid along its axis through the links that held it at pickup (the
        median over them). Pivoting about the grip, turning about its own axis (which nobody sees on
        a round cup) and re-closing fingers leave it near zero."""
        links, heights = self.carry[name]
        return float(np.median(self.link_heights(name, links) - heights))

    def _update(self) -> None:
        self._check_finite()
        for n in self.names:
            self.touch_age[n] = 0.0 if self.in_hand(n) else self.touch_age[n] + self.hand.dt
            p = self.objects[n].pos(self.data)
            lifted = p[2] > self.start[n][2] + LIFTED
            near_stack = np.linalg.norm(p[:2] - self.start[self.names[0]][:2]) <= 2 * XY_TOL
            if self.touch_age[n] > TOUCH_GRACE:
                self.armed[n] = True  # the hand let go: the next lift is a new transport
            if self.carry[n] is None:
                links = (
                    self.touching_links(n) if lifted and self.touch_age[n] == 0.0 and self.armed[n] else ()
                )
                if len(links):
                    self.carry[n] = (links, self.link_heights(n, links))
                    self.armed[n] = False
                continue
            if self.on_other_cup(n):  # set down on the tower: what the hand does now is the release
                self.carry[n] = None
                continue
            # in transport: a drop (hand lost away from the stack) or a slip ends it as a failure
            dropped = self.touch_age[n] > TOUCH_GRACE and not near_stack
            slipped = abs(self.grip_shift(n)) > SLIP_TOL and not near_stack
            if dropped or slipped:
                self.n_grasp_failures += 1
                self.carry[n] = None
            elif self.touch_age[n] > TOUCH_GRACE:  # released at the stack: transport over
                self.carry[n] = None
        self.n_stacked = self._tower()
        if self.n_stacked == self.n_cups:
            if self.stacked_since is None:
                self.stacked_since = self.time
            if self.completed_at is None and self.time - self.stacked_since >= SETTLE:
                self.completed_at = self.stacked_since
        else:
            self.stacked_since = None

    def _finished(self) -> bool:
        return self.completed_at is not None

    def metrics(self) -> dict:
        n_def = sum(int(self.deformation[n].deformed) for n in self.names)
        success = self.completed_at is not None
        return {
            "success": bool(success),
            "time_s": float(self.completed_at if success else self.time),
            "n_cups": self.n_cups,
            "n_stacked": int(self.n_stacked),
            "n_deformed": int(n_def),
            "deformed": bool(n_def > 0),
            "n_grasp_failures": int(self.n_grasp_failures),
            "grasp_failure": bool(self.n_grasp_failures > 0),
            "deformation_mm": [1000.0 * self.deformation[n].set for n in self.names],
        }

    def goal_pose(self) -> np.ndarray:
        return self.objects[self.names[0]].pose9(self.data)


# --- operators -----------------------------------------------------------------------
def visible_tower(scene: CupStackScene, view: dict) -> int:
    """(cups a person sees standing in the tower, base included; the top cup's position (3,) m)."""
    base = np.asarray(view[f"{scene.names[0]}_pos"])
    count, top = 1, base
    for k in range(1, scene.n_cups):
        z = base[2] + 2 * scene.cup.half_height * k
        hits = [
            np.asarray(view[f"{n}_pos"])
            for n in scene.names[1:]
            if np.linalg.norm(np.asarray(view[f"{n}_pos"])[:2] - base[:2]) <= XY_TOL
            and abs(float(view[f"{n}_pos"][2]) - z) <= Z_TOL
        ]
        if not hits:
            break
        count, top = count + 1, hits[0]
    return count, top


def upright_carry(view: dict, name: str) -> tuple[np.ndarray, np.ndarray]:
    """Wrist orientation (wxyz) that would stand the seen cup `name` upright, and the cup's offset
    from the wrist (3,) m, world, once the wrist is turned so."""
    w_pos, w_quat = np.asarray(view["wrist_pos"]), np.asarray(view["wrist_quat"])
    axis = quat_to_mat(view[f"{name}_quat"])[:, 2]
    if axis[2] < 0:  # a cylinder's axis has no up: take the one nearer world z
        axis = -axis
    turn = np.cross(axis, [0.0, 0.0, 1.0])
    sin = np.linalg.norm(turn)
    if sin < 1e-6:
        return np.asarray(view[f"{name}_pos"]) - w_pos, w_quat
    rot = quat_from_axis_angle(turn / sin, float(np.arctan2(sin, axis[2])))
    off = quat_to_mat(rot) @ (np.asarray(view[f"{name}_pos"]) - w_pos)
    return off, quat_mul(rot, w_quat)


class StackOperator(PhaseOperator):
    """Pick cups 1.. in turn, lift above the tower, turn the cup upright, lower onto it, open, retreat."""

    CLEAR = 0.03  # m, carried cup's bottom above the tower's top while moving over
    BACK = 0.03  # m, wrist backs off along its -x after releasing
    DROP = 0.004  # m, the carried cup's bottom above the tower's top where the hand opens
    LOST = 0.2  # m, a carried cup this far from the wrist has been dropped

    def setup(self, scene) -> None:
        super().setup(scene)
        self.next_cup = 1

    def plan(self, scene: CupStackScene, view: dict) -> list[Phase] | None:
        if self.next_cup >= scene.n_cups:
            return None
        name = scene.names[self.next_cup]
        self.next_cup += 1
        cup = scene.cup
        pos = np.asarray(view[f"{name}_pos"])
        _, top = visible_tower(scene, view)  # this cup goes on top of what stands there
        yaw = float(self.rng.uniform(-0.15, 0.15))
        # over the middle of the seen top cup and the base: each release drags the tower a few mm,
        # and aiming at the top alone lets the lean grow cup by cup
        base = np.asarray(view[f"{scene.names[0]}_pos"])
        xy = 0.5 * (top[:2] + base[:2])
        target = np.array([xy[0], xy[1], top[2] + 2 * cup.half_height])
        over = target + [0, 0, self.CLEAR + 0.005]
        lift = float(over[2] - pos[2])
        phases = pick_phases(name, cup, pos, yaw, lift, CUP_SHIFT)
        w_over, quat = top_grasp_wrist(over, cup, yaw, CUP_SHIFT)
        w_place, _ = top_grasp_wrist(target + [0, 0, self.DROP], cup, yaw, CUP_SHIFT)
        self.target = target
        self.carried = name
        return phases + [
            Phase("carry_move", 1.8, w_over, quat, hand="hold", obj=name),
            Phase("carry_lower", 1.2, w_place, quat, hand="hold", obj=name),
            Phase("release", 3.0, None, None, hand="open", obj=name),  # slowly: the tower is springy
            Phase("retreat", 0.6, None, None, hand="pre"),
            Phase("retreat_up", 1.0, None, quat, hand="pre"),
        ]

    def _dropped(self, view: dict) -> bool:
        """Is the carried cup seen well away from the hand (LOST m from the wrist)?"""
        gap = np.asarray(view[f"{self.carried}_pos"]) - np.asarray(view["wrist_pos"])
        return bool(np.linalg.norm(gap) > self.LOST)

    def _next_phase(self, scene, view) -> None:
        super()._next_phase(scene, view)
        ph = self.phase
        if ph is not None and ph.name == "retreat":  # straight up out of the opened hand's way
            ph.wrist = self.wrist_pos + [0, 0, 0.02]
        if ph is not None and ph.name == "retreat_up":
            back = -self.BACK * quat_to_mat(self.wrist_quat)[:, 0]
            ph.wrist = self.wrist_pos + back + [0, 0, 0.14]

    def script(self, scene, view):
        ph = self.phase
        if ph is not None and ph.name.startswith("carry") and self._dropped(view):
            # seen to fall out of the hand: give this cup up and go on with the next one (chasing
            # it would follow it off the table)
            self.queue = [p for p in self.queue if p.obj != self.carried]
            self.phase = None
            ph = None
        if ph is not None and ph.name == "carry_move" and not self._phase_over():
            # watch the carried cup, not the hand: turn the wrist so the cup hangs upright (it tilts
            # in the grasp) and aim so the cup itself lands over the tower
            self.off, ph.quat = upright_carry(view, self.carried)
            self.carry_quat = ph.quat
            ph.wrist = self.target + [0, 0, self.CLEAR + 0.005] - self.off
        if ph is not None and ph.name == "carry_lower" and not self._phase_over():
            # the cup's offset in the hand as seen before the descent: re-reading it while the cup
            # touches down would follow the cup up the fingers and push the hand into the tower
            ph.wrist = self.target + [0, 0, self.DROP] - self.off
            ph.quat = self.carry_quat
        return super().script(scene, view)


class StackDemonstrator(StackOperator):
    name = "demonstrator"

    def make_synergy(self, scene) -> Synergy:
        return digit_synergy(scene.hand.spec)

    def setup(self, scene) -> None:
        super().setup(scene)
        self.closure = DigitForceClosure(self.synergy, self.p, self.dt)
        self.closure.cap = 0.7 * scene.cup.yield_force


class StackVisual(StackOperator):
    """Novice / skilled: the visual closure that waits to see the fingers stop (no force).

    `gentle` (x the episode's closing rate): a skilled operator closes slowly on a cup it
    knows is fragile, so the fingers press less far in before the stall is seen.
    """

    gentle = 1.0

    def setup(self, scene) -> None:
        super().setup(scene)
        self.p["close_rate"] *= self.gentle
        self.closure = StallClosure(self.synergy, self.p, self.dt)


class StackNovice(StackVisual):
    name = "novice"


class StackSkilled(StackVisual):
    name = "skilled"
    gentle = 0.7


OPERATORS = {"demonstrator": StackDemonstrator, "novice": StackNovice, "skilled": StackSkilled}
