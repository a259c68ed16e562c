"""Supervisor tolerances under declared mocap noise.

The practical stop (phi <= phi_stop) and the switching supervisor (phi > phi_stop,
dist(s, G_sigma) <= delta_m, max |th - th_sigma| <= heading_tol) compare quantities computed
from *measured* poses with thresholds. With pose noise n ~ N(0, sigma_p^2) per axis and
yaw noise ~ N(0, sigma_y^2) per robot, each measured quantity carries a noise floor; a
threshold below it is never (or only by chance) passed, so the thesis simulation tolerances
(phi_stop 2e-5 J, heading_tol 1e-3 rad) are not usable as they stand with 0.5 mm / 0.1 deg
VICON noise: the switching controller keeps switching and never stops.

The stop latches, so a test on single frames would stop at the first lucky one, and the
switching permissions would need tolerances as wide as the noise (0.5 mm gives a manifold
distance of about 2 mm per frame), wider than the formation the thesis converges to; the
switches then come too early and the formation stops converging. So the supervisor tests
an exponential average of the measured poses over :data:`NOISE_FILTER_S` (gain
a = 1 - exp(-dt / tau) per control period, on x, y and the wrapped heading); the control law
still uses the poses as measured. On a robot at rest the average's noise is Gaussian with
std ``s = sigma sqrt(a / (2 - a))`` (0.09 sigma at 240 Hz); each tolerance is widened by the
z-quantile (z = :data:`NOISE_Z`) of what that noise contributes:

* heading (per robot): ``heading_tol + z s_y``;
* manifold distance: ``dist = ||P n||`` with ``P`` the projector on the row space of
  ``K = [diag(cos) L, diag(sin) L]`` (rank r = rank L = N - 1 on a connected graph), a chi
  with r degrees of freedom: ``delta_m + s_p (sqrt(r) + z / sqrt 2)`` (triangle
  inequality: measured <= true + noise);
* potential: the noise alone gives a generalised chi-square, mean ``k_s s_p^2 tr L``
  (subtracted: ``phi_bias``) and variance ``k_s^2 s_p^4 tr L^2``; the cross term
  2 (k_s/2) e^T (L kron I_2) n adds at most ``2 k_s lambda_max s_p^2 phi``; so
  the de-biased phi is within ``m = z sqrt(k_s^2 s_p^4 tr L^2 + 2 k_s lambda_max s_p^2
  phi_stop)`` of the true phi near phi_stop.

The stop is decided when the de-biased phi is <= the configured phi_stop; the true phi is
then <= ``phi_stop + m``, which becomes the phi_stop of the gains: the level that t_conv
(first true phi <= phi_stop) and the summaries use, and the base of the restart test
(restart_ratio * phi_stop). ``phi_bias`` is the noise mean less m, so that the supervisor's
tests of ``phi_f - phi_bias`` against the widened phi_stop are the tests of the de-biased
phi against the configured phi_stop (stop when below, switch only when above). With no
declared noise (sigma = 0) nothing changes. Velocity noise (``velocity.source:
differentiate``) is not allowed for here: eps_v, rate_tol and stop_speed stay as configured.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

__all__ = ['NOISE_Z', 'NOISE_FILTER_S', 'NoiseAllowance', 'noise_allowance',
           'widen_for_noise']

NOISE_Z = 3.0           # quantile of the noise allowed for, in standard deviations
NOISE_FILTER_S = 0.25   # s, time constant of the supervisor's average of phi


@dataclass(frozen=True)
class NoiseAllowance:
    """What pose noise contributes to each supervisor quantity (module docstring)."""

    pose_filter: float   # gain of the supervisor's pose average per control period
    phi_bias: float      # mean potential of the averaged noise alone [J]
    phi_margin: float    # m: z std of the de-biased phi at phi = phi_stop [J]
    dist: float          # distance to G_sigma [m]
    heading: float       # |th - th_sigma| per robot [rad]


def noise_allowance(lap, k_s: float, phi_stop: float, sigma_p: float, sigma_y: float,
                    period: float, z: float = NOISE_Z,
                    tau: float = NOISE_FILTER_S) -> NoiseAllowance:
    """The noise allowances for a Laplacian ``lap`` at control ``period`` [s]."""
    lap = np.asarray(lap, dtype=float)
    a = 1.0 - math.exp(-period / tau)
    shrink = math.sqrt(a / (2.0 - a))
    s_p, s_y = float(sigma_p) * shrink, float(sigma_y) * shrink
    var_p = s_p * s_p
    eig = np.linalg.eigvalsh(lap) if lap.size else np.zeros(0)
    rank = int(np.sum(eig > 1e-9 * max(1.0, float(np.max(np.abs(eig), initial=0.0)))))
    lam_max = float(np.max(eig, initial=0.0))
    var_phi = (k_s * var_p) ** 2 * float(np.sum(eig ** 2)) + \
        2.0 * k_s * lam_max * var_p * phi_stop
    return NoiseAllowance(
        pose_filter=a,
        phi_bias=k_s * var_p * float(np.sum(eig)),
        phi_margin=z * math.sqrt(var_phi),
        dist=s_p * (math.sqrt(rank) + z / math.sqrt(2.0)) if rank else 0.0,
        heading=z * s_y)


def widen_for_noise(gains, lap, sigma_p: float, sigma_y: float, period: float):
    """``gains`` whose stop and switching tests allow for the declared noise: on the
    averaged poses (``pose_filter``), phi de-biased (``phi_bias``), phi_stop, delta_m and
    heading_tol widened. Returns ``gains`` itself when both standard deviations are zero."""
    if sigma_p <= 0.0 and sigma_y <= 0.0:
        return gains
    al = noise_allowance(lap, gains.k_s, gains.phi_stop, sigma_p, sigma_y, period)
    return replace(gains, pose_filter=al.pose_filter, phi_bias=al.phi_bias - al.phi_margin,
                   phi_stop=gains.phi_stop + al.phi_margin, delta_m=gains.delta_m + al.dist,
                   heading_tol=gains.heading_tol + al.heading)
