"""Velocity-commanded bases: the driver's nominal integrator, the base's wheel-speed loop and
the two as the closed loop's actuator block (issue 7).

Most lab robots take a twist (ros2_control's diff_drive_controller: ``cmd_vel``), not wheel
torques. The chain is then::

    controller --tau--> NominalIntegrator --(v_c, w_c)--> base wheel-speed loop --tau_b--> robot

* :class:`NominalIntegrator` (driver side). State: the commanded twist (v_c, w_c) (..., N).
  Input: wheel torques (tau_L, tau_R) [N m] held over one control period. Output: the twist
  at the end of the period. It integrates the reduced dynamics of docs/theory.md with
  the NOMINAL parameters (m_hat, I_hat, Theta_hat = m_hat d_hat)::

      m_hat v_c' = u_s + Theta_hat w_c^2,    I_hat w_c' = u_r - Theta_hat w_c v_c

  with (u_s, u_r) from the wheel map, so the commanded twist is the velocity the robot
  would have if the nominal model were true and the controller's torque were applied. The
  accelerations are clipped to ``max_accel`` / ``max_yaw_accel`` and the velocities to
  ``max_speed`` / ``max_yaw_rate`` (0: no limit). RK4 with ``substeps`` steps per period;
  with zero torque and no limit active the nominal kinetic energy
  m_hat v_c^2 / 2 + I_hat w_c^2 / 2 is conserved (the Coriolis terms cancel), as for the
  plant.
* :func:`base_hold` (base side, the simulator's velocity-controlled base). No state beyond
  the plant's. Input: the commanded twist, held. Each plant sub-step, a proportional
  wheel-speed loop of bandwidth ``omega_b`` [rad/s] computes the wheel torques of
  u_s = m omega_b (v_c - v), u_r = I omega_b (w_c - w) (the base's own tuning on the true
  m, I: without the Coriolis coupling each channel is a first-order lag of bandwidth
  omega_b), saturates them per wheel at ``torque_limit`` [N m] (ratio kept) and advances
  the true plant one RK4 sub-step. In wheel terms this is tau = K (omega_ref - omega) with
  a 2x2 gain K = r_w^2 omega_b/2 [[m/2 + I/(2 c^2), m/2 - I/(2 c^2)], ...].
* :class:`VelocityActuator`: the actuator block of the closed loop
  (:class:`pbc_formation.core.loop.Loop`) made of the two, batched over scenarios
  (:func:`pbc_formation.core.scenario.simulate_velocity_batch`, the simulator node's
  velocity base).

Arrays (..., N) per robot, SI units.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pbc_formation.core import drive
from pbc_formation.core import dynamics as dyn
from pbc_formation.core.errors import ConfigError

__all__ = ['VelocityLimits', 'NominalIntegrator', 'base_wrench', 'base_hold',
           'VelocityActuator', 'limits_from_config', 'base_from_config']


@dataclass(frozen=True)
class VelocityLimits:
    """Driver-side limits of the commanded twist; 0 or inf: no limit.

    ``max_speed`` [m/s], ``max_yaw_rate`` [rad/s], ``max_accel`` [m/s^2],
    ``max_yaw_accel`` [rad/s^2].
    """

    max_speed: float = 0.0
    max_yaw_rate: float = 0.0
    max_accel: float = 0.0
    max_yaw_accel: float = 0.0

    def __post_init__(self):
        for name in ('max_speed', 'max_yaw_rate', 'max_accel', 'max_yaw_accel'):
            val = getattr(self, name)
            if not (isinstance(val, (int, float)) and not math.isnan(val) and val >= 0):
                raise ConfigError(f'driver.{name}', val, 'a number >= 0 (0: no limit)')

    @staticmethod
    def _bound(value: float) -> float:
        return math.inf if value == 0 else float(value)


def _clip(a, bound):
    return a if bound == math.inf else np.clip(a, -bound, bound)


def _clip_float(a, bound):
    return min(max(a, -bound), bound)


class NominalIntegrator:
    """Wheel torques -> commanded twist through the nominal reduced dynamics.

    See the module docstring. Parameters: ``mass_hat`` [kg], ``inertia_hat`` [kg m^2],
    ``theta_hat`` = m_hat d_hat [kg m], ``wheel_radius`` [m], ``half_track`` [m] (each
    broadcastable to (..., N)), :class:`VelocityLimits`, ``substeps`` RK4 steps per period.
    State: ``v``, ``w`` (the last commanded twist), ``limited`` (count of periods in which a
    limit was active, per robot).
    """

    def __init__(self, mass_hat, inertia_hat, theta_hat, wheel_radius, half_track,
                 limits: VelocityLimits = VelocityLimits(), substeps: int = 4):
        self.mass = np.asarray(mass_hat, dtype=float)
        self.inertia = np.asarray(inertia_hat, dtype=float)
        self.theta = np.asarray(theta_hat, dtype=float)
        if not (np.all(self.mass > 0) and np.all(self.inertia > 0)):
            raise ConfigError('estimated_mass/estimated_inertia',
                              [self.mass.tolist(), self.inertia.tolist()],
                              'positive nominal mass and inertia')
        self.wheel_radius = np.asarray(wheel_radius, dtype=float)
        self.half_track = np.asarray(half_track, dtype=float)
        self.limits = limits
        self.substeps = int(substeps)
        if self.substeps < 1:
            raise ValueError('substeps must be >= 1')
        shape = np.broadcast_shapes(self.mass.shape, self.inertia.shape, self.theta.shape)
        self.v = np.zeros(shape)
        self.w = np.zeros(shape)
        self.limited = np.zeros(shape, dtype=np.int64)

    def reset(self, v=0.0, w=0.0) -> None:
        """Set the commanded twist (e-stop, watchdog: zero; or a measured twist)."""
        self.v = np.broadcast_to(np.asarray(v, dtype=float), self.v.shape).copy()
        self.w = np.broadcast_to(np.asarray(w, dtype=float), self.w.shape).copy()

    def step(self, tau_l, tau_r, period: float):
        """Hold (tau_L, tau_R) [N m] over ``period`` [s]; return the new twist (v, w).

        A non-finite torque raises ValueError and leaves the state unchanged. One robot (the
        driver node) steps on Python floats, the same operations (~20x faster).
        """
        tau_l = np.asarray(tau_l, dtype=float)
        tau_r = np.asarray(tau_r, dtype=float)
        if not (np.all(np.isfinite(tau_l)) and np.all(np.isfinite(tau_r))):
            raise ValueError(f'non-finite wheel torque {tau_l.tolist()}, {tau_r.tolist()}')
        u_s, u_r = drive.body_wrench(tau_l, tau_r, self.wheel_radius, self.half_track)
        lim = self.limits
        amax, bmax = lim._bound(lim.max_accel), lim._bound(lim.max_yaw_accel)
        vmax, wmax = lim._bound(lim.max_speed), lim._bound(lim.max_yaw_rate)
        one = self.v.ndim == 0
        if one:
            m, inr, tq = float(self.mass), float(self.inertia), float(self.theta)
            u_s, u_r, v0, w0 = float(u_s), float(u_r), float(self.v), float(self.w)
            clip = _clip_float
        else:
            m, inr, tq, v0, w0 = self.mass, self.inertia, self.theta, self.v, self.w
            clip = _clip

        def rates(v, w):
            return clip((u_s + tq * w * w) / m, amax), clip((u_r - tq * w * v) / inr, bmax)

        h = period / self.substeps
        v, w = v0, w0
        for _ in range(self.substeps):
            a1, b1 = rates(v, w)
            a2, b2 = rates(v + 0.5 * h * a1, w + 0.5 * h * b1)
            a3, b3 = rates(v + 0.5 * h * a2, w + 0.5 * h * b2)
            a4, b4 = rates(v + h * a3, w + h * b3)
            v = v + (h / 6.0) * (a1 + 2 * a2 + 2 * a3 + a4)
            w = w + (h / 6.0) * (b1 + 2 * b2 + 2 * b3 + b4)
        # accelerations that hit their limit (the exact rates were clipped above), speeds
        hit = (abs((u_s + tq * w0 * w0) / m) > amax) | (abs((u_r - tq * w0 * v0) / inr) > bmax) \
            | (abs(v) > vmax) | (abs(w) > wmax)
        v, w = clip(v, vmax), clip(w, wmax)
        self.v, self.w = np.asarray(v), np.asarray(w)
        self.limited = self.limited + hit
        return (v, w) if one else (v.copy(), w.copy())


def base_wrench(v, w, v_cmd, w_cmd, mass, inertia, wheel_radius, half_track, omega_b,
                torque_limit=0.0):
    """The base loop's (u_s [N], u_r [N m], saturated) for the twist error (module doc)."""
    u_s = mass * omega_b * (v_cmd - v)
    u_r = inertia * omega_b * (w_cmd - w)
    if not torque_limit:
        return u_s, u_r, np.zeros(np.shape(u_s), dtype=bool)
    tl, tr = drive.wheel_torques(u_s, u_r, wheel_radius, half_track)
    tl, tr, sat = drive.saturate_pair(tl, tr, torque_limit)
    u_s, u_r = drive.body_wrench(tl, tr, wheel_radius, half_track)
    return u_s, u_r, sat


