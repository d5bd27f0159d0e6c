"""`grasp`: grasp-and-lift of one object (the paper's 550-demo teleop set), and `free_space`.

GraspScene(object="foam_cup"): the object stands near the origin (reset(seed)
shifts it by up to +-2 cm and turns it); the LEAP hand starts above it on its
6-DoF wrist. The LEAP thumb hangs ~12.5 cm under the wrist in the palm-down grasp,
so objects too short for it to clear the table stand on a thin post (`pedestal_height`).
Success (from sim state): the object is at least `lift_height` * 0.8 above its
rest height, touches neither table nor post, and the hand touched it within the
last TOUCH_GRACE s, for `hold_time` s. `done` at success + the hold or at `time_limit`.

Demonstrator (privileged): `DigitForceClosure` closes fingers and thumb as two
synergies, each regulated on its own contact force with the object (read from the
sim, standing in for a person's visual judgement of squeeze) to `grip_target`, and
capped below the yield force of fragile objects. Novice / skilled use the shared
visual closure of scenes.operators (overshoot past visible contact, delayed).

FreeSpaceScene: no object; the operators make random free hand and wrist
motions (free-space demos expose the model to actuation-only current).
"""

from __future__ import annotations

import mujoco
import numpy as np

from scenes import corrective
from scenes.base import GraspAid, Operator, Scene
from scenes.objects import ObjectSpec, get_object
from scenes.operators import (
    ClosureController,
    Phase,
    PhaseOperator,
    Synergy,
    TaskOperator,
    VisualClosure,
    digit_force_rates,
    leap_wrap_synergy,
    min_jerk,
)
from scenes.scene_utils import HandObjectScene, PlacedObject, add_object, pose9, quat_to_mat, yaw_quat

G = 9.81
# Top grasp geometry (LEAP, palm down): the thumb hangs straight under the palm at wrist
# x ~ 0.035 m, y ~ 0.06 m and curls toward +x; index (y 0.045) and middle (y 0) curl toward -z
# and come back toward the thumb. Their pinch region, in the wrist frame:
GRASP_Y = 0.045  # m, wrist-frame y of the object's axis (between thumb and index planes)
THUMB_FACE_X = 0.046  # m, wrist-frame x of the thumb's inner surface before closing
THUMB_CLEAR = 0.006  # m, gap between the thumb and the object before closing
PALM_GAP = 0.008  # m, gap between the palm (bottom at wrist z -0.013) and the object's top
PALM_BOTTOM = 0.013  # m
THUMB_REACH = 0.125  # m, the straight thumb's tip below the wrist (its skin)
TABLE_CLEAR = 0.012  # m, thumb tip clearance over the table / pedestal top
# The thumb hangs below the object's bottom for small objects: those stand on a narrow
# pedestal (a post) so the thumb clears the table, as a person would pick them off a stand.
PEDESTAL_RADIUS = 0.005  # m (thin: the thumb curls past it)
TOUCH_GRACE = 0.2  # s
# Small objects go where the thumb tip meets the index tip at closure ~1 (a fingertip pinch).
SMALL_RADIUS = 0.02  # m
TALL = 0.05  # m, half height above which an object is held by its top part only
TALL_GRIP = 1.5  # x grip force on tall objects
TIP_PINCH = (0.105, 0.06, -0.074)  # m, wrist frame
PINCH_Z = -0.055  # m, small objects sit at least this deep under the palm (where thumb meets index)
# A grasp can be shifted in the wrist frame (`shift`, m): cup_stack holds its cups further out and
# a little lower (CUP_SHIFT), so the fingers' middle links wrap the far side instead of the
# proximal links pressing on the rim (which tips the cup out of the grasp on the lift).
CUP_SHIFT = (0.02, 0.0, -0.005)  # m, wrist frame
NO_SHIFT = (0.0, 0.0, 0.0)
# The grasp demonstrator's per-object shifts (m, wrist frame), found by lifting each over seeds.
# The foam cup is held as cup_stack holds it: centred, the proximal links press the rim and the
# cup tips out of the grasp on the lift (9 of 20 seeds failed); with CUP_SHIFT 20 of 20 lift.
DEMO_SHIFT = {"water_bottle": (0.02, 0.0, -0.005), "band_aid": (0.0, 0.0, 0.01), "foam_cup": CUP_SHIFT}


