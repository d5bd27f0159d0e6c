"""bottle_hold (LEAP): hold a plastic bottle in a lateral grasp while water is poured into it.

Physics (why it is built this way):
- The hand holds the upright bottle from the side: palm vertical and facing
  the bottle, fingers horizontal and curling round it, so the finger flexion
  axes are vertical and the abduction (`*_mcp_side`) axes horizontal. The
  bottle's weight reaches the fingers as vertical friction at the finger
  contacts, i.e. as torque about the abduction axes: those servos' PD error
  and motor current grow with the load, while the flexion currents mostly
  reflect the squeeze (the paper's observation). Nothing is faked: the
  water is mass added to the bottle's core body, and gravity does the rest.
- Pouring starts at `pour_start` s (the grasp should be up by then); the
  water mass grows linearly at a rate drawn per episode (seeded) until
  `load_g` is in: the poured mass at time t is `poured_g_at(t)` and the sim
  body mass follows it tick by tick.
- Outcome at the end (from sim state only): "fell" when the bottle is no
  longer held (no hand contact, or back on the table); "slipped" when it is
  held but moved more than `slip_limit_mm` relative to the hand since the
  pour started; "stable" otherwise.

Frames: world z up, table top z = 0. Grasp pose: wrist x = world x (fingers
horizontal), wrist y = world z (thumb side up), palm normal (wrist -z) =
world +y, toward the bottle. Units: m, kg, g (water), N, s, rad.
"""

from __future__ import annotations

import mujoco
import numpy as np

from hands.errors import CatStudioError
from hands.mjcf import PALM_BODY, WRIST_TARGET
from hands.sim import palm_geoms
from scenes.base import Operator, Scene
from scenes.objects import get_object
from scenes.operators import ForceClosure, Phase, PhaseOperator, Synergy, VisualClosure, leap_wrap_synergy
from scenes.scene_utils import (
    HandObjectScene,
    PlacedObject,
    add_object,
    quat_from_axis_angle,
    yaw_quat,
)

G = 9.81
BOTTLE = "bottle"
# The training demos' pour, the paper's "about 250 g poured at a near-constant rate": each demo pours
# at a steady rate of its own, the duration drawn from a narrow band round the nominal 5 s (a person
# pouring by hand 100 times does not pour at one rate; the evaluation's random rates span 3-7.5 s).
# Measured (250 g trials): trained on demos all at exactly 5 s, every saved checkpoint held the bottle
# in 0-2 of 8 trials at random rates, and in 0-1 of 8 at the demos' own 5 s pour; trained on demos
# with rates of their own, short runs held it in 3 of 8 (4-6 s band) and 9 of 16 (3-7.5 s).
TRAINING_POUR = {"load_g": 250.0, "random_rate": True, "duration_range": (4.0, 6.0)}
# Where the bottle's axis sits in the wrist frame at the grasp: ahead of the finger MCPs
# (x), and one radius + finger radius + a small gap off the palm plane (z, palm side).
GRASP_X = 0.11  # m
PALM_GAP = 0.002  # m
FINGER_RADIUS = 0.011  # m, LEAP finger capsules (hands.models)
LATERAL_QUAT = quat_from_axis_angle(np.array([1.0, 0.0, 0.0]), np.pi / 2)  # wrist y up, palm to +y
FINGERS = ("index", "middle", "ring")


class BottleHoldError(CatStudioError, ValueError):
    """Bad bottle_hold configuration."""


def abduction_indices(spec) -> np.ndarray:
    """Indices of the LEAP abduction (MCP side) joints of the three fingers."""
    return np.array([spec.joint_index(f"{f}_mcp_side") for f in FINGERS])


