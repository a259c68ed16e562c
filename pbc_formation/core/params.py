"""Fleet parameters: true plant parameters and the controller's estimates.

Robot i (docs/theory.md, thesis Sec. 5.1): mass ``m`` [kg], inertia ``I`` about the
geometric centre [kg m^2], centre of mass ``d`` [m] ahead of the centre along the heading,
wheel radius ``r_w`` [m], half track ``c`` [m] (centre to each wheel), gear ratio ``G``
(motor turns per wheel turn). ``Theta = m d`` [kg m] is the only inertial quantity the
s-side control laws need (thesis Sec. 5.1, Y_sr parameterisation).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pbc_formation.core.errors import ConfigError

__all__ = ['Fleet', 'Estimates', 'as_robot_array']


def as_robot_array(name: str, value, n: int) -> np.ndarray:
    """Return ``value`` as a float array of shape (n,): one finite number per robot.

    A scalar is broadcast to every robot. Raises :class:`ConfigError` naming ``name``. The
    range of each value is the parameter's (``Param.check``, when the value was read).
    """
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(name, value, f'a number or a list of {n} numbers') from None
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise ConfigError(name, value, f'a number or a list of {n} numbers (one per robot)')
    if not np.all(np.isfinite(arr)):
        raise ConfigError(name, value, 'finite numbers')
    return arr


@dataclass(frozen=True)
class Fleet:
    """True parameters of N differential-drive robots, one entry per robot, SI units."""

    names: tuple
    mass: np.ndarray
    inertia: np.ndarray
    com_offset: np.ndarray
    wheel_radius: np.ndarray
    half_track: np.ndarray
    gear_ratio: np.ndarray

    def __post_init__(self):
        names = tuple(self.names)
        if len(names) < 2:
            raise ConfigError('robots', list(names), 'at least 2 robot names')
        for nm in names:
            if not isinstance(nm, str) or not nm or not (nm[0].isalpha()) or not all(
                    ch.isalnum() or ch == '_' for ch in nm):
                raise ConfigError('robots', nm, 'names of letters, digits and _ starting '
                                  'with a letter (valid ROS namespace tokens)')
        if len(set(names)) != len(names):
            dup = sorted({nm for nm in names if names.count(nm) > 1})
            raise ConfigError('robots', dup, 'unique robot names')
        n = len(names)
        object.__setattr__(self, 'names', names)
        for field in ('mass', 'inertia', 'com_offset', 'wheel_radius', 'half_track',
                      'gear_ratio'):
            object.__setattr__(self, field, as_robot_array(field, getattr(self, field), n))

    @property
    def n(self) -> int:
        """Number of robots."""
        return len(self.names)

    @property
    def theta(self) -> np.ndarray:
        """Theta_i = m_i d_i [kg m], shape (N,)."""
        return self.mass * self.com_offset

    def estimates(self, uncertainty: float = 0.0, *, mass=None, inertia=None,
                  theta=None, scope: str = 'theta') -> 'Estimates':
        """Estimated inertial parameters: true value times (1 - U), unless given explicitly.

        ``uncertainty`` U in [-9, 1): U = 0.8 under-estimates by 80 %, U = -0.8
        over-estimates by 80 %. ``scope`` 'theta': m, I and Theta = m d each by (1 - U) (d
        exact); 'parameters': m, I and the offset d each by (1 - U), so that
        Theta_hat = m_hat d_hat = (1 - U)^2 Theta.
        """
        f = 1.0 - float(uncertainty)    # U checked by the caller (the ``uncertainty`` Param)
        n = self.n
        m_hat = self.mass * f if mass is None else as_robot_array('estimated_mass', mass, n)
        i_hat = self.inertia * f if inertia is None else as_robot_array('estimated_inertia',
                                                                        inertia, n)
        f_theta = f * f if scope == 'parameters' else f
        th_hat = self.theta * f_theta if theta is None else as_robot_array(
            'estimated_theta', theta, n)
        return Estimates(mass=m_hat, inertia=i_hat, theta=th_hat)


@dataclass(frozen=True)
class Estimates:
    """The controller's nominal inertial parameters (hats), shape (N,) each."""

    mass: np.ndarray
    inertia: np.ndarray
    theta: np.ndarray