def grip_target(obj: ObjectSpec) -> float:
    """N: the contact force a careful operator aims for on `obj` (below yield; enough for its weight)."""
    hold = float(np.clip(2.0 * obj.mass * G / obj.friction, 0.8, 3.0))
    if obj.half_height > TALL:  # held by its top only: the grip must also stop it tipping
        hold *= TALL_GRIP
    if obj.yield_force is not None:
        return min(hold, 0.5 * obj.yield_force)
    return hold


def horizontal_radius(obj: ObjectSpec) -> float:
    """m, half the object's extent along the grasp (thumb-to-fingers) axis."""
    return 0.5 * obj.grasp_width


def grasp_center(obj: ObjectSpec, shift=NO_SHIFT) -> np.ndarray:
    """(3,) m: where the object's axis point at its centre height sits in the wrist frame (+ shift)."""
    hh = obj.half_height
    if horizontal_radius(obj) < SMALL_RADIUS:
        return np.array(TIP_PINCH) + np.asarray(shift, dtype=np.float64)
    x = THUMB_FACE_X + THUMB_CLEAR + horizontal_radius(obj)
    c = np.array([x, GRASP_Y, min(-(PALM_BOTTOM + PALM_GAP + hh), PINCH_Z)])
    return c + np.asarray(shift, dtype=np.float64)


def pedestal_height(obj: ObjectSpec, shift=NO_SHIFT) -> float:
    """m: height of the post the object stands on so the hanging thumb clears the table (0: none)."""
    c = grasp_center(obj, shift)
    wrist_z_on_table = obj.half_height - c[2]  # object standing on the table
    need = THUMB_REACH + TABLE_CLEAR
    return float(max(0.0, need - wrist_z_on_table))


def grasp_yaw(obj: ObjectSpec, obj_quat: np.ndarray, jitter: float) -> float:
    """rad: wrist yaw for the grasp. Boxes and the ellipsoid are squeezed across their short axis."""
    if obj.shape in ("box", "ellipsoid"):
        q = np.asarray(obj_quat, dtype=np.float64)
        obj_yaw = 2.0 * np.arctan2(q[3], q[0])  # upright objects turn about z only
        axis = obj_yaw + np.pi / 2 if obj.size[0] >= obj.size[1] else obj_yaw
        return float((axis + jitter + np.pi / 2) % np.pi - np.pi / 2)
    return float(jitter)


def top_grasp_wrist(
    obj_pos: np.ndarray, obj: ObjectSpec, yaw: float = 0.0, shift=NO_SHIFT
) -> tuple[np.ndarray, np.ndarray]:
    """Wrist pose (pos (3,) m, quat wxyz) for a palm-down grasp of an upright object centred at obj_pos."""
    quat = yaw_quat(yaw)
    off = quat_to_mat(quat) @ grasp_center(obj, shift)
    return np.asarray(obj_pos, dtype=np.float64) - off, quat


def pick_phases(
    obj_name: str, obj: ObjectSpec, obj_pos: np.ndarray, yaw: float, lift: float, shift=NO_SHIFT
) -> list[Phase]:
    """Approach from above, descend, close, lift by `lift` m (world)."""
    grasp, quat = top_grasp_wrist(obj_pos, obj, yaw, shift)
    # high enough that the hanging thumb passes over the object's top on the way in
    clear = float(obj_pos[2]) + obj.half_height + THUMB_REACH + 0.03
    above = np.array([grasp[0], grasp[1], max(grasp[2] + 0.08, clear)])
    return [
        Phase("approach", 1.2, above, quat, hand="pre"),
        Phase("descend", 1.0, grasp, quat, hand="pre"),
        Phase("close", 2.5, grasp, quat, hand="close", obj=obj_name, target=grip_target(obj)),
        Phase("carry_lift", 1.5, grasp + [0, 0, lift], quat, hand="hold", obj=obj_name),
    ]


