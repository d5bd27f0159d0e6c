"""The foam cup under a novice: does the Assist mode keep it intact? (issue "The foam cup survives")

A fixed script: the scripted novice (scenes.grasp, seeds 0..SEEDS-1) grasps and lifts the foam cup
in the grasp scene under each Assist mode, with the shipped LEAP wrist checkpoints (the ones the
studio picks for a simulated hand; crp/checkpoints/).
Every episode is recorded, so the figures come from what the hand was sent.

Figures:
  foam_cup_deformed_<mode>:  share of episodes that left the cup with a permanent set
  foam_cup_lifted_<mode>:    share that lifted and held it (the scene's success)
      <mode>: retarget, crp_no_current, crp_current, current_guard
  crp_contact_lead_closure:  CRP w/ current: the median over episodes of the largest lead of the
                             CRP sent over the operator's command, in grasp-closure units, in the
                             0.5 s after the first hand-cup contact (> 0.1 N); <= 0.02 means the
                             model never closes ahead of the operator at contact
  slider_deformed_<mode>:    the studio's path instead of the scripted novice: the control loop on
  slider_lifted_<mode>:      the grasp scene, the Task panel's Approach, the grasp slider pushed
                             from 0 to 1.0 over 2 s (one 0.0167 step per tick, no regard for the
                             cup), Lift; lifted = the cup 4 cm up and still touched. The browser test
                             (tests/test_foam_browser.py) drives the same panel by hand
  crp_idle_drift_rad_<mode>: the grasp scene as reset (hand open in free space, over the cup),
  crp_idle_drift_3s_rad_<mode>: the operator's command held still there for IDLE_S s under the
                             mode: the largest |q_ref - q_cmd| of any joint over the whole hold
                             (and over its first 3 s). A model that holds still when the operator
                             does stays near 0; issue 13 asks for no drift at zero intent
  foam_seeds:                episodes per mode (and per path)
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CKPT = ROOT / "crp" / "checkpoints"
SEEDS = int(os.environ.get("BENCH_FOAM_SEEDS", "10"))
CONTACT_N = 0.1  # N: first contact
LEAD_WINDOW_S = 0.5
IDLE_S = 10.0


def _assist(mode: str, spec):
    from teleop.assist import CRP_CURRENT, CRP_NO_CURRENT, load_crp_assist
    from teleop.current_guard import CurrentGuard

    if mode == "retarget":
        return None
    if mode == "current_guard":
        return CurrentGuard(spec)
    name, path = {
        "crp_no_current": (CRP_NO_CURRENT, CKPT / "leap_grasp_teleop_wrist_no_current.pt"),
        "crp_current": (CRP_CURRENT, CKPT / "leap_grasp_teleop_wrist.pt"),
    }[mode]
    return load_crp_assist(path, name, spec)


def contact_lead(path: Path) -> float | None:
    """Largest closure lead of q_ref over q_cmd in the window after first contact (None: no contact)."""
    from crp.episode import read_episode
    from scenes.grasp import digit_synergy

    ep = read_episode(path)
    forces = ep.sim.get("fingertip_forces")
    from hands.spec import get_hand

    syn = digit_synergy(get_hand(ep.meta.hand))
    peak = np.asarray(forces).max(axis=1)
    hit = np.flatnonzero(peak > CONTACT_N)
    if hit.size == 0:
        return None
    t0 = int(hit[0])
    t1 = min(len(peak), t0 + int(round(LEAD_WINDOW_S * ep.meta.control_hz)))
    lead = [syn.closure_of(ep.q_ref[t]) - syn.closure_of(ep.action[t]) for t in range(t0, t1)]
    return float(max(lead))


def idle_drift(mode: str) -> tuple[float, float]:
    """rad: the largest |q_ref - q_cmd| over IDLE_S s (its first 3 s) of a held command (module docstring)."""
    from scenes import make_scene
    from scenes.base import SceneCommand

    scene = make_scene("grasp", seed=0, object="foam_cup")
    assist = _assist(mode, scene.hand.spec)
    if assist is not None:
        assist.reset()
    q_cmd = scene.hand.read().q.copy()
    pos, quat = scene.hand.sim.wrist_target()
    hz = scene.hand.spec.control_hz
    gaps = []
    for _ in range(int(IDLE_S * hz)):
        state = scene.hand.read()
        q_ref = q_cmd if assist is None else assist(state, q_cmd, wrist=scene.hand.wrist_pose())
        sent = scene.step(
            SceneCommand(q_ref=np.asarray(q_ref, dtype=np.float64), wrist_pos=pos, wrist_quat=quat)
        )
        gaps.append(float(np.max(np.abs(sent - q_cmd))))
    return max(gaps), max(gaps[: int(3 * hz)])


def _min_jerk_wrist(loop, start, goal, seconds: float):
    """Wrist target from `start` to `goal` (pos, quat) in minimum-jerk steps, one per tick."""
    from scenes.operators import min_jerk

    p0 = np.asarray(start[0], dtype=np.float64)
    n = max(1, int(round(seconds * loop.cfg.hz)))
    for k in range(1, n + 1):
        loop.set_wrist(min_jerk(p0, np.asarray(goal[0]), k / n), goal[1])
        loop.step_once()
    return (np.asarray(goal[0]), np.asarray(goal[1]))


def slider_episode(mode: str, seed: int, trace: list | None = None) -> tuple[bool, bool]:
    """(deformed, lifted) of one studio-path grasp of the foam cup (module docstring); `trace`,
    when given, gets every tick's `app.loop.TickRecord`."""
    from app.loop import ControlLoop, LoopConfig
    from scenes import make_scene
    from teleop.assist import CRP_CURRENT, CRP_NO_CURRENT, RETARGETING
    from teleop.current_guard import CURRENT_GUARD

    scene = make_scene("grasp", seed=seed, object="foam_cup")
    loop = ControlLoop(scene.hand, LoopConfig(hz=30), scene=scene)
    if trace is not None:
        loop.sinks.append(trace.append)
    name = {"retarget": RETARGETING, "crp_no_current": CRP_NO_CURRENT, "crp_current": CRP_CURRENT}.get(
        mode, CURRENT_GUARD
    )
    if name in (CRP_NO_CURRENT, CRP_CURRENT):
        loop.set_assist(name, _assist(mode, scene.hand.spec))
    loop.set_mode(name)
    aid = scene.grasp_aid()
    loop.set_command(aid.open)  # Approach: the pre-shape on the way
    pose = _min_jerk_wrist(loop, scene.hand.sim.wrist_target(), aid.above, 1.2)
    pose = _min_jerk_wrist(loop, pose, aid.grasp, 1.0)
    for _ in range(10):
        loop.step_once()
    for k in range(1, 61):
        loop.set_command(aid.open + (k / 60) * (aid.closed - aid.open))
        loop.step_once()
    for _ in range(30):
        loop.step_once()
    _min_jerk_wrist(loop, pose, (pose[0] + [0.0, 0.0, aid.lift_m], pose[1]), 1.5)
    for _ in range(30):
        loop.step_once()
    truth = scene.ground_truth()["foam_cup"]
    return bool(truth["deformed"]), truth["lift_mm"] >= 40.0 and truth["force_n"] > 0.1