class BottleHoldScene(HandObjectScene, Scene):
    """Lateral grasp on a bottle that fills with water; see the module docstring.

    load_g:          g of water poured in this episode (0 / 150 / 250 / 350 in the paper's eval)
    random_rate:     draw the pour duration per seed from `duration_range` s; else `nominal_duration`
    pour_start:      s, when the pour begins
    time_limit:      s, episode length (the pour ends at least `hold_after` s before it)
    slip_limit_mm:   relative motion above which a held bottle counts as slipped
    bottle:          object registry name of the bottle
    palm_friction:   None (the hand model's own), or another palm-bottle friction
    source:          where the LEAP model comes from ("builtin" or "menagerie", hands.models)
    """

    name = "bottle_hold"
    hand_name = "leap"
    object_name = BOTTLE
    wrist_start_quat = tuple(LATERAL_QUAT)

    def __init__(
        self,
        load_g: float = 250.0,
        random_rate: bool = True,
        pour_start: float = 4.5,
        time_limit: float = 15.0,
        duration_range: tuple[float, float] = (3.0, 7.5),
        nominal_duration: float = 5.0,
        hold_after: float = 2.0,
        slip_limit_mm: float = 5.0,
        bottle: str = "water_bottle",
        palm_friction: float | None = None,
        physics_hz: float = 600.0,
        noise: bool = True,
        source: str = "builtin",
    ):
        if load_g < 0:
            raise BottleHoldError(f"bottle_hold: load_g must be >= 0, got {load_g}")
        lo, hi = duration_range
        if not 0 < lo <= hi:
            raise BottleHoldError(f"bottle_hold: duration_range must be 0 < lo <= hi, got {duration_range}")
        latest = pour_start + max(hi, nominal_duration) + hold_after
        if latest > time_limit + 1e-9:
            raise BottleHoldError(
                f"bottle_hold: the pour may end at {pour_start} + {max(hi, nominal_duration)} s, "
                f"less than hold_after = {hold_after} s before time_limit = {time_limit} s"
            )
        self.load_g = float(load_g)
        self.random_rate = random_rate
        self.pour_start = pour_start
        self.time_limit = time_limit
        self.duration_range = duration_range
        self.nominal_duration = nominal_duration
        self.slip_limit_mm = slip_limit_mm
        self.obj = get_object(bottle)
        self.palm_friction = palm_friction
        self.wrist_start_pos = tuple(self.grasp_wrist(np.array([0.0, 0.0]))[0] + [0.0, -0.06, 0.0])
        self._build(physics_hz=physics_hz, noise=noise, source=source)
        self.bound = self.objects[BOTTLE]
        self.empty_core_kg = self.bound.base_mass
        self.reset(0)

    # --- geometry (visible quantities, shared with the operators) ---------------
    def grasp_wrist(self, bottle_xy: np.ndarray, lift: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Wrist pose (pos (3,), quat (4,)) for a lateral grasp of the bottle standing at `bottle_xy`."""
        off_z = FINGER_RADIUS + self.obj.size[0] + PALM_GAP  # palm side = world +y
        pos = np.array([bottle_xy[0] - GRASP_X, bottle_xy[1] - off_z, self.obj.half_height + lift])
        return pos, LATERAL_QUAT.copy()

    def poured_g_at(self, t: float) -> float:
        """g of water in the bottle at time t (s) under this episode's schedule."""
        return float(min(self.load_g, self.rate_gps * max(0.0, t - self.pour_start)))

    # --- HandObjectScene hooks ------------------------------------------------------
    def _add_objects(self, mjspec) -> list[PlacedObject]:
        # Sparse constraint Jacobians: the same solution as dense (MuJoCo picks dense below nv = 60),
        # but the wrapped grasp's ~30 contacts each touch one finger chain and the bottle, and the
        # sparse Newton solver uses that (about a third off the step here).
        mjspec.option.jacobian = mujoco.mjtJacobian.mjJAC_SPARSE
        placed = add_object(
            mjspec, self.obj, BOTTLE, [0, 0, self.obj.half_height], physics_hz=self.physics_hz
        )
        if self.palm_friction is None:
            return [placed]
        # Optionally a palm of another friction than the hand model's: its geoms then meet the
        # bottle through explicit pairs.
        for body in (placed.core_body, *placed.pad_bodies):
            mjspec.add_exclude(bodyname1=PALM_BODY, bodyname2=body)
        geoms = [f"{BOTTLE}_core"] + [f"{b}_geom" for b in placed.pad_bodies]
        for palm in palm_geoms(mjspec):
            for geom in geoms:
                pair = mjspec.add_pair(geomname1=palm, geomname2=geom)
                pair.condim = 3
                pair.friction = [self.palm_friction, self.palm_friction, 0.005, 0.0001, 0.0001]
        return [placed]

    def _place(self, rng: np.random.Generator) -> None:
        xy = rng.uniform(-0.01, 0.01, 2)
        pos, quat = self.grasp_wrist(xy)
        target = self.model.body(WRIST_TARGET).id
        self.model.body_pos[target] = pos + [0.0, -0.06, 0.0]
        self.model.body_quat[target] = quat
        self.hand.reset(seed=self.seed)  # the wrist starts at its (moved) target
        self.rest_z = self.obj.half_height + 0.0005
        self.bound.set_pose(self.data, [xy[0], xy[1], self.rest_z], yaw_quat(rng.uniform(-np.pi, np.pi)))
        duration = rng.uniform(*self.duration_range) if self.random_rate else self.nominal_duration
        self.pour_duration = float(duration)
        self.rate_gps = self.load_g / duration
        self.bound.set_core_mass(self.model, self.empty_core_kg)
        self.grasped: bool | None = None
        self.slip_ref: np.ndarray | None = None
        self.slip = 0.0
        self.fell_at: float | None = None

    def reset(self, seed: int) -> None:
        super().reset(seed)
        self._apply_water(0.0)

    def _apply_water(self, t: float) -> None:
        self.bound.set_core_mass(self.model, self.empty_core_kg + 1e-3 * self.poured_g_at(t))

    def step(self, cmd) -> np.ndarray:
        # the water poured during this tick is in before the physics runs
        self._apply_water(self.time + self.hand.dt)
        return super().step(cmd)

    def held(self) -> bool:
        """Sim state: the hand touches the bottle and the bottle is off the table."""
        up = self.bound.pos(self.data)[2] > self.rest_z + 0.005
        return self.in_hand(BOTTLE) and up and not self.on_table(BOTTLE)

    def _update(self) -> None:
        self._check_finite()
        if self.time + 1e-9 >= self.pour_start and self.grasped is None:
            self.grasped = bool(self.held() and self.bound.pos(self.data)[2] > self.rest_z + 0.01)
            self.slip_ref = self.in_wrist_frame(BOTTLE)
        if self.slip_ref is not None:
            # slip: motion along the hand's vertical axis (wrist y, the load's direction); the squeeze
            # moving the soft bottle within the grip plane is not slip
            along = float(abs(self.in_wrist_frame(BOTTLE)[1] - self.slip_ref[1]))
            self.slip = max(self.slip, along)
            # (on_table loops over the contacts in Python: asked last)
            if self.fell_at is None and self.grasped and not self.in_hand(BOTTLE) and self.on_table(BOTTLE):
                self.fell_at = self.time

    def _finished(self) -> bool:
        return self.fell_at is not None

    # --- Scene interface -------------------------------------------------------------
    def water_g(self) -> float:
        """g of water in the bottle now, read from the sim body mass."""
        return 1e3 * (float(self.model.body_mass[self.bound.body]) - self.empty_core_kg)

    def metrics(self) -> dict:
        held = self.held()
        slip_mm = 1e3 * self.slip
        if not held:
            outcome = "fell"
        elif slip_mm > self.slip_limit_mm:
            outcome = "slipped"
        else:
            outcome = "stable"
        return {
            "outcome": outcome,
            "success": outcome == "stable",
            "grasped": bool(self.grasped),
            "slip_mm": slip_mm,
            "load_g": self.load_g,
            "poured_g": self.water_g(),
            "pour_rate_gps": self.rate_gps,
            "bottle_height_m": float(self.bound.pos(self.data)[2] - self.rest_z),
            "time_s": self.time,
        }

    def observation(self) -> dict:
        obs = super().observation()
        obs["water_g"] = self.water_g()  # the water level is in plain sight
        return obs

    def goal_pose(self) -> np.ndarray:
        """(9,) the bottle's pose: position + 6D rotation."""
        return self.bound.pose9(self.data)


# --- scripted operators -------------------------------------------------------------
class LoadForceClosure(ForceClosure):
    """Demonstrator's closure: the force target rises with the water it sees poured in."""

    # N of peak contact force target per kg of bottle. 8 N/kg held only once every seen slip raised
    # the target (README, bottle section): with slip judged as the bottle sliding down through the
    # grip, 5 of 6 demos at 8 N/kg slipped more than 5 mm at 250 g; at 16 N/kg 94 of the 100
    # training demos hold, with a grip that grows over the pour (about 1.8 N empty to 5-7 N at 250 g)
    per_kg = 16.0

    def update(self, scene, view, dt):
        kg = scene.obj.mass + 1e-3 * float(view.get("water_g", 0.0))
        self.target = self.p["force_scale"] * (self.base + self.per_kg * kg)
        return super().update(scene, view, dt)

    def start(self, obj: str, s0: float = 0.0, target: float = 1.0) -> None:
        super().start(obj, s0, target)
        self.base = target


class BottleVisualClosure(VisualClosure):
    """Novice / skilled closure: the fingers are visibly clear of the bottle until the closure
    reaches `clear_until`, so the servo's tracking lag before that is not taken for contact; past
    the seen contact they close a firm `hold_margin` plus their own overshoot."""

    clear_until = 0.6  # closure units
    hold_margin = 0.3  # closure units past the seen contact that any operator adds on a bottle

    def update(self, scene, view, dt):
        if self.goal is None and self.s < self.clear_until:
            self.t += dt
            self.s += self.p["close_rate"] * dt
            return self.s
        fresh = self.goal is None
        s = super().update(scene, view, dt)
        if fresh and self.goal is not None:
            self.goal += self.hold_margin
        return s


class BottleOperator(PhaseOperator):
    """Slide the open hand beside the bottle, close round it, lift a little, hold while it fills."""

    grip_base = 0.8  # N, contact force target for the empty bottle

    def make_synergy(self, scene) -> Synergy:
        return leap_wrap_synergy(scene.hand.spec)

    def setup(self, scene) -> None:
        super().setup(scene)
        self._planned = False
        if self.privileged:
            self.closure = LoadForceClosure(self.synergy, self.p, self.dt)
        else:
            self.closure = BottleVisualClosure(self.synergy, self.p, self.dt)

    slip_tighten = 0.1  # per seen slip: the demonstrator's force target, the others' closure

    def slip_drift(self, rel: np.ndarray, ref: np.ndarray) -> float:
        """Every operator, the demonstrator too, judges slip as the bottle sliding down through the
        grip (wrist y); the wrap drawing the soft bottle toward the palm is not slip.

        The demonstrator once judged slip by the bottle's 3D drift in the hand: the draw-in after
        the lift then read as slip again and again, its force target stood at 4.25-5 times the
        load's by the end of every demo, and it squeezed at the servos' current limit through every
        pour, so its demos held no load-dependent grip (README, bottle section, has the figures)."""
        return float(abs(rel[1] - ref[1]))

    def plan(self, scene: BottleHoldScene, view: dict):
        if self._planned:
            return [Phase("carry_hold", 2.0, hand="hold", obj=BOTTLE)]
        self._planned = True
        xy = np.asarray(view[f"{BOTTLE}_pos"])[:2]
        grasp, quat = scene.grasp_wrist(xy)
        lift = self.rng.uniform(0.025, 0.04)
        return [
            Phase("insert", 0.8, grasp, quat, hand="pre"),
            Phase("close", 1.4, grasp, quat, hand="close", obj=BOTTLE, target=self.grip_base),
            Phase("carry_lift", 0.8, grasp + [0.0, 0.0, lift], quat, hand="hold", obj=BOTTLE),
        ]


class BottleDemonstrator(BottleOperator):
    name = "demonstrator"
    privileged = True


class BottleNovice(BottleOperator):
    name = "novice"


class BottleSkilled(BottleOperator):
    name = "skilled"


OPERATORS: dict[str, type[Operator]] = {
    "demonstrator": BottleDemonstrator,
    "novice": BottleNovice,
    "skilled": BottleSkilled,
}