class DigitSynergy(Synergy):
    """A grasp shape with separate closures for the fingers and the thumb.

    q(s) = clip(pre + s_f * fingers + s_t * thumb); a scalar s moves both alike.
    `direction` (fingers + thumb) keeps `closure_of` meaningful for visual operators.
    """

    def __init__(self, base: Synergy, thumb_mask: np.ndarray):
        d_thumb = np.where(thumb_mask, base.direction, 0.0)
        super().__init__(base.pre, base.direction)
        object.__setattr__(self, "d_thumb", d_thumb)
        object.__setattr__(self, "d_fingers", base.direction - d_thumb)

    def __call__(self, spec, s) -> np.ndarray:
        s = np.broadcast_to(np.asarray(s, dtype=np.float64), (2,))
        return spec.clip(self.pre + s[0] * self.d_fingers + s[1] * self.d_thumb)


def digit_synergy(spec) -> DigitSynergy:
    base = leap_wrap_synergy(spec)
    thumb = np.array([n.startswith("thumb") for n in spec.joint_names])
    return DigitSynergy(base, thumb)


class DigitForceClosure(ClosureController):
    """Demonstrator: regulate the fingers' and the thumb's contact force (privileged) separately.

    Each side closes at close_rate until it touches the object, then holds a light touch
    force until the other side touches too (so one side alone never shoves the object off
    its support), then both regulate to the target: ds/dt = force_gain * (target - F) / target.
    """

    cap = np.inf  # N, never aim above this (set below the yield force of fragile objects)

    def start(self, obj: str, s0: float = 0.0, target: float = 1.0) -> None:
        super().start(obj, s0)
        self.s = np.zeros(2)
        self.touched = np.zeros(2, bool)
        self.target = target * self.p["force_scale"]
        self.hold_ticks = 0

    def settled(self) -> bool:
        return self.hold_ticks >= int(0.3 / self.dt)

    def update(self, scene, view: dict, dt: float) -> np.ndarray:
        forces = np.array(scene.digit_forces(self.obj))  # privileged: N, fingers / thumb
        target = min(self.target * (1.0 + self.tighten), self.cap)
        self.touched, rates, holding = digit_force_rates(forces, self.touched, target, self.p["force_gain"])
        self.s = np.where(self.touched, self.s + rates * dt, self.s + self.p["close_rate"] * dt)
        self.hold_ticks = self.hold_ticks + 1 if holding else 0
        self.s = np.maximum(self.s, 0.0)
        return self.s.copy()


class StallClosure(VisualClosure):
    """Novice / skilled: contact is where a finger joint is *seen to stop*, not where it lags.

    The seen fingers always trail the command (servo lag plus the operator's reaction delay),
    so a lag threshold fires in free space, and the synergy's closure as a whole keeps moving
    on a soft object after the first link has touched. Here each closing joint's visible speed,
    averaged over STALL_WINDOW s, is compared with the commanded closing speed: once every joint
    has been seen to close freely (above STALL_RATE) the first one to fall below it marks the
    contact; the goal is then the seen closure plus the operator's overshoot (VisualClosure).
    """

    STALL_WINDOW = 0.1  # s
    STALL_RATE = 0.6  # x the commanded joint speed

    def start(self, obj: str, s0: float = 0.0, target: float = 1.0) -> None:
        super().start(obj, s0, target)
        self.seen: list[np.ndarray] = []
        self.moving = False

    def update(self, scene, view: dict, dt: float) -> float:
        if self.goal is not None:
            return super().update(scene, view, dt)
        self.t += dt
        q = np.asarray(view["hand_q"], dtype=np.float64)
        self.seen.append(q)
        n = max(2, int(round(self.STALL_WINDOW / dt)) + 1)
        d = self.synergy.direction
        closing = np.abs(d) > 1e-9
        if len(self.seen) >= n:
            speed = (self.seen[-1] - self.seen[-n])[closing] / ((n - 1) * dt)
            ratio = speed / (d[closing] * self.p["close_rate"])
            self.moving = self.moving or bool(ratio.min() > self.STALL_RATE)
            stalled = self.moving and bool(ratio.min() < self.STALL_RATE)
        else:
            stalled = False
        if stalled or self.s > 2.0:
            self.s_contact = self.synergy.closure_of(q)
            self.goal = self.s_contact + self.p["overshoot"]
        else:
            self.s += self.p["close_rate"] * dt
        return self.s


