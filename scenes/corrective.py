"""Corrective demonstrators for the grasp set: people who push in, see what happens and back off.

The paper learns the CRP from demonstrations "corrected through visual feedback": an operator closes
on an object, sees it give, slip or hold, and adjusts the command. The CRP label is only worth
learning if the demos hold those corrections (DESIGN.md). This module gives the grasp scenes a family
of such operators, drawn per episode from ranges wider than the evaluation novice and skilled
(`STYLE`), and two recipes for what is recorded:

- recipe "human" (the paper's): the operator's own command is executed and recorded. A person closes
  at their own rate, slows when they see the fingers near the object (`visible_gap`), pushes past the
  contact they see by an overshoot of their own, watches the object's dent (`visible_squash`, what a
  person sees of a soft object's wall giving) and its permanent damage with a reaction delay, backs
  off to a holding level, tightens after a seen slip and now and then eases off in contact and closes
  again. Nothing privileged: only `scene.observation()`, the visible gap and the visible dent, all
  seen through the operator's delay line.
- recipe "split" (the stronger variant): the same person's command is the *intent* stream, recorded as
  `intent`; what is executed and recorded as the CRP label (`action`) is that intent corrected by a
  privileged force limiter (`ForceLimiter`, the stand-in for a careful person's judgement of squeeze,
  as the scripted demonstrator's force regulation is): it follows the intent in free space and while
  opening, and in contact regulates each digit group's contact force to the object's grip target,
  never closing further than the intent and never leading the measured closure by more than
  `LEAD_MAX` (anti-windup near the torque limit). A model trained with v from `intent` then learns
  "keep closing in contact" -> "hold at the force the object needs".
- recipe "push" (split plus disturbance injection, `PushDisturbance`): the split recipe's person and
  labels, but in contact the executed closure is now and then pushed past the label (rise, hold,
  ease; the label holds meanwhile), so the demos also hold over-pressed states, their current, and
  the reference the hold needs: what a model meets when it runs ahead of the operator at contact.

Neither recipe gives a model privileged data: the model sees q, current and the intent velocity.
"""

from __future__ import annotations

import mujoco
import numpy as np

from scenes.base import OperatorCommand
from scenes.operators import ClosureController, Style, digit_force_rates

# The family: every range is wider than (or as wide as) both evaluation operators' (scenes.operators).
STYLE = Style(
    speed=(0.8, 1.2),
    delay=(0.15, 0.3),  # s, perception / reaction delay (the 150-300 ms)
    noise=(0.0, 0.015),
    close_rate=(0.4, 1.6),  # closure units per s in free space
    overshoot=(0.0, 0.8),  # closure units pushed past the contact they see
    correct=(0.1, 0.5),  # s before reacting to a seen slip
    force_gain=(0.8, 1.2),
    force_scale=(0.8, 1.1),
)
# Ranges of the person-specific extras, drawn with the style.
EXTRAS = {
    "slow_zone": (0.01, 0.04),  # m: gap below which they slow down
    "squeeze_rate": (0.15, 0.5),  # closure units per s once they see the contact (x 0.5 if fragile)
    "slow_factor": (0.15, 0.7),  # x close_rate near the object
    "back_rate": (0.5, 2.5),  # closure units per s when backing off
    "hold_band": (0.6, 0.9),  # x tolerance: how far back they ease a dent
    "tol_fragile": (0.003, 0.0055),  # m of dent they accept on an object they know is fragile
    "tol_other": (0.003, 0.007),  # m on other soft objects
    "p_release": (0.0, 1.0),  # drawn u; a release leg happens when u < P_RELEASE
    "release_depth": (0.04, 0.15),  # closure units
    "release_at": (0.2, 1.2),  # s into the hold
}
P_RELEASE = 0.35
SPLIT_OVERSHOOT = (0.25, 0.8)  # closure units: the split recipe's intent pushes in far enough for any object
LEAD_MAX = 0.3  # closure units: the corrector's command never leads the measured closure by more
GAP_CAP = 0.05  # m, gaps beyond this all look "far"
MIN_RATE = 0.25  # closure units per s: nobody closes slower than this
CLOSE_PATIENCE = 4.5  # s: how long they keep closing before they lift whatever they have
TOUCH_GAP = 0.0008  # m: a gap this small is seen as touching