def base_hold(state, v_cmd, w_cmd, period, substeps, mass, inertia, theta, wheel_radius,
              half_track, omega_b, torque_limit=0.0):
    """Advance the true plant ``state`` (..., 6, N) by one control ``period`` with the twist
    (v_cmd, w_cmd) held, the wheel-speed loop evaluated every sub-step (module doc).

    Returns (new state, number of sub-steps with a saturated wheel (..., N)).
    """
    h = period / substeps
    sat_count = np.zeros(np.shape(state[..., dyn.V, :]), dtype=np.int64)
    for _ in range(substeps):
        u_s, u_r, sat = base_wrench(state[..., dyn.V, :], state[..., dyn.W, :], v_cmd, w_cmd,
                                    mass, inertia, wheel_radius, half_track, omega_b,
                                    torque_limit)
        state = dyn.integrate_hold(state, u_s, u_r, h, 1, mass, inertia, theta)
        sat_count = sat_count + sat
    return state, sat_count


def limits_from_config(values: dict) -> VelocityLimits:
    """The driver's :class:`VelocityLimits` from a config's values (``driver.max_*``)."""
    return VelocityLimits(values['driver.max_speed'], values['driver.max_yaw_rate'],
                          values['driver.max_accel'], values['driver.max_yaw_accel'])