class GraspScene(HandObjectScene, Scene):
    """Grasp-and-lift of one object of scenes.objects.OBJECTS."""

    name = "grasp"
    hand_name = "leap"
    time_limit = 10.0

    def __init__(
        self,
        object: str = "foam_cup",  # noqa: A002 - the constructor argument the CLI passes
        lift_height: float = 0.05,
        hold_time: float = 1.5,
        physics_hz: float = 600.0,
        noise: bool = True,
        source: str = "builtin",  # the LEAP model's source, hands.models.SOURCES
    ):
        self.obj = get_object(object)
        self.object_name = object
        self.lift_height = lift_height
        self.hold_time = hold_time
        self._build(physics_hz=physics_hz, noise=noise, source=source)
        self.bound = self.objects[object]

    def _add_objects(self, mjspec) -> list[PlacedObject]:
        self.pedestal_h = pedestal_height(self.obj)
        if self.pedestal_h > 0:
            mjspec.worldbody.add_geom(
                name="pedestal",
                type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                size=[PEDESTAL_RADIUS, self.pedestal_h / 2, 0],
                pos=[0, 0, self.pedestal_h / 2],
                rgba=[0.5, 0.5, 0.55, 1.0],
                friction=[0.8, 0.005, 0.0001],
            )
        z = self.pedestal_h + self.obj.half_height
        return [add_object(mjspec, self.obj, self.object_name, [0, 0, z], physics_hz=self.physics_hz)]

    def _support_geoms(self) -> set[int]:
        ids = {self.table_geom}
        if self.pedestal_h > 0:
            ids.add(mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, "pedestal"))
        return ids

    def _place(self, rng: np.random.Generator) -> None:
        xy = rng.uniform(-0.02, 0.02, 2)
        if self.pedestal_h > 0:
            pid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, "pedestal")
            self.model.geom_pos[pid] = [xy[0], xy[1], self.pedestal_h / 2]
        self.rest_z = self.pedestal_h + self.obj.half_height + 0.0005
        self.bound.set_pose(self.data, [xy[0], xy[1], self.rest_z], yaw_quat(rng.uniform(-np.pi, np.pi)))
        self.touch_age = 1e9
        self.held = 0.0
        self.max_height = 0.0
        self.lifted_once = False
        self.dropped = False

    def _update(self) -> None:
        self._check_finite()
        height = float(self.bound.pos(self.data)[2] - self.rest_z)
        self.max_height = max(self.max_height, height)
        # hand contact flickers between ticks: count it as held when touched in the last TOUCH_GRACE s
        self.touch_age = 0.0 if self.in_hand(self.object_name) else self.touch_age + self.hand.dt
        touching = self.touch_age <= TOUCH_GRACE
        up = height >= 0.8 * self.lift_height and touching and not self._supported()
        self.held = self.held + self.hand.dt if up else 0.0
        if up:
            self.lifted_once = True
        if self.lifted_once and not touching and height < 0.5 * self.lift_height:
            self.dropped = True

    def _supported(self) -> bool:
        """Sim state: does the object touch the table or its pedestal?"""
        support = self._support_geoms()
        geoms = set(self.bound.geoms.tolist())
        d = self.data
        for i in range(d.ncon):
            g1, g2 = (int(g) for g in d.contact.geom[i])
            if (g1 in support and g2 in geoms) or (g2 in support and g1 in geoms):
                return True
        return False

    def _finished(self) -> bool:
        return self.held >= self.hold_time

    def metrics(self) -> dict:
        d = self.deformation[self.object_name]
        return {
            "success": bool(self.held >= min(1.0, self.hold_time)),
            "object": self.object_name,
            "lift_height_m": self.max_height,
            "held_s": self.held,
            "dropped": self.dropped,
            "deformed": d.deformed,
            "deformation_mm": 1000.0 * d.set,
            "peak_force_n": d.peak_force,
            "time_s": self.time,
        }

    def ground_truth(self) -> dict[str, dict[str, float | bool]]:
        out = super().ground_truth()
        height = float(self.bound.pos(self.data)[2] - self.rest_z)
        out[self.object_name]["lift_mm"] = 1e3 * height
        out[self.object_name]["dropped"] = bool(self.dropped)
        return out

    def grasp_aid(self) -> GraspAid:
        """The demonstrators' top grasp of the object where it stands now (its per-object shift)."""
        spec = self.hand.spec
        syn = digit_synergy(spec)
        pos = np.asarray(self.bound.pos(self.data), dtype=np.float64)
        quat = np.asarray(self.bound.quat(self.data), dtype=np.float64)
        yaw = grasp_yaw(self.obj, quat, 0.0)
        shift = DEMO_SHIFT.get(self.object_name, NO_SHIFT)
        approach, descend = pick_phases(self.object_name, self.obj, pos, yaw, 0.0, shift)[:2]
        return GraspAid(
            open=syn(spec, 0.0),
            closed=syn(spec, 1.0),
            above=(np.asarray(approach.wrist), np.asarray(approach.quat)),
            grasp=(np.asarray(descend.wrist), np.asarray(descend.quat)),
            lift_m=1.6 * self.lift_height,
        )

    def goal_pose(self) -> np.ndarray:
        return self.bound.pose9(self.data)