# recipe "push" (PushDisturbance): how often, how far and how long the executed closure is pushed in
PUSH_P_EPISODE = 0.8  # share of episodes with pushes
PUSH_RATE = 0.8  # pushes per s of contact (a Poisson start, one push at a time)
PUSH_AMP = (0.03, 0.25)  # closure units past the corrected command
PUSH_RISE = (0.1, 0.3)  # s
PUSH_HOLD = (0.1, 0.5)  # s
PUSH_EASE = (0.1, 0.4)  # s


def draw_extras(rng: np.random.Generator) -> dict[str, float]:
    return {k: float(rng.uniform(*v)) for k, v in EXTRAS.items()}


def visible_gap(scene, name: str) -> float:
    """m, the smallest distance between the hand and object `name` (capped at GAP_CAP): what a person
    sees of how close the fingers are. Geometry only, no contact forces."""
    m, d = scene.model, scene.data
    cache = scene.__dict__.setdefault("_gap_geoms", {})
    if name not in cache:
        hand = np.flatnonzero(np.isin(m.geom_bodyid, scene.hand_bodies))
        hand = hand[m.geom_contype[hand] | m.geom_conaffinity[hand] > 0]
        cache[name] = (hand, scene.objects[name].geoms)
    hand, obj = cache[name]
    fromto = np.zeros(6)
    best = GAP_CAP
    for a in hand:
        for b in obj:
            best = min(best, mujoco.mj_geomDistance(m, d, int(a), int(b), best, fromto))
    return float(max(best, 0.0))


def visible_squash(scene, name: str) -> float:
    """m, how far the object's wall is dented in (elastic + permanent), 0 on rigid objects."""
    c = scene.objects[name].compression(scene.data)
    return float(c.max()) if c.size else 0.0


