"""The one interface every hand backend implements.

Data flows: `command(q_ref)` sends a joint target, `read()` returns what the
hand measured. Sim-only extras (privileged contact forces, object poses,
stepping) live on `SimHand`, never here.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import numpy as np

from hands.spec import HandSpec


@dataclass(frozen=True)
class HandState:
    """One measurement of the hand.

    stamp:   s, monotonic (sim time for SimHand, wall clock for real hands)
    q:       (n,) rad, joint positions in spec order
    dq:      (n,) rad/s
    current: (n,) in `spec.current_unit` (mA for LEAP, N*m tau_est for Dex3)
    """

    stamp: float
    q: np.ndarray
    dq: np.ndarray
    current: np.ndarray


class Hand(abc.ABC):
    """A position-controlled dexterous hand."""

    spec: HandSpec

    @abc.abstractmethod
    def read(self) -> HandState:
        """Latest measured state."""

    @abc.abstractmethod
    def command(self, q_ref: np.ndarray) -> np.ndarray:
        """Send a joint target (n,) rad; returns the target actually sent, clipped to limits."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release the hand safely (torque off / safe stop). Idempotent."""

    def __enter__(self) -> Hand:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _checked_target(self, q_ref: np.ndarray) -> np.ndarray:
        """Validate shape and finiteness, then clip to the spec's limits."""
        q = np.asarray(q_ref, dtype=np.float64)
        if q.shape != (self.spec.n_joints,):
            raise ValueError(
                f"{self.spec.name}: command has shape {q.shape}, expected ({self.spec.n_joints},)"
            )
        if not np.all(np.isfinite(q)):
            bad = [self.spec.joint_names[i] for i in np.flatnonzero(~np.isfinite(q))]
            raise ValueError(f"{self.spec.name}: non-finite command for joints {bad}")
        return self.spec.clip(q)