class GraspOperator(PhaseOperator):
    """Top wrap grasp of the scene's object, lift and hold."""

    def plan(self, scene: GraspScene, view: dict):
        if getattr(self, "_planned", False):
            return [Phase("carry_hold", 4.0, hand="hold", obj=scene.object_name)] if not self._held else None
        self._planned, self._held = True, False
        pos = np.asarray(view[f"{scene.object_name}_pos"])
        yaw = grasp_yaw(scene.obj, view[f"{scene.object_name}_quat"], float(self.rng.uniform(-0.15, 0.15)))
        lift = scene.lift_height * self.rng.uniform(1.5, 1.8)
        return pick_phases(scene.object_name, scene.obj, pos, yaw, lift, self.shift(scene))

    def shift(self, scene) -> tuple[float, float, float]:
        """m, wrist frame: how this operator shifts its grasp from `grasp_center`."""
        return NO_SHIFT

    def setup(self, scene) -> None:
        super().setup(scene)
        self._planned = False


class GraspDemonstrator(GraspOperator):
    name = "demonstrator"
    # m, wrist frame, per object; an instance may be given its own map before its first act()
    # (tests/test_scenes_leap.py presses the cup's padded wall with a lower grasp than the lift's)
    shifts: dict = DEMO_SHIFT

    def shift(self, scene) -> tuple[float, float, float]:
        return self.shifts.get(scene.object_name, NO_SHIFT)

    def make_synergy(self, scene) -> Synergy:
        return digit_synergy(scene.hand.spec)

    def setup(self, scene) -> None:
        super().setup(scene)
        self.closure = DigitForceClosure(self.synergy, self.p, self.dt)
        if scene.obj.yield_force is not None:
            self.closure.cap = 0.7 * scene.obj.yield_force


class GraspVisual(GraspOperator):
    """Novice / skilled: the visual closure that waits to see a finger stop (no force).

    They hold the foam cup as cup_stack's operators do (CUP_SHIFT: further out, so the fingers
    wrap the far side); without force feedback the centred grasp tips the cup out on the lift.
    """

    def shift(self, scene) -> tuple[float, float, float]:
        return CUP_SHIFT if scene.object_name == "foam_cup" else NO_SHIFT

    def setup(self, scene) -> None:
        super().setup(scene)
        self.closure = StallClosure(self.synergy, self.p, self.dt)


class GraspNovice(GraspVisual):
    name = "novice"


class GraspSkilled(GraspVisual):
    name = "skilled"