class HumanClosure(ClosureController):
    """A person's closure of the whole hand (scalar s), from what they see (see the module docstring).

    `view` must carry `gap` (m) and `squash` (m) of the grasped object besides the scene observation.
    `fragile`: whether the person knows the object for a fragile one (a foam cup, a grape).
    """

    STALL_WINDOW = 0.1  # s
    STALL_RATE = 0.5  # x the commanded speed: slower than this, a finger is seen to stop

    def __init__(self, synergy, params, dt, extras: dict[str, float], fragile: bool, watch_dent: bool = True):
        super().__init__(synergy, params, dt)
        self.x = extras
        self.fragile = fragile
        self.tol = extras["tol_fragile"] if fragile else extras["tol_other"]
        # recipe "split": the corrector regulates the squeeze, so the person's hand need not ease a dent
        self.watch_dent = watch_dent

    def start(self, obj: str, s0: float = 0.0, target: float = 1.0) -> None:
        super().start(obj, s0)
        self.mode = "approach"
        self.goal: float | None = None
        self.hold_s: float | None = None
        self.t = 0.0
        self.t_hold = 0.0
        self.seen_q: list[np.ndarray] = []
        self.seen_moving = False
        self.max_set = 0.0
        self.released = False
        self.release_goal: float | None = None

    def settled(self) -> bool:
        return self.mode == "hold" and self.t_hold > 0.3

    def _rate(self, view) -> float:
        """closure units per s: slowed near the object on the way in; a person who watches the object
        squeezes at their squeeze rate once in contact (gentler on one they know is fragile); one who
        leaves the squeeze to a corrector (recipe "split") keeps closing at their own rate."""
        if self.mode == "approach":
            near = float(view["gap"]) < self.x["slow_zone"]
            return max(MIN_RATE, self.p["close_rate"] * (self.x["slow_factor"] if near else 1.0))
        if not self.watch_dent:
            return self.p["close_rate"]
        return self.x["squeeze_rate"] * (0.5 if self.fragile else 1.0)

    def _contact_seen(self, view, rate: float) -> bool:
        # a person watching the object sees a graze or a dent; one who leaves the squeeze to the
        # corrector (recipe "split") closes until the hand visibly stops
        if self.watch_dent and (float(view["gap"]) <= TOUCH_GAP or float(view["squash"]) > 3e-4):
            return True
        q = np.asarray(view["hand_q"], dtype=np.float64)
        self.seen_q.append(q)
        n = max(2, int(round(self.STALL_WINDOW / self.dt)) + 1)
        if len(self.seen_q) < n or rate <= 0:
            return False
        syn = self.synergy
        moved = syn.closure_of(self.seen_q[-1]) - syn.closure_of(self.seen_q[-n])
        closure_speed = moved / ((n - 1) * self.dt)
        # the hand was seen closing freely and has visibly stopped while the command still closes
        if closure_speed > self.STALL_RATE * rate:
            self.seen_moving = True
        return self.seen_moving and closure_speed < self.STALL_RATE * rate

    def update(self, scene, view: dict, dt: float) -> float:
        self.t += dt
        damage = float(np.asarray(view.get("deformation", 0.0)).max(initial=0.0))
        squash = max(0.0, float(view["squash"]) - damage)  # the dent that springs back, as they see it
        rate = self._rate(view)
        if self.mode == "approach":
            self.s += rate * dt
            if self._contact_seen(view, rate) or self.s > 2.0:
                seen = self.synergy.closure_of(np.asarray(view["hand_q"], dtype=np.float64))
                self.goal = max(self.s, seen + self.p["overshoot"])
                self.mode = "push"
        if self.mode == "push":
            self.s = min(self.goal, self.s + rate * dt)
            if self.s >= self.goal - 1e-9:
                self.mode, self.hold_s = "hold", self.s
        # what they see of the object: a dent past their tolerance, or new damage -> back off
        too_much = self.watch_dent and (squash > self.tol or damage > self.max_set + 1e-4)
        self.max_set = max(self.max_set, damage)
        if self.mode in ("push", "hold") and too_much:
            self.mode = "back"
        if self.mode == "back":
            self.s -= self.x["back_rate"] * dt
            if squash <= self.x["hold_band"] * self.tol and damage <= self.max_set + 1e-4:
                self.mode, self.hold_s = "hold", self.s
        if self.mode == "hold":
            self.t_hold += dt
            if self.tighten > 0:  # a seen slip (PhaseOperator._watch_slip): close a little more
                self.hold_s += self.tighten
                self.tighten = 0.0
            self._release_leg(dt)
            step = self.x["back_rate"] * dt if self.s > self.hold_s else rate * dt
            self.s = self.s + np.clip(self.hold_s - self.s, -step, step)
        self.s = max(self.s, 0.0)
        return self.s

    def _release_leg(self, dt: float) -> None:
        """Ease off in contact by release_depth once, then close back to the hold."""
        x = self.x
        if self.released or x["p_release"] >= P_RELEASE or self.t_hold < x["release_at"]:
            return
        if self.release_goal is None:
            self.release_goal = self.hold_s
            self.hold_s = max(0.0, self.hold_s - x["release_depth"])
        elif abs(self.s - self.hold_s) < 1e-3:
            self.hold_s, self.released = self.release_goal, True


