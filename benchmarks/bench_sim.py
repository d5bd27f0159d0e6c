"""SimHand overhead against raw MuJoCo, and the current -> force calibration per hand.

sim_overhead_ratio: SimHand control steps per second (command + step + read,
the current model included) divided by a raw loop doing the same physics on
the same compiled model (write ctrl, `mj_step(nstep=substeps)`), measured in
one run, interleaved in blocks so load changes hit both alike; the median
over blocks. Goal >= 0.9. Reported per hand and the minimum over hands.

calibration_{s,r2,rmse_g}_<hand>: `cat-studio calibrate` with its defaults.
"""

from __future__ import annotations

import copy
import time

import mujoco
import numpy as np

from hands.calibrate import Config, calibrate
from hands.sim import SimHand
from hands.spec import get_hand

TICKS = 150  # control periods per block (5 s of simulated time)
BLOCKS = 7


def _targets(spec, n: int) -> np.ndarray:
    """(n, joints) a slow open-close sweep over the grasp range."""
    open_, closed = np.asarray(spec.open_pose), np.asarray(spec.closed_pose)
    a = 0.5 - 0.5 * np.cos(np.linspace(0, 4 * np.pi, n))
    return open_ + 0.8 * a[:, None] * (closed - open_)


def overhead_ratio(name: str) -> dict:
    spec = get_hand(name)
    hand = SimHand(spec, seed=0)
    model, k, act = hand.model, hand.substeps, hand._act_idx
    raw = copy.copy(hand.data)
    targets = _targets(spec, TICKS)
    ratios, sim_rates, raw_rates = [], [], []
    for _ in range(BLOCKS):
        t0 = time.perf_counter()
        for q in targets:
            hand.command(q)
            hand.step()
            hand.read()
        t_sim = time.perf_counter() - t0
        t0 = time.perf_counter()
        for q in targets:
            raw.ctrl[act] = q
            mujoco.mj_step(model, raw, nstep=k)
        t_raw = time.perf_counter() - t0
        ratios.append(t_raw / t_sim)
        sim_rates.append(TICKS / t_sim)
        raw_rates.append(TICKS / t_raw)
    return {
        f"sim_overhead_ratio_{name}": float(np.median(ratios)),
        f"sim_control_steps_per_s_{name}": float(np.median(sim_rates)),
        f"raw_control_steps_per_s_{name}": float(np.median(raw_rates)),
    }


def run() -> dict:
    out: dict = {}
    for name in ("leap", "dex3_left"):
        out.update(overhead_ratio(name))
    out["sim_overhead_ratio"] = min(out["sim_overhead_ratio_leap"], out["sim_overhead_ratio_dex3_left"])
    for hand in ("leap", "dex3"):
        t0 = time.perf_counter()
        report, _ = calibrate(Config(hand=hand))
        out[f"calibration_s_{hand}"] = time.perf_counter() - t0
        out[f"calibration_r2_{hand}"] = report["r2"]
        out[f"calibration_rmse_g_{hand}"] = report["rmse_g"]
    return out