class GraspCorrective(GraspOperator):
    """A person of the corrective family (scenes.corrective), recipe "human": sees the gap and the
    dent through its delay, pushes in by its own overshoot, backs off, releases and re-closes.

    Holds the foam cup as the evaluation operators do (CUP_SHIFT) and the other objects as the
    demonstrator does (DEMO_SHIFT): where on the object a person grips is not what the CRP learns.
    """

    name = "corrective"
    style = corrective.STYLE
    slip_tighten = 0.1
    split = False
    pushes = False  # recipe "push" (corrective.PushDisturbance): split, with pushed execution

    def shift(self, scene) -> tuple[float, float, float]:
        return CUP_SHIFT if scene.object_name == "foam_cup" else DEMO_SHIFT.get(scene.object_name, NO_SHIFT)

    def make_synergy(self, scene) -> Synergy:
        return digit_synergy(scene.hand.spec)

    def setup(self, scene) -> None:
        super().setup(scene)
        self.extras = corrective.draw_extras(self.rng)
        if self.split:
            self.p["overshoot"] = float(self.rng.uniform(*corrective.SPLIT_OVERSHOOT))
        self.closure = corrective.HumanClosure(
            self.synergy, self.p, self.dt, self.extras, fragile=scene.obj.fragile, watch_dent=not self.split
        )
        self.limiter: corrective.ForceLimiter | None = None
        self.intent = self.q_cmd.copy()
        self._slips_seen = 0
        # recipe "push": its own stream, spawned (which draws nothing from the episode's), so until
        # its first push an episode is the split recipe's for the same seed
        rng = self.rng.spawn(1)[0] if self.pushes else None
        self.push = corrective.PushDisturbance(rng, self.dt)

    def act(self, scene):
        obs = scene.observation()
        obs["gap"] = corrective.visible_gap(scene, scene.object_name)
        obs["squash"] = corrective.visible_squash(scene, scene.object_name)
        self.delay.push(obs)
        view = self.delay.get()
        q_intent, pos, quat = self.script(scene, view)
        spec = scene.hand.spec
        noise = self.noise()
        self.intent = spec.clip(np.asarray(q_intent, dtype=np.float64) + noise)
        push = 0.0
        if self.push.active:  # decided on last tick's contact, before this tick's correction
            push = self.push.update(self.limiter is not None and bool(self.limiter.touched.any()))
        q_label = self._correct(scene, q_intent, frozen=push > 0.0) if self.split else q_intent
        self.q_cmd = spec.clip(np.asarray(q_label, dtype=np.float64) + noise)
        q_exec = None
        if push > 0.0 and self.limiter is not None:  # no push once the grasp is over
            pushed = self.synergy(spec, self.limiter.r + push)
            q_exec = spec.clip(np.asarray(pushed, dtype=np.float64) + noise)
        a = self.smoothing
        self.wrist_pos = (1 - a) * self.wrist_pos + a * np.asarray(pos, dtype=np.float64)
        quat = np.asarray(quat, dtype=np.float64)
        if quat @ self.wrist_quat < 0:
            quat = -quat
        blended = (1 - a) * self.wrist_quat + a * quat
        self.wrist_quat = blended / np.linalg.norm(blended)
        self.t += self.dt
        return corrective.corrective_command(self.q_cmd, self.intent, self.wrist_pos, self.wrist_quat, q_exec)

    def _grip_holds(self) -> bool:
        return self.closure.settled()

    def _phase_over(self) -> bool:
        ph = self.phase
        if ph.hand == "close":
            return (self.phase_t >= 0.4 and self._grip_holds()) or self.phase_t >= corrective.CLOSE_PATIENCE
        return super()._phase_over()

    def _correct(self, scene, q_intent: np.ndarray, frozen: bool = False) -> np.ndarray:
        """Split recipe: the privileged force limiter between the intent and the hand.
        frozen: a push is being executed (recipe "push", corrective.ForceLimiter.hold)."""
        ph = self.phase
        grasping = ph is not None and ph.hand in ("close", "hold")
        if not grasping:
            self.limiter = None
            return q_intent
        if self.limiter is None:
            self.limiter = corrective.ForceLimiter(self.p, grip_target(scene.obj), self.dt)
        syn = self.synergy
        if frozen:
            return syn(scene.hand.spec, self.limiter.hold(self.closure.s))
        if self.slips > self._slips_seen:  # a seen slip: the corrector raises its force target too
            self.limiter.tighten += 0.25 * (self.slips - self._slips_seen)
            self._slips_seen = self.slips
        q_meas = scene.hand.read().q
        s_meas = np.array(
            [
                float((q_meas - syn.pre) @ syn.d_fingers / (syn.d_fingers @ syn.d_fingers)),
                float((q_meas - syn.pre) @ syn.d_thumb / (syn.d_thumb @ syn.d_thumb)),
            ]
        )
        r = self.limiter.update(scene, scene.object_name, self.closure.s, s_meas)
        return syn(scene.hand.spec, r)


