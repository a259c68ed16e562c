"""Energy audit: the Lyapunov functions of the proofs, checked at run time (docs/theory.md).

    APBVC      V = sum m v^2/2 + phi + sum (Theta - Theta_hat)^2 / (2 gamma),  dV/dt = -b_s sum v^2
    PBVC/PBSC  V = kappa_s + phi,  dV/dt = -b_s sum v^2 + sum v (Theta - Theta_hat) w^2 (leak)
    RPBSC      V = kappa_s + phi,  dV/dt <= -b_s sum v^2 when eta is large enough

The dissipation integral D(t) = int b_s sum v^2 dt comes from the plant's quadrature state
z' = v^2, so it is integrated by the same RK4 steps as the plant. The balance residual is
R(t) = V(t) - V(0) + D(t); a positive R is energy that leaked into the s-dynamics. With
the plant's wheel friction on, its work F(t) (from the same quadrature z) is dissipation
too: R(t) = V(t) - V(0) + D(t) + F(t).
Arrays (..., N) per robot, scalars (...) per scenario, energies in J.
"""

from __future__ import annotations

import numpy as np

from pbc_formation.core.arrays import sum_robots

__all__ = ['lyapunov', 'EnergyLedger']


def lyapunov(kappa_s, phi, theta_true, theta_hat, gamma=None):
    """V [J]: kappa_s + phi, plus the estimation term when ``gamma`` is given (APBVC)."""
    value = np.asarray(kappa_s) + np.asarray(phi)
    if gamma is not None:
        err = np.asarray(theta_true) - np.asarray(theta_hat)
        value = value + sum_robots(err * err) / (2.0 * gamma)
    return value


class EnergyLedger:
    """Running V(0), D(t), residual and maximal leak for a batch of scenarios.

    State: ``v0`` (...), ``dissipated`` (...), ``max_leak`` (...), ``residual`` (...),
    ``friction`` (...): the work of the wheel friction on the s-dynamics (dissipated, >= 0).
    """

    def __init__(self, v0):
        self.v0 = np.array(v0, dtype=float)
        self.dissipated = np.zeros_like(self.v0)
        self.max_leak = np.zeros_like(self.v0)
        self.residual = np.zeros_like(self.v0)
        self.friction = np.zeros_like(self.v0)

    def update(self, value, dz_sum, b_s, friction=None) -> np.ndarray:
        """Add b_s * sum(dz) to D (and ``friction``, the wheel friction's work on the
        s-dynamics over the step, to F), then return the residual V - V(0) + D (+ F)."""
        self.dissipated = self.dissipated + b_s * dz_sum
        self.residual = np.asarray(value) - self.v0 + self.dissipated
        if friction is not None:
            self.friction = self.friction + friction
            self.residual = self.residual + self.friction
        self.max_leak = np.fmax(self.max_leak, self.residual)
        return self.residual
