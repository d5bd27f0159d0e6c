"""The simulated motor-current channel, computed from actuator effort only.

    I = tau / k_tau + offset + viscous * dq + coulomb * sgn(dq)
        + N(0, noise_std) + spike, quantized to the LSB

`tau` (n,) N*m is the servo's own effort (MuJoCo `actuator_force`), never a
contact force: contact information reaches the current only through the
position loop, as on the real hand. The friction terms model the motor's own
gearbox losses, which draw current without moving the joint any differently.
`sgn` is smoothed over +-COULOMB_BAND rad/s so that a joint at rest, whose
simulated velocity jitters around zero, does not chatter by 2 * coulomb.
Spikes model the occasional corrupted bus read: with probability
`spike_prob` per joint and sample a value +-spike_scale is added.
Units: the spec's `current_unit` (mA for LEAP, N*m `tau_est` for Dex3).
"""

from __future__ import annotations

import numpy as np

from hands.spec import CurrentModel

COULOMB_BAND = 0.02  # rad/s


class CurrentSensor:
    """Seeded, deterministic current model for one hand.

    The same seed and the same (tau, dq) sequence give the same readings.
    With `noise=False` the Gaussian noise and the spikes are off; the
    friction terms and the quantization stay (they are not noise).
    """

    def __init__(self, params: CurrentModel, *, seed: int = 0, noise: bool = True) -> None:
        self.params = params
        self.noise = noise
        self._inv_k = 1.0 / np.asarray(params.k_tau, dtype=np.float64)
        self._offset = np.asarray(params.offset, dtype=np.float64)
        self._viscous = np.asarray(params.viscous, dtype=np.float64)
        self._coulomb = np.asarray(params.coulomb, dtype=np.float64)
        self.n = self._offset.size
        self.reset(seed)

    def reset(self, seed: int) -> None:
        """Restart the noise stream from `seed`."""
        self.seed = int(seed)
        self._rng = np.random.default_rng(self.seed)

    def __call__(self, tau: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """Current (n,) in current units from actuator effort tau (n,) N*m and velocity dq (n,) rad/s."""
        p = self.params
        i = tau * self._inv_k + self._offset
        i += self._viscous * dq
        i += self._coulomb * np.tanh(dq * (1.0 / COULOMB_BAND))
        if self.noise:
            i += p.noise_std * self._rng.standard_normal(self.n)
            hit = self._rng.random(self.n) < p.spike_prob
            if hit.any():
                i[hit] += p.spike_scale * self._rng.choice((-1.0, 1.0), size=int(hit.sum()))
        return np.round(i * (1.0 / p.lsb)) * p.lsb
