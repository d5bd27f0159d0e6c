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


NOISE_BLOCK = 256  # samples of noise and spikes drawn per refill


class CurrentSensor:
    """Seeded, deterministic current model for one hand.

    The same seed and the same (tau, dq) sequence give the same readings.
    With `noise=False` the Gaussian noise and the spikes are off; the
    friction terms and the quantization stay (they are not noise).
    The noise and spikes are drawn NOISE_BLOCK samples at a time (one
    Generator call per block instead of several per sample): the stream is
    a function of the seed alone, whatever the calling pattern.
    """

    def __init__(self, params: CurrentModel, *, seed: int = 0, noise: bool = True) -> None:
        self.params = params
        self.noise = noise
        self._inv_k = 1.0 / np.asarray(params.k_tau, dtype=np.float64)
        self._offset = np.asarray(params.offset, dtype=np.float64)
        self._viscous = np.asarray(params.viscous, dtype=np.float64)
        self._coulomb = np.asarray(params.coulomb, dtype=np.float64)
        # everything is computed in LSB units, then scaled once
        inv_lsb = 1.0 / params.lsb
        self._k_lsb = self._inv_k * inv_lsb
        self._viscous_lsb = self._viscous * inv_lsb
        self._coulomb_lsb = self._coulomb * inv_lsb
        self._inv_band = np.full(self._offset.size, 1.0 / COULOMB_BAND)
        self._lsb = np.full(self._offset.size, float(params.lsb))  # array operands: faster ufunc calls
        self.n = self._offset.size
        self._buf = np.empty((0, self.n))
        self._i = 0
        self._tmp = np.empty(self.n)
        self.reset(seed)

    def reset(self, seed: int) -> None:
        """Restart the noise stream from `seed`."""
        self.seed = int(seed)
        self._rng = np.random.default_rng(self.seed)
        self._buf = np.empty((0, self.n))
        self._i = 0

    def _refill(self) -> None:
        """Next block of (offset + noise + spikes) rows (NOISE_BLOCK, n)."""
        p = self.params
        block = np.broadcast_to(self._offset, (NOISE_BLOCK, self.n)).copy()
        if self.noise:
            block += p.noise_std * self._rng.standard_normal((NOISE_BLOCK, self.n))
            hit = self._rng.random((NOISE_BLOCK, self.n)) < p.spike_prob
            signs = self._rng.choice((-1.0, 1.0), size=(NOISE_BLOCK, self.n))
            block += np.where(hit, p.spike_scale * signs, 0.0)
        self._buf = block * (1.0 / p.lsb)
        self._i = 0

    def __call__(self, tau: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """Current (n,) in current units from actuator effort tau (n,) N*m and velocity dq (n,) rad/s."""
        if self._i >= len(self._buf):
            self._refill()
        row = self._buf[self._i]
        self._i += 1
        tmp = self._tmp
        i = np.multiply(tau, self._k_lsb)
        i += row
        np.multiply(self._viscous_lsb, dq, out=tmp)
        i += tmp
        np.multiply(dq, self._inv_band, out=tmp)
        np.tanh(tmp, out=tmp)
        tmp *= self._coulomb_lsb
        i += tmp
        np.rint(i, out=i)
        i *= self._lsb
        return i
