"""Per-tick latency of the runtime CRP policy (batch 1, CPU, one thread).

policy_latency_ms_p50 / _p99: the full `CRPPolicy.__call__` (input checks, observation frame,
    normalization, history window, intent velocity, the network, execution aggregation over
    M = 3, denormalization, clamping) for the paper-sized model on a LEAP teleop checkpoint
    (16 joints, the larger hand), the default fast tick (`crp.inference.FirstRows`, only the M
    chunk rows aggregation reads); goal p50 <= 0.5 ms, p99 <= 1.0 ms.
policy_latency_reference_ms_p50 / _p99: the reference tick (`fast=False`: the traced model on the
    whole K-chunk), measured in the same run, its ticks alternating with the fast tick's so that
    both see the same machine load (the ratio is the figure to trust on a busy machine).
policy_latency_eager_ms_p50: the reference tick with the plain eager module (jit=False).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from crp.checkpoint import untrained_checkpoint
from crp.policy import CRPPolicy
from hands.base import HandState
from hands.spec import get_hand

WARMUP, TICKS = 50, 600


def _latencies_ms(policies: list[CRPPolicy], spec, seed: int = 0) -> np.ndarray:
    """(len(policies), TICKS) ms per tick; each tick runs every policy in turn on the same input."""
    rng = np.random.default_rng(seed)
    lo, hi = spec.lower_array, spec.upper_array
    n = spec.n_joints
    ticks = []
    for t in range(WARMUP + TICKS):
        q = lo + (hi - lo) * rng.uniform(0.2, 0.8, n)
        ticks.append((HandState(t / 30, q, np.zeros(n), rng.normal(0, 100, n)), q + rng.normal(0, 0.02, n)))
    out = np.empty((len(policies), TICKS))
    for policy in policies:
        policy.reset()
    for i, (state, q_cmd) in enumerate(ticks):
        for j, policy in enumerate(policies):
            t0 = time.perf_counter_ns()
            policy(state, q_cmd=q_cmd)
            if i >= WARMUP:
                out[j, i - WARMUP] = (time.perf_counter_ns() - t0) / 1e6
    return out


def _ms(x: np.ndarray, q: float) -> float:
    return round(float(np.percentile(x, q)), 3)


def run() -> dict:
    torch.set_num_threads(1)
    spec = get_hand("leap")
    with tempfile.TemporaryDirectory() as tmp:
        path = untrained_checkpoint(Path(tmp) / "leap_teleop.pt", get_hand("leap"))
        fast, ref = _latencies_ms([CRPPolicy.load(path), CRPPolicy.load(path, fast=False)], spec)
        (eager,) = _latencies_ms([CRPPolicy.load(path, jit=False, fast=False)], spec)
    return {
        "policy_latency_ms_p50": _ms(fast, 50),
        "policy_latency_ms_p99": _ms(fast, 99),
        "policy_latency_reference_ms_p50": _ms(ref, 50),
        "policy_latency_reference_ms_p99": _ms(ref, 99),
        "policy_latency_eager_ms_p50": _ms(eager, 50),
    }


if __name__ == "__main__":
    for k, v in run().items():
        print(f"{k} = {v}")