class GraspCorrectiveSplit(GraspCorrective):
    """The corrective family, recipe "split": the person's command is recorded as the intent, and
    what is executed (the CRP label) is it corrected by the privileged force limiter."""

    name = "corrective_split"
    split = True
    privileged_kind = True

    def _grip_holds(self) -> bool:  # they lift once the grip holds, not once their own hand stopped
        return self.limiter is not None and self.limiter.settled() and self.closure.settled()


class GraspCorrectivePush(GraspCorrectiveSplit):
    """Recipe "push": the split recipe's labels, executed with now and then a push past them in
    contact (corrective.PushDisturbance), so the demos hold over-pressed states and their correction."""

    name = "corrective_push"
    draws_as = "corrective_split"  # a seed's person is the split recipe's; only the pushes differ
    pushes = True


class FreeSpaceScene(HandObjectScene, Scene):
    """No object: random free motions of the hand and the wrist."""

    name = "free_space"
    hand_name = "leap"
    time_limit = 10.0

    def __init__(self, physics_hz: float = 600.0, noise: bool = True, source: str = "builtin"):
        self._build(physics_hz=physics_hz, noise=noise, source=source)

    def _add_objects(self, mjspec) -> list[PlacedObject]:
        return []

    def _place(self, rng: np.random.Generator) -> None:
        self.max_speed = 0.0

    def _update(self) -> None:
        self._check_finite()
        self.max_speed = max(self.max_speed, float(np.abs(self.hand.read().dq).max()))

    def metrics(self) -> dict:
        return {"success": True, "time_s": self.time, "max_joint_speed": self.max_speed}

    def goal_pose(self) -> np.ndarray:
        pos, quat = self.hand.wrist_pose()
        return pose9(pos, quat)


class FreeMotion(TaskOperator):
    """Free-space motions of the hand and the wrist, leg after leg, as an operator drives them:

    - random joint-space waypoints (between limits, biased to the grasp range), 0.6-1.6 s;
    - grasp-slider legs: the whole hand between its open and closed poses (what the studio's grasp
      slider does), at any speed from quick to very slow (0.6-6 s);
    - holds: the command stays still for 0.4-1.5 s.
    Slow legs and holds teach a model that sees only the intent velocity that a small steady
    intent is still intent and no intent means staying put.
    """

    P_SLIDER, P_HOLD = 0.4, 0.15  # shares of the legs
    HOLD_S = (0.4, 1.5)  # s, how long a hold lasts

    def setup(self, scene) -> None:
        self.spec = scene.hand.spec
        self.home = np.array(scene.wrist_start_pos)
        self._new_leg()

    def _new_leg(self) -> None:
        spec, rng = self.spec, self.rng
        lo, hi = spec.lower_array, spec.upper_array
        self.q_a = self.q_cmd.copy()
        self.w_a = self.wrist_pos.copy()
        kind = rng.uniform()
        if kind < self.P_HOLD:
            self.q_b, self.w_b = self.q_a.copy(), self.w_a.copy()
            self.leg_t, self.leg_T = 0.0, rng.uniform(*self.HOLD_S)
            return
        self.w_b = self.home + rng.uniform([-0.1, -0.1, -0.1], [0.1, 0.1, 0.05])
        if kind < self.P_HOLD + self.P_SLIDER:
            open_q, closed_q = np.asarray(spec.open_pose), np.asarray(spec.closed_pose)
            self.q_b = np.clip(open_q + rng.uniform(0.0, 1.0) * (closed_q - open_q), lo, hi)
            duration = float(np.exp(rng.uniform(np.log(0.6), np.log(6.0))))  # log-uniform
        else:
            mid = 0.5 * (lo + hi)
            self.q_b = np.clip(mid + (hi - lo) * rng.uniform(-0.35, 0.35, spec.n_joints), lo, hi)
            duration = rng.uniform(0.6, 1.6)
        self.leg_t, self.leg_T = 0.0, duration / self.p["speed"]

    def script(self, scene, view):
        self.leg_t += self.dt
        if self.leg_t > self.leg_T:
            self._new_leg()
        u = self.leg_t / self.leg_T
        return min_jerk(self.q_a, self.q_b, u), min_jerk(self.w_a, self.w_b, u), self.wrist_quat


