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

from eval import grasp_checks

ROOT = Path(__file__).resolve().parents[1]
CKPT = ROOT / "crp" / "checkpoints"
SEEDS = int(os.environ.get("BENCH_FOAM_SEEDS", "10"))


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


def _mode_name(mode: str) -> str:
    from teleop.assist import CRP_CURRENT, CRP_NO_CURRENT, RETARGETING
    from teleop.current_guard import CURRENT_GUARD

    names = {"retarget": RETARGETING, "crp_no_current": CRP_NO_CURRENT, "crp_current": CRP_CURRENT}
    return names.get(mode, CURRENT_GUARD)


def idle_drift(mode: str) -> tuple[float, float]:
    """rad: eval.grasp_checks.idle_drift under the mode's shipped assist (module docstring)."""
    from hands.spec import get_hand

    return grasp_checks.idle_drift(_assist(mode, get_hand("leap")))


def slider_episode(mode: str, seed: int, trace: list | None = None) -> tuple[bool, bool]:
    """(deformed, lifted) of one studio-path grasp of the foam cup under the mode's shipped assist."""
    from hands.spec import get_hand

    name = _mode_name(mode)
    assist = _assist(mode, get_hand("leap")) if mode.startswith("crp") else None
    return grasp_checks.slider_episode(name, seed, assist=assist, trace=trace)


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
                        lead = grasp_checks.contact_lead(Path(res["path"]))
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
