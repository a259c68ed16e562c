"""Velocity-commanded bases: the driver's nominal integrator, the base's wheel-speed loop and
the closed loop of the whole velocity chain (issue 7).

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
* :func:`simulate_velocity_batch`: :func:`pbc_formation.core.scenario.simulate_batch` with
  the velocity chain between the controller and the plant (same audit, same summaries,
  plus the base's tracking error and saturation), batched over scenarios.

Arrays (..., N) per robot, SI units.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from pbc_formation.core import drive
from pbc_formation.core import dynamics as dyn
from pbc_formation.core.errors import ConfigError

__all__ = ['VelocityLimits', 'NominalIntegrator', 'base_wrench', 'base_hold',
           'simulate_velocity_batch', 'limits_from_config', 'base_from_config']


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

    def _rates(self, v, w, u_s, u_r):
        lim = self.limits
        dv = (u_s + self.theta * w * w) / self.mass
        dw = (u_r - self.theta * w * v) / self.inertia
        return _clip(dv, lim._bound(lim.max_accel)), _clip(dw, lim._bound(lim.max_yaw_accel))

    def step(self, tau_l, tau_r, period: float):
        """Hold (tau_L, tau_R) [N m] over ``period`` [s]; return the new twist (v, w).

        A non-finite torque raises ValueError and leaves the state unchanged.
        """
        tau_l = np.asarray(tau_l, dtype=float)
        tau_r = np.asarray(tau_r, dtype=float)
        if not (np.all(np.isfinite(tau_l)) and np.all(np.isfinite(tau_r))):
            raise ValueError(f'non-finite wheel torque {tau_l.tolist()}, {tau_r.tolist()}')
        u_s, u_r = drive.body_wrench(tau_l, tau_r, self.wheel_radius, self.half_track)
        if self.v.ndim == 0:   # one robot (the driver node): the same RK4 on Python floats
            return self._step_scalar(float(u_s), float(u_r), period)
        h = period / self.substeps
        v, w = self.v, self.w
        for _ in range(self.substeps):
            a1, b1 = self._rates(v, w, u_s, u_r)
            a2, b2 = self._rates(v + 0.5 * h * a1, w + 0.5 * h * b1, u_s, u_r)
            a3, b3 = self._rates(v + 0.5 * h * a2, w + 0.5 * h * b2, u_s, u_r)
            a4, b4 = self._rates(v + h * a3, w + h * b3, u_s, u_r)
            v = v + (h / 6.0) * (a1 + 2 * a2 + 2 * a3 + a4)
            w = w + (h / 6.0) * (b1 + 2 * b2 + 2 * b3 + b4)
        # accelerations that hit their limit: the exact rates were clipped above
        raw_dv = (u_s + self.theta * self.w ** 2) / self.mass
        raw_dw = (u_r - self.theta * self.w * self.v) / self.inertia
        lim = self.limits
        hit = (np.abs(raw_dv) > lim._bound(lim.max_accel)) | \
            (np.abs(raw_dw) > lim._bound(lim.max_yaw_accel))
        vmax, wmax = lim._bound(lim.max_speed), lim._bound(lim.max_yaw_rate)
        hit = hit | (np.abs(v) > vmax) | (np.abs(w) > wmax)
        self.v = _clip(v, vmax)
        self.w = _clip(w, wmax)
        self.limited = self.limited + hit
        return self.v.copy(), self.w.copy()

    def _step_scalar(self, u_s: float, u_r: float, period: float):
        """:meth:`step` for one robot, operation for operation on floats (~20x faster)."""
        lim = self.limits
        amax, bmax = lim._bound(lim.max_accel), lim._bound(lim.max_yaw_accel)
        vmax, wmax = lim._bound(lim.max_speed), lim._bound(lim.max_yaw_rate)
        m, inr, tq = float(self.mass), float(self.inertia), float(self.theta)

        def rates(v, w):
            dv = (u_s + tq * w * w) / m
            dw = (u_r - tq * w * v) / inr
            return min(max(dv, -amax), amax), min(max(dw, -bmax), bmax)

        h = period / self.substeps
        v0, w0 = float(self.v), float(self.w)
        v, w = v0, w0
        for _ in range(self.substeps):
            a1, b1 = rates(v, w)
            a2, b2 = rates(v + 0.5 * h * a1, w + 0.5 * h * b1)
            a3, b3 = rates(v + 0.5 * h * a2, w + 0.5 * h * b2)
            a4, b4 = rates(v + h * a3, w + h * b3)
            v = v + (h / 6.0) * (a1 + 2 * a2 + 2 * a3 + a4)
            w = w + (h / 6.0) * (b1 + 2 * b2 + 2 * b3 + b4)
        hit = abs((u_s + tq * w0 * w0) / m) > amax or abs((u_r - tq * w0 * v0) / inr) > bmax \
            or abs(v) > vmax or abs(w) > wmax
        v = min(max(v, -vmax), vmax)
        w = min(max(w, -wmax), wmax)
        self.v = np.asarray(v)
        self.w = np.asarray(w)
        self.limited = self.limited + int(hit)
        return v, w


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
    integrate = dyn.integrate_hold_scalar if np.ndim(state) == 2 and \
        np.shape(state)[-1] <= 24 else dyn.integrate_hold
    for _ in range(substeps):
        u_s, u_r, sat = base_wrench(state[..., dyn.V, :], state[..., dyn.W, :], v_cmd, w_cmd,
                                    mass, inertia, wheel_radius, half_track, omega_b,
                                    torque_limit)
        state = integrate(state, np.asarray(u_s), np.asarray(u_r), h, 1, mass, inertia, theta)
        sat_count = sat_count + sat
    return state, sat_count


def limits_from_config(values: dict) -> VelocityLimits:
    """The driver's :class:`VelocityLimits` from a config's values (``driver.max_*``)."""
    return VelocityLimits(values['driver.max_speed'], values['driver.max_yaw_rate'],
                          values['driver.max_accel'], values['driver.max_yaw_accel'])


def base_from_config(values: dict) -> tuple:
    """(omega_b [rad/s], torque_limit [N m]) of the simulated base (``base.*``)."""
    return 2.0 * math.pi * values['base.bandwidth'], values['base.torque_limit']


def simulate_velocity_batch(cfg, scheme: str | None = None, uncertainties=None, seeds=None,
                            duration: float | None = None, record: bool = True):
    """The closed loop of :func:`~pbc_formation.core.scenario.simulate_batch` with a
    velocity-controlled base: controller -> (wheel torque limit) -> nominal integrator ->
    held twist -> base wheel-speed loop -> true plant.

    Same :class:`~pbc_formation.core.scenario.SimResult` (series and summary keys, the
    energy audit with the true parameters), plus per run ``base`` = {``tracking_error_max``
    (max |v_c - v| [m/s]), ``yaw_tracking_error_max`` [rad/s], ``saturated_fraction`` (share
    of plant sub-steps with a saturated wheel), ``limited_fraction`` (share of periods with
    a driver limit active)} and series ``v_cmd``, ``w_cmd`` (K, B, N).
    """
    from pbc_formation.core.controllers import make_controller
    from pbc_formation.core.energy import EnergyLedger, lyapunov
    from pbc_formation.core.estimation import PoseNoise, VelocityEstimator
    from pbc_formation.core.scenario import (SimResult, first_crossing, mean_error_first,
                                             record_step, run_metrics)

    scheme = scheme or cfg.scheme
    v = cfg.values
    seeds = [v['seed']] if seeds is None else list(seeds)
    b = len(seeds)
    if uncertainties is None:
        uncertainties = [v['uncertainty']] * b
    uncertainties = np.broadcast_to(np.asarray(uncertainties, float), (b,))
    duration = v['duration'] if duration is None else float(duration)
    fleet = cfg.fleet
    n = fleet.n
    gains = cfg.gains(scheme)
    est = [cfg.estimates(u) for u in uncertainties]
    theta_hat0 = np.stack([e.theta for e in est])
    mass_hat = np.stack([e.mass for e in est])
    inertia_hat = np.stack([e.inertia for e in est])
    ctrl = make_controller(scheme, gains, cfg.formation, theta_hat0, (b,), mass_hat=mass_hat,
                           inertia_hat=inertia_hat)
    integ = NominalIntegrator(mass_hat, inertia_hat, theta_hat0.copy(),
                              fleet.wheel_radius, fleet.half_track, limits_from_config(v))
    omega_b, base_limit = base_from_config(v)
    poses = [cfg.initial_poses(s) for s in seeds]
    state = dyn.make_state(np.stack([p[0] for p in poses]), np.stack([p[1] for p in poses]),
                           np.stack([p[2] for p in poses]))
    dt = cfg.control_period
    sub = cfg.substeps
    steps = int(round(duration / dt))
    mass, inertia, theta = fleet.mass, fleet.inertia, fleet.theta
    gamma = gains.gamma if scheme == 'apbvc' else None
    pos_std, yaw_std = v['mocap.position_noise'], v['mocap.yaw_noise']
    noise = PoseNoise(v['seed'], seeds, fleet.n, pos_std, yaw_std)   # per scenario
    differentiate = v['velocity.source'] == 'differentiate'
    estimator = VelocityEstimator(v['velocity.filter_hz'], v['velocity.window']) \
        if differentiate else None
    form = cfg.formation
    limit = v.get('wheel_torque_limit')

    def true_energy(st, th_hat):
        kappa, _ = dyn.kinetic_energy(st, mass, inertia)
        phi = form.potential(st[:, dyn.X], st[:, dyn.Y], gains.k_s)
        return phi, lyapunov(kappa, phi, theta, th_hat, gamma)

    _, v0 = true_energy(state, ctrl.state.theta_hat)
    ledger = EnergyLedger(v0)
    k_rec = steps + 1
    names = ('x', 'y', 'th', 'v', 'w', 'theta_hat', 'u_s', 'u_r', 'v_cmd', 'w_cmd')
    series = {nm: np.full((k_rec, b, n), np.nan) for nm in names} if record else {}
    series.update({nm: np.full((k_rec, b), np.nan) for nm in
                   ('phi', 'V', 'D', 'residual', 'error', 'sigma', 'stopped')})
    diverged = np.zeros(b, dtype=bool)
    t_div = np.full(b, np.nan)
    u_s = np.zeros((b, n))
    u_r = np.zeros((b, n))
    v_cmd = np.zeros((b, n))
    w_cmd = np.zeros((b, n))
    track_v = np.zeros(b)
    track_w = np.zeros(b)
    sat_steps = np.zeros(b)
    z_prev = state[:, dyn.Z].copy()
    wall0 = time.perf_counter()
    with np.errstate(all='ignore'):
        for k in range(k_rec):
            t = k * dt
            x, y, th = state[:, dyn.X], state[:, dyn.Y], state[:, dyn.TH]
            phi, val = true_energy(state, ctrl.state.theta_hat)
            res = ledger.update(val, np.sum(state[:, dyn.Z] - z_prev, axis=-1), gains.b_s)
            z_prev = state[:, dyn.Z].copy()
            bad = ~np.all(np.isfinite(state), axis=(-2, -1)) | (np.abs(phi) > 1e12)
            newly = bad & ~diverged
            if np.any(newly):
                t_div = np.where(newly, t, t_div)
                diverged |= newly
            track_v = np.fmax(track_v, np.max(np.abs(v_cmd - state[:, dyn.V]), axis=-1))
            track_w = np.fmax(track_w, np.max(np.abs(w_cmd - state[:, dyn.W]), axis=-1))
            mx, my, mth = noise.apply(x, y, th)
            if differentiate:
                mv, mw = estimator.update(mx, my, mth, dt if k > 0 else 0.0)
            else:
                mv, mw = state[:, dyn.V], state[:, dyn.W]
            if k < steps:
                out = ctrl.step(t, mx, my, mth, mv, mw, dt)
                tl, tr = drive.wheel_torques(out.u_s, out.u_r, fleet.wheel_radius,
                                             fleet.half_track)
                if limit is not None:   # the driver's motor model, ratio kept
                    tl, tr, _ = drive.saturate_pair(tl, tr, limit)
                tl = np.where(diverged[:, None] | ~np.isfinite(tl), 0.0, tl)
                tr = np.where(diverged[:, None] | ~np.isfinite(tr), 0.0, tr)
                u_s, u_r = drive.body_wrench(tl, tr, fleet.wheel_radius, fleet.half_track)
                if limit is not None:
                    ctrl.applied(u_s)
                v_cmd, w_cmd = integ.step(tl, tr, dt)
            fields = () if not record else (
                ('x', x), ('y', y), ('th', th), ('v', state[:, dyn.V]),
                ('w', state[:, dyn.W]), ('theta_hat', ctrl.state.theta_hat), ('u_s', u_s),
                ('u_r', u_r), ('v_cmd', v_cmd), ('w_cmd', w_cmd))
            record_step(series, k, fields, phi, val, ledger, res, form.error(x, y),
                        ctrl.state)
            if k == steps:
                break
            if b == 1:   # one scenario: the plant's scalar RK4 (same operations, faster)
                new, sat = base_hold(state[0], v_cmd[0], w_cmd[0], dt, sub, mass, inertia,
                                     theta, fleet.wheel_radius, fleet.half_track, omega_b,
                                     base_limit)
                new, sat = new[None], sat[None]
            else:
                new, sat = base_hold(state, v_cmd, w_cmd, dt, sub, mass, inertia, theta,
                                     fleet.wheel_radius, fleet.half_track, omega_b,
                                     base_limit)
            sat_steps = sat_steps + np.any(sat > 0, axis=-1) * np.max(sat, axis=-1)
            state = np.where(diverged[:, None, None], state, new)
    wall = time.perf_counter() - wall0
    tgrid = np.arange(k_rec) * dt
    t_conv = first_crossing(tgrid, series['phi'], gains.phi_stop)
    k_mean = mean_error_first(duration, dt)
    limited = np.max(integ.limited, axis=-1) / max(steps, 1)
    summaries = []
    for i in range(b):
        summaries.append({
            'scheme': scheme, 'uncertainty': float(uncertainties[i]), 'seed': int(seeds[i]),
            'duration': duration,
            **run_metrics(t_conv[i], diverged[i], ctrl.state.stopped[i],
                          np.sum(series['error'][k_mean:, i]), k_rec - k_mean),
            't_conv': None if not np.isfinite(t_conv[i]) else float(t_conv[i]),
            'phi_final': float(series['phi'][-1, i]), 'phi_stop': gains.phi_stop,
            'formation_error_m': float(series['error'][-1, i]),
            'switches': int(ctrl.state.switches[i]), 'stopped': bool(ctrl.state.stopped[i]),
            't_stop': None if not np.isfinite(ctrl.state.t_stop[i])
            else float(ctrl.state.t_stop[i]),
            'theta_hat_final': [float(q) for q in ctrl.state.theta_hat[i]],
            'theta_true': [float(q) for q in theta],
            'energy': {'V0': float(ledger.v0[i]), 'V_final': float(series['V'][-1, i]),
                       'dissipated': float(ledger.dissipated[i]),
                       'residual': float(ledger.residual[i]),
                       'max_leak': float(max(ledger.max_leak[i], 0.0))},
            'diverged': bool(diverged[i]),
            't_diverged': None if not np.isfinite(t_div[i]) else float(t_div[i]),
            'wall_s': wall / b,
            'base': {'tracking_error_max': float(track_v[i]),
                     'yaw_tracking_error_max': float(track_w[i]),
                     'saturated_fraction': float(sat_steps[i] / max(steps * sub, 1)),
                     'limited_fraction': float(limited[i])},
        })
    return SimResult(scheme=scheme, t=tgrid, series=series, summaries=summaries, wall_s=wall,
                     meta={'robots': list(fleet.names), 'control_rate': v['control_rate'],
                           'substeps': sub, 'k_s': gains.k_s, 'phi_stop': gains.phi_stop,
                           'driver_output': 'velocity', 'base_bandwidth_hz':
                           v['base.bandwidth']})
