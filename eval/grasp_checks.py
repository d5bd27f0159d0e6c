"""Closed-loop checks of a grasp assist: the figures `bench_foam` reports and `cat-studio select`
ranks teleop checkpoints by (issue "The foam cup survives").

- `idle_drift`:     the grasp scene as reset (hand open over the cup), the operator's command held
                    still for IDLE_S s under the assist: the largest |q_ref - q_cmd| of any joint
                    (and over the first 3 s). A model that holds still when the operator does stays
                    near 0.
- `contact_lead`:   of a recorded grasp, the largest lead of the reference sent over the operator's
                    command, in grasp-closure units, in the LEAD_WINDOW_S after the first hand-object
                    contact (> CONTACT_N); <= 0.02 means the model never closes ahead of the operator.
- `free_follow`:    the studio's control loop in free space (no object), the grasp slider dragged to
                    FOLLOW_TO over 3 s and let go for 3 s: the grasp closure the hand ends at. A
                    model that follows the operator ends near FOLLOW_TO (the issue's drift test's
                    other half: holding still at zero intent must not stop it following slow intent).
- `slider_episode`: the studio's path on the foam cup: the control loop on the grasp scene, the Task
                    panel's Approach, the grasp slider pushed from 0 to 1.0 over 2 s (one step per
                    tick, no regard for the cup), Lift; (deformed, lifted).

Everything here reads only what a user of the studio could read, plus the scene's ground truth
for the outcome; no assist sees privileged data.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

CONTACT_N = 0.1  # N: first contact
LEAD_WINDOW_S = 0.5
IDLE_S = 10.0
LIFTED_MM = 40.0  # the slider path's cup counts as carried 4 cm up and still touched
FOLLOW_TO = 0.7  # grasp closure the free-space drag goes to
FOLLOW_TOL = 0.15  # closure units: how far from FOLLOW_TO a following hand may end


def contact_lead(path: Path) -> float | None:
    """Largest closure lead of q_ref over q_cmd in the window after first contact (None: no contact)."""
    from crp.episode import read_episode
    from hands.spec import get_hand
    from scenes.grasp import digit_synergy

    ep = read_episode(path)
    forces = ep.sim.get("fingertip_forces")
    if forces is None:
        return None
    syn = digit_synergy(get_hand(ep.meta.hand))
    peak = np.asarray(forces).max(axis=1)
    hit = np.flatnonzero(peak > CONTACT_N)
    if hit.size == 0:
        return None
    t0 = int(hit[0])
    t1 = min(len(peak), t0 + int(round(LEAD_WINDOW_S * ep.meta.control_hz)))
    lead = [syn.closure_of(ep.q_ref[t]) - syn.closure_of(ep.action[t]) for t in range(t0, t1)]
    return float(max(lead))


def idle_drift(assist, seconds: float = IDLE_S, obj: str = "foam_cup") -> tuple[float, float]:
    """rad: the largest |q_ref - q_cmd| over `seconds` (and over its first 3 s) of a held command.
    assist: a `teleop.assist` assist, or None (retargeting: 0 by construction)."""
    from scenes import make_scene
    from scenes.base import SceneCommand

    scene = make_scene("grasp", seed=0, object=obj)
    if assist is not None:
        assist.reset()
    q_cmd = scene.hand.read().q.copy()
    pos, quat = scene.hand.sim.wrist_target()
    hz = scene.hand.spec.control_hz
    gaps = []
    for _ in range(int(seconds * hz)):
        state = scene.hand.read()
        q_ref = q_cmd if assist is None else assist(state, q_cmd, wrist=scene.hand.wrist_pose())
        sent = scene.step(
            SceneCommand(q_ref=np.asarray(q_ref, dtype=np.float64), wrist_pos=pos, wrist_quat=quat)
        )
        gaps.append(float(np.max(np.abs(sent - q_cmd))))
    return max(gaps), max(gaps[: int(3 * hz)])


def free_follow(mode: str, assist=None, on_arm: bool = True, to: float = FOLLOW_TO) -> float:
    """Grasp closure the hand ends at after the free-space drag (module docstring).

    mode: a `teleop.assist` mode name (a CRP mode needs `assist`); on_arm: the hand in the
    free-space scene, on its arm at the wrist pose of its demos (wrist layouts need it), else a bare
    simulated hand. Raises AssertionError if the loop holds the command (a safety stop)."""
    from app.loop import ControlLoop, LoopConfig
    from hands.sim import SimHand
    from hands.spec import get_hand
    from scenes import make_scene
    from scenes.operators import Synergy
    from teleop.assist import MODE_USES_CURRENT

    spec = get_hand("leap")
    scene = make_scene("free_space", seed=0) if on_arm else None
    hand = scene.hand if on_arm else SimHand(spec)
    if not on_arm:
        hand.reset(seed=0)
    loop = ControlLoop(hand, LoopConfig(hz=30), scene=scene)
    if mode in MODE_USES_CURRENT:
        if assist is None:
            raise ValueError(f"free_follow: mode {mode!r} needs its assist (a loaded checkpoint)")
        loop.set_assist(mode, assist)
    loop.set_mode(mode)
    lo, hi = np.asarray(spec.open_pose), np.asarray(spec.closed_pose)
    for k in range(180):  # 3 s ramp, 3 s hold at 30 Hz
        loop.set_command(lo + to * min(1.0, (k + 1) / 90) * (hi - lo))
        rec = loop.step_once()
        if rec.held:
            raise AssertionError(f"free_follow: the loop held the command at tick {k}: {rec.events}")
    return Synergy(pre=lo, direction=hi - lo).closure_of(rec.state.q)  # 0 open pose, 1 closed


def min_jerk_wrist(loop, start, goal, seconds: float):
    """Wrist target from `start` to `goal` (pos, quat) in minimum-jerk steps, one per tick."""
    from scenes.operators import min_jerk

    p0 = np.asarray(start[0], dtype=np.float64)
    n = max(1, int(round(seconds * loop.cfg.hz)))
    for k in range(1, n + 1):
        loop.set_wrist(min_jerk(p0, np.asarray(goal[0]), k / n), goal[1])
        loop.step_once()
    return (np.asarray(goal[0]), np.asarray(goal[1]))


def slider_episode(mode: str, seed: int, assist=None, trace: list | None = None) -> tuple[bool, bool]:
    """(deformed, lifted) of one studio-path grasp of the foam cup (module docstring).

    mode: a `teleop.assist` mode name; a CRP mode needs `assist` (its loaded checkpoint).
    trace: when given, gets every tick's `app.loop.TickRecord`."""
    from app.loop import ControlLoop, LoopConfig
    from scenes import make_scene
    from teleop.assist import MODE_USES_CURRENT

    scene = make_scene("grasp", seed=seed, object="foam_cup")
    loop = ControlLoop(scene.hand, LoopConfig(hz=30), scene=scene)
    if trace is not None:
        loop.sinks.append(trace.append)
    if mode in MODE_USES_CURRENT:
        if assist is None:
            raise ValueError(f"slider_episode: mode {mode!r} needs its assist (a loaded checkpoint)")
        loop.set_assist(mode, assist)
    loop.set_mode(mode)
    aid = scene.grasp_aid()
    loop.set_command(aid.open)  # Approach: the pre-shape on the way
    pose = min_jerk_wrist(loop, scene.hand.sim.wrist_target(), aid.above, 1.2)
    pose = min_jerk_wrist(loop, pose, aid.grasp, 1.0)
    for _ in range(10):
        loop.step_once()
    for k in range(1, 61):
        loop.set_command(aid.open + (k / 60) * (aid.closed - aid.open))
        loop.step_once()
    for _ in range(30):
        loop.step_once()
    min_jerk_wrist(loop, pose, (pose[0] + [0.0, 0.0, aid.lift_m], pose[1]), 1.5)
    for _ in range(30):
        loop.step_once()
    truth = scene.ground_truth()["foam_cup"]
    return bool(truth["deformed"]), truth["lift_mm"] >= LIFTED_MM and truth["force_n"] > 0.1


__all__ = [
    "CONTACT_N",
    "IDLE_S",
    "LEAD_WINDOW_S",
    "FOLLOW_TO",
    "FOLLOW_TOL",
    "contact_lead",
    "free_follow",
    "idle_drift",
    "min_jerk_wrist",
    "slider_episode",
]
