"""Velocity estimation from mocap poses: differentiation and low-pass filtering.

State: the previous pose (x, y, th) and the filtered world-frame velocity (vx, vy, w),
arrays (..., N). Input: a pose at period ``dt`` [s]. Output: forward speed
v = cos th vx + sin th vy [m/s] and yaw rate w [rad/s]. The filter is first order with
cut-off ``cutoff_hz`` (alpha = 1 - exp(-2 pi f_c dt)); ``cutoff_hz = inf`` disables it.
Yaw differences are wrapped, so a +-pi crossing is not a spike.
"""

from __future__ import annotations

import numpy as np

from pbc_formation.core.formation import wrap_angle

__all__ = ['VelocityEstimator', 'add_pose_noise']


class VelocityEstimator:
    """Finite differences of poses, filtered (see module docstring)."""

    def __init__(self, cutoff_hz: float = 20.0):
        if not cutoff_hz > 0:
            raise ValueError(f'velocity_filter_hz: invalid value {cutoff_hz!r}; allowed: > 0')
        self.cutoff_hz = float(cutoff_hz)
        self.prev = None
        self.vel = None

    def reset(self) -> None:
        """Forget the history."""
        self.prev = None
        self.vel = None

    def update(self, x, y, th, dt: float):
        """Return (v, w) for the pose (x, y, th) measured ``dt`` after the previous one."""
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        th = np.asarray(th, dtype=float)
        if self.prev is None or dt <= 0:
            self.prev = (x.copy(), y.copy(), th.copy())
            self.vel = (np.zeros_like(x), np.zeros_like(x), np.zeros_like(x))
            return np.zeros_like(x), np.zeros_like(x)
        px, py, pth = self.prev
        raw = ((x - px) / dt, (y - py) / dt, wrap_angle(th - pth) / dt)
        if np.isinf(self.cutoff_hz):
            alpha = 1.0
        else:
            alpha = 1.0 - np.exp(-2.0 * np.pi * self.cutoff_hz * dt)
        self.vel = tuple(f + alpha * (r - f) for f, r in zip(self.vel, raw))
        self.prev = (x.copy(), y.copy(), th.copy())
        vx, vy, w = self.vel
        return np.cos(th) * vx + np.sin(th) * vy, w.copy()


def add_pose_noise(rng, x, y, th, position_std: float, yaw_std: float):
    """Gaussian mocap noise: position_std [m] on x and y, yaw_std [rad] on th."""
    if position_std > 0:
        x = x + rng.normal(0.0, position_std, np.shape(x))
        y = y + rng.normal(0.0, position_std, np.shape(y))
    if yaw_std > 0:
        th = wrap_angle(th + rng.normal(0.0, yaw_std, np.shape(th)))
    return x, y, th
