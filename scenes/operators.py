"""Shared machinery of the scripted operators that stand in for people.

An operator produces (q_cmd, wrist_pos, wrist_quat) at the control rate.
Three kinds, as in the paper, where demonstrators and evaluation users were
different people:

- `demonstrator` (privileged): closes until contact, then keeps correcting the
  closure so the largest hand-object contact force sits at an object-specific
  target (below the yield force of fragile objects, enough to hold heavy
  ones); it tightens when the object slips. The privileged contact force
  stands in for the person's visual judgement of squeeze, so its recorded
  q_cmd (the CRP label) settles at a contact-dependent depth: deeper into
  soft objects, shallower on stiff ones.
- `novice` / `skilled` (evaluation, never privileged): see only what a person
  sees (`scene.observation()`: joint positions, object poses, visible
  deformation), with a reaction delay. They close until the fingers visibly
  stop, then keep going by an overshoot (novice: deep, skilled: small) and
  back off only after they *see* damage or tighten after they see slip.

Building blocks here: `Style` (per-kind parameter ranges, drawn per episode
from the seed), `Synergy` (the grasp shape: q(s) = pre + s * direction),
`min_jerk` waypoint interpolation, `Delay` (observation delay line),
`ClosureController` subclasses (force-regulated vs. visual overshoot) and the
`TaskOperator` base that the scene modules subclass with their scripts.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from hands.spec import HandSpec
from scenes.base import Operator, OperatorCommand, Scene

G = 9.81


# --- parameters -----------------------------------------------------------------
@dataclass(frozen=True)
class Style:
    """Ranges (lo, hi) an operator kind draws its episode parameters from (uniform).

    speed:      x, multiplies the wrist motion speed (1 = nominal phase durations)
    delay:      s, reaction delay of what the operator sees
    noise:      rad, std of the slow (smoothed) hand-command noise
    close_rate: closure units per s while closing in free space
    overshoot:  closure units beyond visible contact (visual operators)
    correct:    s, extra time before a visual operator reacts to damage or slip
    force_gain: closure units per N per s (demonstrator's correction gain)
    """

    speed: tuple[float, float] = (0.9, 1.2)
    delay: tuple[float, float] = (0.1, 0.2)
    noise: tuple[float, float] = (0.0, 0.01)
    close_rate: tuple[float, float] = (0.8, 1.2)
    overshoot: tuple[float, float] = (0.0, 0.0)
    correct: tuple[float, float] = (0.0, 0.0)
    force_gain: tuple[float, float] = (0.8, 1.2)
    force_scale: tuple[float, float] = (0.9, 1.1)  # x, demonstrator's target force

    def draw(self, rng: np.random.Generator) -> dict[str, float]:
        return {k: float(rng.uniform(*getattr(self, k))) for k in self.__dataclass_fields__}


STYLES: dict[str, Style] = {
    "demonstrator": Style(),
    "novice": Style(
        speed=(0.8, 1.0), delay=(0.25, 0.4), noise=(0.005, 0.02), overshoot=(0.45, 0.7), correct=(0.8, 1.5)
    ),
    "skilled": Style(
        speed=(0.9, 1.1), delay=(0.12, 0.2), noise=(0.0, 0.01), overshoot=(0.1, 0.2), correct=(0.2, 0.4)
    ),
}


@dataclass(frozen=True)
class Synergy:
    """A grasp shape: q(s) = clip(pre + s * direction), closure s >= 0 (s = 0: pre-shape)."""

    pre: np.ndarray  # (n,) rad
    direction: np.ndarray  # (n,) rad per unit closure

    def __call__(self, spec: HandSpec, s: float) -> np.ndarray:
        return spec.clip(self.pre + s * self.direction)

    def closure_of(self, q: np.ndarray) -> float:
        """The closure that best explains measured q (n,), least squares along `direction`."""
        d = self.direction
        return float((q - self.pre) @ d / (d @ d))


def leap_wrap_synergy(spec: HandSpec, ring: bool = True) -> Synergy:
    """LEAP wrap: thumb swung under the palm, fingers curl toward it (palm normal wrist -z)."""
    pre = np.zeros(spec.n_joints)
    direction = np.zeros(spec.n_joints)
    pre[spec.joint_index("thumb_cmc")] = 1.5
    fingers = ("index", "middle", "ring") if ring else ("index", "middle")
    for f in fingers:
        for j, v in (("mcp_fwd", 1.0), ("pip", 0.9), ("dip", 0.6)):
            direction[spec.joint_index(f"{f}_{j}")] = v
    direction[spec.joint_index("thumb_mcp")] = 0.8
    direction[spec.joint_index("thumb_ip")] = 0.8
    return Synergy(pre, direction)


# --- trajectories -----------------------------------------------------------------
def min_jerk(a: np.ndarray, b: np.ndarray, u: float) -> np.ndarray:
    """Minimum-jerk blend from a to b at phase u in [0, 1]."""
    u = min(max(u, 0.0), 1.0)
    w = u * u * u * (10 - 15 * u + 6 * u * u)
    return a + (b - a) * w


class Delay:
    """A delay line: `push(x)` then `get()` returns what was pushed `steps` ticks ago (or the oldest)."""

    def __init__(self, steps: int):
        self.buf: deque = deque(maxlen=max(1, steps + 1))

    def push(self, x) -> None:
        self.buf.append(x)

    def get(self):
        return self.buf[0]


class SlowNoise:
    """Smoothed Gaussian noise (n,) rad: an operator's hand does not jitter at 30 Hz."""

    def __init__(self, rng: np.random.Generator, n: int, std: float, alpha: float = 0.1):
        self.rng, self.std, self.alpha = rng, std, alpha
        self.x = np.zeros(n)

    def __call__(self) -> np.ndarray:
        # an AR(1) process whose stationary std is `std`
        k = np.sqrt(1 - (1 - self.alpha) ** 2)
        self.x = (1 - self.alpha) * self.x + k * self.std * self.rng.standard_normal(self.x.size)
        return self.x


# --- closure control ----------------------------------------------------------------
DIGIT_TOUCH = 0.25  # x target: force of a side waiting for the other one
DIGIT_COUPLED = 1.0  # x goal: above this on either side, both sides ease off
DIGIT_BACKOFF = 3.0  # x gain when easing off (a person relaxes faster than they squeeze)


def digit_force_rates(
    forces: np.ndarray, touched: np.ndarray, target: float, force_gain: float
) -> tuple[np.ndarray, np.ndarray, bool]:
    """One tick of per-digit force regulation (fingers, thumb), shared by the demonstrator's
    closure and the corrective force limiter. forces (2,) N (privileged); touched (2,) bool so far.

    A side that has touched holds a light touch (DIGIT_TOUCH x target) until the other side
    touches too (one side alone would shove the object off its support), then both regulate to
    the target: closure rate = force_gain * (goal - F) / target, clipped to [-1.5, 0.6] 1/s,
    DIGIT_BACKOFF x faster when easing off; squeezing one side loads the other, so once either
    side is over the goal both back off from the larger force.
    Returns (touched (2,), rates (2,) 1/s, meaningful where touched; holding: both sides within
    30 % of the target)."""
    touched = touched | (forces > 0.1 * target)
    both = bool(touched.all())
    goal = target if both else DIGIT_TOUCH * target
    peak = float(forces.max())
    err = (goal - (np.full(2, peak) if peak > DIGIT_COUPLED * goal else forces)) / target
    gain = force_gain * np.where(err < 0, DIGIT_BACKOFF, 1.0)
    rates = np.clip(gain * err, -1.5, 0.6)
    holding = both and bool(np.all(np.abs(forces - target) < 0.3 * target))
    return touched, rates, holding


class ClosureController:
    """Decides the grasp closure s each tick while the operator wants to hold.

    `start(...)` begins a grasp; `update(scene, view, dt) -> s`. Subclasses
    implement the operator's way of judging squeeze.
    """

    def __init__(self, synergy: Synergy, params: dict[str, float], dt: float):
        self.synergy, self.p, self.dt = synergy, params, dt
        self.s = 0.0

    def start(self, obj: str, s0: float = 0.0) -> None:
        self.obj, self.s = obj, s0
        self.contact = False
        self.tighten = 0.0

    def release(self) -> None:
        self.contact = False

    def settled(self) -> bool:  # a stable hold has been reached
        raise NotImplementedError

    def update(self, scene: Scene, view: dict, dt: float) -> float:
        raise NotImplementedError


class ForceClosure(ClosureController):
    """Demonstrator: regulate the peak hand-object contact force (privileged) to a target.

    target = force_scale * object target (N); closing at close_rate until any
    contact, then ds/dt = force_gain * (target - F) / target, so stiff and
    soft objects both settle in about the same time.
    """

    def start(self, obj: str, s0: float = 0.0, target: float = 1.0) -> None:
        super().start(obj, s0)
        self.target = target * self.p["force_scale"]
        self.hold_ticks = 0

    def settled(self) -> bool:
        return self.hold_ticks >= int(0.3 / self.dt)

    def update(self, scene: Scene, view: dict, dt: float) -> float:
        force = scene.contact_force(self.obj)  # privileged: N, largest hand contact on the object
        target = self.target * (1.0 + self.tighten)
        if not self.contact:
            self.s += self.p["close_rate"] * dt
            self.contact = force > 0.1 * target
        else:
            err = (target - force) / target
            self.s += float(np.clip(self.p["force_gain"] * err, -1.5, 0.6)) * dt
        self.hold_ticks = self.hold_ticks + 1 if abs(force - target) < 0.3 * target else 0
        self.s = max(self.s, 0.0)
        return self.s


class VisualClosure(ClosureController):
    """Novice / skilled: close until the fingers visibly stop, then push on by `overshoot`.

    Sees only the delayed observation: measured joints (a stalled finger),
    visible deformation (backs off after `correct` s) and visible slip
    (tightens after `correct` s).
    """

    def start(self, obj: str, s0: float = 0.0, target: float = 1.0) -> None:
        super().start(obj, s0)
        self.s_contact = None
        self.goal = None
        self.seen_damage_at = None
        self.backed_off = False
        self.t = 0.0

    def settled(self) -> bool:
        return self.goal is not None and self.s >= self.goal - 1e-6 and self.t > 0.3

    def update(self, scene: Scene, view: dict, dt: float) -> float:
        self.t += dt
        spec = scene.hand.spec
        q_seen = np.asarray(view["hand_q"])
        lag = self.s - self.synergy.closure_of(q_seen)  # visibly: fingers stay behind the command
        if self.goal is None:
            self.s += self.p["close_rate"] * dt
            if lag > 0.15 or self.s > 2.0:
                self.s_contact = self.synergy.closure_of(q_seen)
                self.goal = self.s_contact + self.p["overshoot"]
        else:
            step = self.p["close_rate"] * dt
            self.s = min(self.goal, self.s + step) if self.s < self.goal else max(self.goal, self.s - step)
        if self.goal is not None:
            damage = float(np.asarray(view.get("deformation", 0.0)).max(initial=0.0)) > 0.0
            if damage and self.seen_damage_at is None:
                self.seen_damage_at = self.t
            if (
                self.seen_damage_at is not None
                and not self.backed_off
                and self.t - self.seen_damage_at > self.p["correct"]
            ):
                self.goal = self.s_contact + 0.3 * self.p["overshoot"]
                self.backed_off = True
            if self.tighten > 0:
                self.goal += self.tighten
                self.tighten = 0.0
        del spec
        return self.s


CLOSURES: dict[str, type[ClosureController]] = {
    "demonstrator": ForceClosure,
    "novice": VisualClosure,
    "skilled": VisualClosure,
}


# --- the operator base ----------------------------------------------------------------
class TaskOperator(Operator):
    """Base of every scripted operator: episode parameters, delay, noise and smoothing.

    Subclasses set `name` (a key of STYLES) and implement `script(scene, view)
    -> (s_or_q, wrist_pos, wrist_quat)`; `view` is the delayed
    `scene.observation()`. The closure controller `self.closure` is ready for
    them. Deterministic given (scene reset seed, operator seed).
    """

    name = "demonstrator"
    smoothing = 0.35  # EMA weight of the new wrist target per tick
    style: Style | None = None  # the kind's parameter ranges; None: STYLES[name]
    privileged_kind = False  # besides the demonstrator, a kind that reads privileged sim data
    draws_as: str | None = None  # a variant drawn as this kind: the same person for the same seed

    def reset(self, scene: Scene, seed: int) -> None:
        self.privileged = self.name == "demonstrator" or self.privileged_kind
        self.rng = np.random.default_rng([seed, 7919, len(self.draws_as or self.name)])
        self.p = (self.style or STYLES[self.name]).draw(self.rng)
        spec = scene.hand.spec
        self.dt = 1.0 / spec.control_hz
        self.delay = Delay(int(round(self.p["delay"] / self.dt)))
        self.noise = SlowNoise(self.rng, spec.n_joints, self.p["noise"])
        self.wrist_pos, self.wrist_quat = scene.hand.wrist_target()
        self.q_cmd = np.asarray(spec.open_pose, dtype=np.float64)
        self.t = 0.0
        self.setup(scene)

    def setup(self, scene: Scene) -> None:
        """Subclass hook after the common reset."""

    def script(self, scene: Scene, view: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        raise NotImplementedError

    def act(self, scene: Scene) -> OperatorCommand:
        self.delay.push(scene.observation())
        view = self.delay.get()
        q, pos, quat = self.script(scene, view)
        spec = scene.hand.spec
        self.q_cmd = spec.clip(np.asarray(q, dtype=np.float64) + self.noise())
        a = self.smoothing
        self.wrist_pos = (1 - a) * self.wrist_pos + a * np.asarray(pos, dtype=np.float64)
        quat = np.asarray(quat, dtype=np.float64)
        if quat @ self.wrist_quat < 0:  # same hemisphere before blending
            quat = -quat
        blended = (1 - a) * self.wrist_quat + a * quat
        self.wrist_quat = blended / np.linalg.norm(blended)
        self.t += self.dt
        return OperatorCommand(
            q_cmd=self.q_cmd.copy(), wrist_pos=self.wrist_pos.copy(), wrist_quat=self.wrist_quat.copy()
        )


def make_closure(kind: str, synergy: Synergy, params: dict[str, float], dt: float) -> ClosureController:
    return CLOSURES[kind](synergy, params, dt)


# --- phase scripts --------------------------------------------------------------------
@dataclass
class Phase:
    """One segment of a script: move the wrist to `wrist` (m, world) while the hand does `hand`.

    hand: "pre" (blend to the synergy's pre-shape), "close" (start a grasp of
    `obj` and run the closure controller; ends early once settled), "hold"
    (keep running the closure controller), "open" (blend the closure to 0),
    "free" (q given by `q`).
    duration: s at speed 1 (divided by the episode's speed).
    """

    name: str
    duration: float
    wrist: np.ndarray | None = None
    quat: np.ndarray | None = None
    hand: str = "hold"
    obj: str | None = None
    target: float = 1.0  # N, contact force target for "close" (demonstrator)
    q: np.ndarray | None = None


class PhaseOperator(TaskOperator):
    """A TaskOperator that plays queued `Phase`s; subclasses implement `plan(scene, view)`.

    `plan` returns the next list of phases, or None when the task script is
    over (the operator then holds still). Slip checks: while a phase's name
    starts with "carry" the operator compares the object's position in the
    wrist frame (seen with its delay) with where it was at the lift and
    tightens the grasp after a visible drift of SLIP_SEEN m.
    """

    SLIP_SEEN = 0.004  # m
    slip_tighten: float | None = None  # added to closure.tighten per seen slip; None: by kind

    def setup(self, scene: Scene) -> None:
        self.slips = 0
        self.synergy = self.make_synergy(scene)
        # kinds outside CLOSURES (scenes.corrective) set their own closure in their setup
        self.closure = (
            make_closure(self.name, self.synergy, self.p, self.dt) if self.name in CLOSURES else None
        )
        self.queue: list[Phase] = []
        self.phase: Phase | None = None
        self.finished = False
        self.s_open_from = 0.0
        self.hold_ref = None
        self.slip_seen_at = None

    def make_synergy(self, scene: Scene) -> Synergy:
        return leap_wrap_synergy(scene.hand.spec)

    def plan(self, scene: Scene, view: dict) -> list[Phase] | None:
        raise NotImplementedError

    def _next_phase(self, scene: Scene, view: dict) -> None:
        if not self.queue and not self.finished:
            nxt = self.plan(scene, view)
            if nxt is None:
                self.finished = True
            else:
                self.queue.extend(nxt)
        if not self.queue:
            self.phase = None
            return
        self.phase = self.queue.pop(0)
        self.phase_t = 0.0
        self.phase_from = self.wrist_pos.copy()
        self.phase_from_quat = self.wrist_quat.copy()
        self.q_from = self.q_cmd.copy()
        ph = self.phase
        if ph.hand == "close":
            self.closure.start(ph.obj, 0.0, target=ph.target)
        if ph.hand == "open":
            self.s_open_from = self.closure.s

    def script(self, scene: Scene, view: dict):
        if self.phase is None or self._phase_over():
            self._next_phase(scene, view)
        ph = self.phase
        spec = scene.hand.spec
        if ph is None:  # script over: stay where we are, hand as it is
            return self.q_cmd, self.wrist_pos, self.wrist_quat
        self.phase_t += self.dt
        u = self.phase_t / max(ph.duration / self.p["speed"], self.dt)
        pos = self.phase_from if ph.wrist is None else min_jerk(self.phase_from, ph.wrist, u)
        quat = self.phase_from_quat if ph.quat is None else min_jerk(self.phase_from_quat, ph.quat, u)
        if ph.hand == "pre":
            q = min_jerk(self.q_from, self.synergy(spec, 0.0), u)
        elif ph.hand == "free":
            q = min_jerk(self.q_from, ph.q, u)
        elif ph.hand == "open":
            self.closure.s = self.s_open_from * (1 - min(u, 1.0))
            q = self.synergy(spec, self.closure.s)
        else:
            self._watch_slip(scene, view, ph)
            q = self.synergy(spec, self.closure.update(scene, view, self.dt))
        return q, pos, quat

    def _phase_over(self) -> bool:
        ph = self.phase
        t_end = ph.duration / self.p["speed"]
        if ph.hand == "close":
            return (self.phase_t >= 0.4 and self.closure.settled()) or self.phase_t >= t_end
        return self.phase_t >= t_end

    def slip_drift(self, rel: np.ndarray, ref: np.ndarray) -> float:
        """m: how far the object has moved in the wrist frame since `ref`, as this operator judges
        slip (here: any direction)."""
        return float(np.linalg.norm(rel - ref))

    def _watch_slip(self, scene: Scene, view: dict, ph: Phase) -> None:
        if not ph.name.startswith("carry") or ph.obj is None:
            self.hold_ref = None
            return
        rel = _in_frame(view["wrist_pos"], view["wrist_quat"], view[f"{ph.obj}_pos"])
        if self.hold_ref is None:
            self.hold_ref = rel
            return
        if self.slip_drift(rel, self.hold_ref) > self.SLIP_SEEN:
            if self.slip_seen_at is None:
                self.slip_seen_at = self.t
            if self.t - self.slip_seen_at >= self.p["correct"]:
                # tighten: demonstrator raises its force target, visual operators close further
                amount = self.slip_tighten
                if amount is None:
                    amount = 0.25 if self.privileged else 0.1
                self.closure.tighten += amount
                self.slips += 1
                self.hold_ref = rel
                self.slip_seen_at = None


def _in_frame(wrist_pos, wrist_quat, p) -> np.ndarray:
    from scenes.scene_utils import quat_to_mat

    return quat_to_mat(wrist_quat).T @ (np.asarray(p) - np.asarray(wrist_pos))