def run() -> dict:
    import torch

    from crp.recorder import Recorder
    from eval.rollout import run_episode
    from scenes import make_operator, make_scene

    torch.set_num_threads(1)
    scene = make_scene("grasp", object="foam_cup")
    operator = make_operator("novice", scene)
    out: dict = {"foam_seeds": SEEDS}
    for mode in ("crp_no_current", "crp_current", "current_guard"):
        out[f"crp_idle_drift_rad_{mode}"], out[f"crp_idle_drift_3s_rad_{mode}"] = idle_drift(mode)
    with tempfile.TemporaryDirectory() as tmp:
        for mode in ("retarget", "crp_no_current", "crp_current", "current_guard"):
            assist = _assist(mode, scene.hand.spec)
            deformed = lifted = 0
            leads = []
            with Recorder(Path(tmp) / mode) as rec:
                for seed in range(SEEDS):
                    res = run_episode(scene, operator, assist, recorder=rec, seed=seed, name=f"s{seed}")
                    rec.wait()
                    deformed += bool(res["metrics"]["deformed"])
                    lifted += bool(res["metrics"]["success"])
                    if mode == "crp_current":
                        lead = contact_lead(Path(res["path"]))
                        if lead is not None:
                            leads.append(lead)
            out[f"foam_cup_deformed_{mode}"] = deformed / SEEDS
            out[f"foam_cup_lifted_{mode}"] = lifted / SEEDS
            if mode == "crp_current":
                out["crp_contact_lead_closure"] = float(np.median(leads)) if leads else float("nan")
    for mode in ("retarget", "crp_no_current", "crp_current", "current_guard"):
        results = [slider_episode(mode, seed) for seed in range(SEEDS)]
        out[f"slider_deformed_{mode}"] = sum(d for d, _ in results) / SEEDS
        out[f"slider_lifted_{mode}"] = sum(lifted for _, lifted in results) / SEEDS
    return out


if __name__ == "__main__":
    for k, v in run().items():
        print(f"{k} = {v}")
