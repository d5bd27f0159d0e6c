"""Per-tick latency of the runtime CRP policy (batch 1, CPU, one thread).

policy_latency_ms_p50 / _p99: the full `CRPPolicy.__call__` (input checks, observation frame,
    normalization, history window, intent velocity, the network on a K-chunk, execution
    aggregation over M = 3, denormalization, clamping) for the paper-sized model on a LEAP
    teleop checkpoint (16 joints, the larger hand); goal p50 <= 1.5 ms.
policy_latency_eager_ms_p50: the same with the plain eager module (jit=False), for comparison.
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


def _latencies_ms(policy: CRPPolicy, spec, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    lo, hi = spec.lower_array, spec.upper_array
    n = spec.n_joints
    ticks = []
    for t in range(WARMUP + TICKS):
        q = lo + (hi - lo) * rng.uniform(0.2, 0.8, n)
        ticks.append((HandState(t / 30, q, np.zeros(n), rng.normal(0, 100, n)), q + rng.normal(0, 0.02, n)))
    out = np.empty(TICKS)
    policy.reset()
    for i, (state, q_cmd) in enumerate(ticks):
        t0 = time.perf_counter_ns()
        policy(state, q_cmd=q_cmd)
        if i >= WARMUP:
            out[i - WARMUP] = (time.perf_counter_ns() - t0) / 1e6
    return out


def run() -> dict:
    torch.set_num_threads(1)
    spec = get_hand("leap")
    with tempfile.TemporaryDirectory() as tmp:
        path = untrained_checkpoint(Path(tmp) / "leap_teleop.pt", get_hand("leap"))
        fast = _latencies_ms(CRPPolicy.load(path), spec)
        eager = _latencies_ms(CRPPolicy.load(path, jit=False), spec)
    return {
        "policy_latency_ms_p50": round(float(np.percentile(fast, 50)), 3),
        "policy_latency_ms_p99": round(float(np.percentile(fast, 99)), 3),
        "policy_latency_eager_ms_p50": round(float(np.percentile(eager, 50)), 3),
    }


if __name__ == "__main__":
    for k, v in run().items():
        print(f"{k} = {v}")
