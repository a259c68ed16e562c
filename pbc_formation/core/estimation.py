"""Velocity estimation from mocap poses: differentiation and filtering.

State: a window of the last ``window`` poses (x, y, unwrapped th), arrays (..., N), and the
filtered world-frame velocity (vx, vy, w). Input: a pose at period ``dt`` [s]. Output:
forward speed v = cos th vx + sin th vy [m/s] and yaw rate w [rad/s].

The derivative is the least-squares slope over the window (``window = 2``: the plain finite
difference), i.e. a Savitzky-Golay first derivative: for white pose noise sigma it has
std sigma / (dt sqrt(W (W^2 - 1) / 12)) and a delay of (W - 1) dt / 2. A first-order
low-pass with cut-off ``cutoff_hz`` follows (alpha = 1 - exp(-2 pi f_c dt));
``cutoff_hz = inf`` disables it. Yaw is unwrapped, so a +-pi crossing is not a spike.
"""

from __future__ import annotations

import numpy as np

from pbc_formation.core.formation import wrap_angle

__all__ = ['VelocityEstimator', 'PoseNoise', 'noise_rng']


class VelocityEstimator:
    """Finite differences of poses, filtered (see module docstring)."""

    def __init__(self, cutoff_hz: float = 20.0, window: int = 2):
        if not cutoff_hz > 0:
            raise ValueError(f'velocity.filter_hz: invalid value {cutoff_hz!r}; allowed: > 0')
        if int(window) != window or window < 2:
            raise ValueError(f'velocity.window: invalid value {window!r}; allowed: integer >= 2')
        self.cutoff_hz = float(cutoff_hz)
        self.window = int(window)
        self.reset()

    def reset(self) -> None:
        """Forget the history."""
        self.hist = []
        self.vel = None

    def update(self, x, y, th, dt: float):
        """Return (v, w) for the pose (x, y, th) measured ``dt`` after the previous one.

        ``dt <= 0`` (first sample, or a reset) restarts the history and returns zeros.
        """
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        th = np.asarray(th, dtype=float)
        if not self.hist or dt <= 0:
            self.hist = [np.stack([x, y, th])]
            self.vel = np.zeros((3,) + x.shape)
            return np.zeros_like(x), np.zeros_like(x)
        last = self.hist[-1]
        th_unwrapped = last[2] + wrap_angle(th - last[2])
        self.hist.append(np.stack([x, y, th_unwrapped]))
        if len(self.hist) > self.window:
            self.hist.pop(0)
        k = len(self.hist)
        tau = (np.arange(k) - (k - 1) / 2.0) * dt
        weights = tau / np.sum(tau * tau)
        raw = np.tensordot(weights, np.stack(self.hist), axes=(0, 0))
        if np.isinf(self.cutoff_hz):
            alpha = 1.0
        else:
            alpha = 1.0 - np.exp(-2.0 * np.pi * self.cutoff_hz * dt)
        self.vel = self.vel + alpha * (raw - self.vel)
        vx, vy, w = self.vel
        return np.cos(th) * vx + np.sin(th) * vy, w.copy()


def noise_rng(file_seed: int, seed: int):
    """The mocap-noise generator of the scenario ``seed`` (``file_seed``: the
    configuration's ``seed``; the simulator node, configured with one seed, uses it for
    both)."""
    return np.random.default_rng([int(file_seed), int(seed), 7919])


class PoseNoise:
    """Mocap noise for a batch of scenarios, each from its own generator
    (:func:`noise_rng`), so that a scenario's noise does not depend on the batch it runs in:
    a sweep's row is the run alone, noise included. Per frame and scenario the draws are
    x, y, then yaw (N standard normals each, the kinds with a non-zero std only), taken in
    blocks of :data:`BLOCK` frames per scenario (the same numbers: a Generator's normal
    draws do not depend on how they are grouped)."""

    BLOCK = 256

    def __init__(self, file_seed: int, seeds, n: int, position_std: float, yaw_std: float):
        self.rngs = [noise_rng(file_seed, s) for s in seeds]
        self.n = int(n)
        self.set_std(position_std, yaw_std)

    def set_std(self, position_std: float, yaw_std: float) -> None:
        """New standard deviations [m], [rad] from the next frame on (a change of which
        kinds are drawn starts a new block)."""
        self.position_std = float(position_std)
        self.yaw_std = float(yaw_std)
        kinds = (2 if self.position_std > 0 else 0) + (1 if self.yaw_std > 0 else 0)
        if kinds != getattr(self, 'kinds', None):
            self.kinds = kinds
            self._buf = None
            self._k = self.BLOCK

    def apply(self, x, y, th):
        """Noisy (x, y, th) of the true poses, each (B, N), for the next frame."""
        if self.kinds == 0:
            return x, y, th
        if self._k == self.BLOCK:
            self._buf = np.stack([r.standard_normal((self.BLOCK, self.kinds, self.n))
                                  for r in self.rngs], axis=1)     # (BLOCK, B, kinds, N)
            self._k = 0
        z = self._buf[self._k]
        self._k += 1
        if self.position_std > 0:
            x = x + self.position_std * z[:, 0]
            y = y + self.position_std * z[:, 1]
        if self.yaw_std > 0:
            th = wrap_angle(th + self.yaw_std * z[:, self.kinds - 1])
        return x, y, th