class FreeDemonstrator(FreeMotion):
    name = "demonstrator"


class FreeNovice(FreeMotion):
    name = "novice"


class FreeSkilled(FreeMotion):
    name = "skilled"


class FreeCorrective(FreeMotion):
    """The corrective family in free space: free motions, intent = command (nothing to correct)."""

    name = "corrective"
    style = corrective.STYLE


class FreeCorrectiveSplit(FreeCorrective):
    name = "corrective_split"
    privileged_kind = True


class FreeCorrectiveHolds(FreeCorrectiveSplit):
    """Free space for the idle-drift study (README, "Known problem"): mostly holds of 1-5 s at
    zero intent, between joint-space moves; no grasp-slider legs."""

    name = "corrective_split_holds"
    P_SLIDER, P_HOLD = 0.0, 0.7
    HOLD_S = (1.0, 5.0)


GraspScene.OPERATORS = {
    "demonstrator": GraspDemonstrator,
    "novice": GraspNovice,
    "skilled": GraspSkilled,
    "corrective": GraspCorrective,
    "corrective_split": GraspCorrectiveSplit,
    "corrective_push": GraspCorrectivePush,
}
FreeSpaceScene.OPERATORS = {
    "demonstrator": FreeDemonstrator,
    "novice": FreeNovice,
    "skilled": FreeSkilled,
    "corrective": FreeCorrective,
    "corrective_split": FreeCorrectiveSplit,
    "corrective_split_holds": FreeCorrectiveHolds,
    "corrective_push": FreeCorrectiveSplit,  # nothing to push in free space: the split recipe's motions
}


class _PerScene(Operator):
    """Both scenes of this module share `OPERATORS`; pick the scene's own script at reset."""

    def reset(self, scene, seed: int) -> None:
        table = type(scene).OPERATORS
        if self.name not in table:
            from scenes import UnknownSceneError

            raise UnknownSceneError(
                f"task {scene.name} has no operator {self.name!r}; available: {', '.join(table)}"
            )
        self.impl = table[self.name]()
        self.impl.reset(scene, seed)
        self.privileged = self.impl.privileged

    def act(self, scene):
        return self.impl.act(scene)


class Demonstrator(_PerScene):
    name = "demonstrator"
    privileged = True


class Novice(_PerScene):
    name = "novice"


class Skilled(_PerScene):
    name = "skilled"


class Corrective(_PerScene):
    name = "corrective"


class CorrectiveSplit(_PerScene):
    name = "corrective_split"
    privileged = True


class CorrectivePush(_PerScene):
    name = "corrective_push"
    privileged = True


class CorrectiveSplitHolds(_PerScene):
    name = "corrective_split_holds"  # free_space only (FreeCorrectiveHolds)
    privileged = True


OPERATORS = {
    "demonstrator": Demonstrator,
    "novice": Novice,
    "skilled": Skilled,
    "corrective": Corrective,
    "corrective_split": CorrectiveSplit,
    "corrective_split_holds": CorrectiveSplitHolds,
    "corrective_push": CorrectivePush,
}