def base_from_config(values: dict) -> tuple:
    """(omega_b [rad/s], torque_limit [N m]) of the simulated base (``base.*``)."""
    return 2.0 * math.pi * values['base.bandwidth'], values['base.torque_limit']


class VelocityActuator:
    """The actuator block of a velocity-commanded base: controller torques (saturated at
    ``limit`` [N m], ratio kept) -> the driver's :class:`NominalIntegrator` -> held twist
    ``cmd`` (B, N) -> :func:`base_hold` (``omega_b`` [rad/s], ``base_limit`` [N m]).
    State: the twist, the maximal tracking errors ``track`` (2, B), the saturated plant
    sub-steps ``sat_steps`` (B,)."""

    extra = ('v_cmd', 'w_cmd')   # series the loop records

    def __init__(self, fleet, b, period, integrator, omega_b, base_limit, limit=None):
        self.fleet, self.period, self.integ = fleet, period, integrator
        self.omega_b, self.base_limit, self.limit = omega_b, base_limit, limit
        self.cmd = (np.zeros((b, fleet.n)), np.zeros((b, fleet.n)))
        self.track = np.zeros((2, b))
        self.sat_steps = np.zeros(b)

    def command(self, ctrl, u_s, u_r, diverged):
        """(the twist to hold, (u_s, u_r) as applied) for the controller's output."""
        fl = self.fleet
        tl, tr = drive.wheel_torques(u_s, u_r, fl.wheel_radius, fl.half_track)
        if self.limit is not None:   # the driver's motor model, ratio kept
            tl, tr, _ = drive.saturate_pair(tl, tr, self.limit)
        tl = np.where(diverged[:, None] | ~np.isfinite(tl), 0.0, tl)
        tr = np.where(diverged[:, None] | ~np.isfinite(tr), 0.0, tr)
        u_s, u_r = drive.body_wrench(tl, tr, fl.wheel_radius, fl.half_track)
        if self.limit is not None:
            ctrl.applied(u_s)
        self.cmd = self.integ.step(tl, tr, self.period)
        return self.cmd, (u_s, u_r)

    def twist(self, v_cmd, w_cmd):
        """The command of a twist (N,) as sent (a stale one is zero: the base brakes)."""
        self.cmd = (np.asarray(v_cmd, float)[None], np.asarray(w_cmd, float)[None])
        return self.cmd

    def hold(self, plant, state, cmd):
        """``state`` after one period with the twist ``cmd`` held, tracked by the base."""
        fl = self.fleet
        new, sat = base_hold(state, cmd[0], cmd[1], plant.period, plant.substeps,
                             *plant.params, fl.wheel_radius, fl.half_track, self.omega_b,
                             self.base_limit)
        self.sat_steps = self.sat_steps + np.any(sat > 0, axis=-1) * np.max(sat, axis=-1)
        return new

    def observe(self, state):
        """The base's tracking error |v_c - v|, |w_c - w| (max over the run)."""
        for j, row in enumerate((dyn.V, dyn.W)):
            self.track[j] = np.fmax(self.track[j],
                                    np.max(np.abs(self.cmd[j] - state[:, row]), axis=-1))

    def summary(self, i, steps, substeps) -> dict:
        """The ``base`` entry of scenario ``i``'s summary."""
        limited = np.max(self.integ.limited, axis=-1) / max(steps, 1)
        return {'base': {'tracking_error_max': float(self.track[0, i]),
                         'yaw_tracking_error_max': float(self.track[1, i]),
                         'saturated_fraction': float(self.sat_steps[i] /
                                                     max(steps * substeps, 1)),
                         'limited_fraction': float(limited[i])}}