class ForceLimiter:
    """The split recipe's privileged corrector: intent u (2,) -> executed closure r (2,), per digit
    group (fingers, thumb), see the module docstring. Reads `scene.digit_forces` (privileged)."""

    def __init__(self, params: dict[str, float], target: float, dt: float):
        self.p, self.dt = params, dt
        self.target = target * params["force_scale"]
        self.r = np.zeros(2)
        self.touched = np.zeros(2, bool)
        self.tighten = 0.0
        self.hold_ticks = 0

    def settled(self) -> bool:
        """Both sides at the target force (within 30 %) for 0.3 s."""
        return self.hold_ticks >= int(0.3 / self.dt)

    def update(self, scene, obj: str, u: np.ndarray, s_meas: np.ndarray) -> np.ndarray:
        u = np.broadcast_to(np.asarray(u, dtype=np.float64), (2,))
        forces = np.asarray(scene.digit_forces(obj))  # privileged: N, fingers / thumb
        target = self.target * (1.0 + self.tighten)
        self.touched, rates, holding = digit_force_rates(forces, self.touched, target, self.p["force_gain"])
        regulated = np.minimum(self.r + rates * self.dt, np.asarray(s_meas) + LEAD_MAX)  # anti-windup
        self.r = np.where(self.touched, regulated, u)  # a side not yet touching follows the intent
        self.r = np.maximum(np.minimum(self.r, u), 0.0)  # never beyond the intent; opening follows it
        self.hold_ticks = self.hold_ticks + 1 if holding else 0
        # a side that opened off the object waits for contact again
        self.touched &= ~((forces < 0.02) & (self.r < u - 0.2))
        return self.r.copy()

    def hold(self, u: np.ndarray) -> np.ndarray:
        """A push is being executed (recipe "push"): keep the corrected closure where it was, never
        beyond the intent, without reading the push's extra force, so the label stays the
        reference the hold needs."""
        u = np.broadcast_to(np.asarray(u, dtype=np.float64), (2,))
        self.r = np.maximum(np.minimum(self.r, u), 0.0)
        return self.r.copy()


class PushDisturbance:
    """Recipe "push" (DART-style disturbance injection, Laskey et al. 2017): while a digit group
    touches the object, now and then the executed closure is pushed past the corrected command by a
    drawn amount (a novice squeezing before the correction catches up: rise, hold, ease), while the
    recorded label stays the corrector's command. The demos then hold states the hand is pressed
    harder than it should be, whose current shows it, labelled with where the reference belongs;
    and the executed command is no longer the label, so rebuilding the last command from q and the
    current and adding the intent (issue 13, cause 1) no longer reproduces the label."""

    def __init__(self, rng: np.random.Generator | None, dt: float):
        """rng None: never pushes (the other recipes)."""
        self.rng, self.dt = rng, dt
        self.active = rng is not None and rng.uniform() < PUSH_P_EPISODE
        self.t = -1.0  # s into the current push; < 0: none
        self.shape = (0.0, 0.0, 0.0, 0.0)  # amplitude, rise, hold, ease

    def update(self, touching: bool) -> float:
        """Closure units to add to the executed command this tick."""
        if not self.active:
            return 0.0
        if self.t < 0.0:
            if not touching or self.rng.uniform() >= self.dt * PUSH_RATE:
                return 0.0
            ranges = (PUSH_AMP, PUSH_RISE, PUSH_HOLD, PUSH_EASE)
            self.shape = tuple(float(self.rng.uniform(*r)) for r in ranges)
            self.t = 0.0
        amp, rise, hold, ease = self.shape
        self.t += self.dt
        if self.t < rise:
            return amp * self.t / rise
        if self.t < rise + hold:
            return amp
        if self.t < rise + hold + ease:
            return amp * (1.0 - (self.t - rise - hold) / ease)
        self.t = -1.0
        return 0.0


def corrective_command(
    q_cmd: np.ndarray, intent: np.ndarray, wrist_pos, wrist_quat, q_exec: np.ndarray | None = None
) -> OperatorCommand:
    return OperatorCommand(
        q_cmd=np.asarray(q_cmd, dtype=np.float64).copy(),
        wrist_pos=np.asarray(wrist_pos, dtype=np.float64).copy(),
        wrist_quat=np.asarray(wrist_quat, dtype=np.float64).copy(),
        intent=np.asarray(intent, dtype=np.float64).copy(),
        q_exec=None if q_exec is None else np.asarray(q_exec, dtype=np.float64).copy(),
    )
