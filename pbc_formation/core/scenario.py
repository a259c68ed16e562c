"""Headless closed loop: plant (true parameters) + controller (estimates), batched.

Per control period (``1 / control_rate``): measure the pose (optionally with mocap noise),
estimate velocities (ground truth or differentiated), run the controller, hold its output
(zero-order hold) over ``substeps`` RK4 steps of the plant, and audit the energy with the
true parameters. A leading batch axis B runs several scenarios (seeds, uncertainties) of one
scheme together; every scenario keeps its own supervisor, stop flag and energy ledger.
A scenario whose state turns non-finite is flagged ``diverged`` and frozen; the others go on.

Two implementations of the same loop: :func:`_loop_batch` on arrays (B, N), and for one
scenario with the scalar controller :func:`_loop_single` on Python floats (the vectorised
loop's cost at B = 1, N = 4 is numpy call overhead: 5x faster). Same operations in the same
order, results equal to rounding (sums over robots may be taken in another order).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from pbc_formation.core import drive
from pbc_formation.core.arrays import sum_robots
from pbc_formation.core import dynamics as dyn
from pbc_formation.core.config import Config
from pbc_formation.core.controllers import make_controller
from pbc_formation.core.energy import EnergyLedger, lyapunov
from pbc_formation.core.estimation import PoseNoise, VelocityEstimator
from pbc_formation.core.formation import laplacian_columns, potential_floats

__all__ = ['SimResult', 'simulate', 'simulate_batch', 'first_crossing', 'MEAN_ERROR_WINDOW',
           'mean_error_start', 'mean_error_first', 'run_metrics']

#: The thesis' metric for runs that do not converge (Sec. 5.2): the average Euclidean norm
#: of the formation error over the run's last part, the last 10 s (or the last quarter of a
#: shorter run).
MEAN_ERROR_WINDOW = 10.0


@dataclass
class SimResult:
    """Time series (first axis time, K samples at the control rate) and per-run summaries.

    ``t`` (K,) [s]; ``x, y, th, v, w, theta_hat, u_s, u_r`` (K, B, N); ``phi, V, D,
    residual, error, sigma, stopped`` (K, B); ``series`` is empty for ``record=False``.
    ``summaries``: one dict per scenario.
    """

    scheme: str
    t: np.ndarray
    series: dict
    summaries: list
    wall_s: float
    meta: dict = field(default_factory=dict)


def first_crossing(t, values, threshold):
    """First time ``values <= threshold`` along axis 0, NaN where never; shape values[0]."""
    hit = values <= threshold
    idx = np.argmax(hit, axis=0)
    found = np.any(hit, axis=0)
    return np.where(found, t[idx], np.nan)


def mean_error_start(duration: float) -> float:
    """Start [s] of the window of ``mean_error_m``: the last :data:`MEAN_ERROR_WINDOW`
    seconds of a run of ``duration``, or its last quarter if that is shorter."""
    return float(duration) - min(MEAN_ERROR_WINDOW, 0.25 * float(duration))


def mean_error_first(duration: float, dt: float) -> int:
    """Index of the first sample (period ``dt``) in the window of ``mean_error_m``."""
    return int(math.ceil(mean_error_start(duration) / dt - 1e-9))


def run_metrics(t_conv, diverged, stopped, err_sum, err_count) -> dict:
    """The thesis' metrics of one run: ``reached`` (phi crossed phi_stop at least once),
    ``converged`` (reached, and the practical stop holds at the end: the supervisor
    stopped and did not restart), ``mean_error_m`` (the formation error averaged over the
    window of :func:`mean_error_start`, from its sum and sample count)."""
    reached = bool(np.isfinite(t_conv)) and not bool(diverged)
    mean = float(err_sum / err_count) if err_count > 0 else math.nan
    return {'reached': reached, 'converged': reached and bool(stopped),
            'mean_error_m': mean if math.isfinite(mean) and not diverged else None}


class _Setup:
    """Everything a run needs, built once from the config (shared by both loops)."""

    def __init__(self, cfg, scheme, uncertainties, seeds, duration, impl):
        v = cfg.values
        self.scheme = scheme
        self.seeds = seeds
        self.b = b = len(seeds)
        self.uncertainties = uncertainties
        self.duration = duration
        self.fleet = fleet = cfg.fleet
        self.n = fleet.n
        self.gains = gains = cfg.gains(scheme)
        est = [cfg.estimates(u) for u in uncertainties]
        theta_hat0 = np.stack([e.theta for e in est])
        self.ctrl = make_controller(scheme, gains, cfg.formation, theta_hat0, (b,),
                                    mass_hat=np.stack([e.mass for e in est]), impl=impl,
                                    inertia_hat=np.stack([e.inertia for e in est]))
        poses = [cfg.initial_poses(s) for s in seeds]
        self.state = dyn.make_state(np.stack([p[0] for p in poses]),
                                    np.stack([p[1] for p in poses]),
                                    np.stack([p[2] for p in poses]))
        self.dt = cfg.control_period
        self.sub = cfg.substeps
        self.steps = int(round(duration / self.dt))
        self.k_mean = mean_error_first(duration, self.dt)
        self.gamma = gains.gamma if scheme == 'apbvc' else None
        self.pos_std, self.yaw_std = v['mocap.position_noise'], v['mocap.yaw_noise']
        # per scenario: its noise does not depend on the batch (both loops)
        self.noise = PoseNoise(v['seed'], seeds, cfg.fleet.n, self.pos_std, self.yaw_std)
        self.differentiate = v['velocity.source'] == 'differentiate'
        self.estimator = VelocityEstimator(v['velocity.filter_hz'], v['velocity.window']) \
            if self.differentiate else None
        self.form = cfg.formation
        self.limit = v.get('wheel_torque_limit')
        # largest |wheel torque| the controller asked for, per scenario (limit set only)
        self.peak_torque = np.zeros(b)

    def saturate(self, u_s, u_r):
        """The driver's saturation (ratio kept), if a wheel torque limit is set."""
        if self.limit is None:
            return u_s, u_r
        fl = self.fleet
        tl, tr = drive.wheel_torques(u_s, u_r, fl.wheel_radius, fl.half_track)
        self.peak_torque = np.fmax(self.peak_torque,
                                   np.max(np.maximum(np.abs(tl), np.abs(tr)), axis=-1))
        tl, tr, _ = drive.saturate_pair(tl, tr, self.limit)
        return drive.body_wrench(tl, tr, fl.wheel_radius, fl.half_track)


def simulate_batch(cfg: Config, scheme: str | None = None, uncertainties=None, seeds=None,
                   duration: float | None = None, record: bool = True,
                   impl: str = 'auto') -> SimResult:
    """Simulate B = len(seeds) scenarios of one scheme (uncertainty per scenario).

    ``record=False`` keeps no time series (``series`` is empty; the summaries are complete),
    which is what sweeps need. ``impl`` is passed to :func:`make_controller`; one scenario
    of a small fleet (B = 1, scalar controller) runs the loop on Python floats with the
    scalar plant (:func:`~pbc_formation.core.dynamics.integrate_hold_floats`), the same
    operations in the same order as the array loop, so the results agree to rounding.
    ``meta['plant']`` names the plant integrator: ``'floats'`` (that loop), else
    :data:`~pbc_formation.core.dynamics.PLANT_KERNEL` (``'c'``, ``'c-libm'`` or ``'numpy'``).
    """
    scheme = scheme or cfg.scheme
    v = cfg.values
    seeds = [v['seed']] if seeds is None else list(seeds)
    b = len(seeds)
    if uncertainties is None:
        uncertainties = [v['uncertainty']] * b
    uncertainties = np.broadcast_to(np.asarray(uncertainties, float), (b,))
    duration = v['duration'] if duration is None else float(duration)
    su = _Setup(cfg, scheme, uncertainties, seeds, duration, impl)
    wall0 = time.perf_counter()
    if b == 1 and su.ctrl.impl == 'scalar':
        fin = _loop_single(su, record)
        plant = 'floats'
    else:
        fin = _loop_batch(su, record)
        plant = dyn.PLANT_KERNEL
    wall = time.perf_counter() - wall0
    ctrl, gains, fleet = su.ctrl, su.gains, su.fleet
    theta = fleet.theta
    tgrid = np.arange(su.steps + 1) * su.dt
    t_conv, diverged, t_div = fin['t_conv'], fin['diverged'], fin['t_div']
    summaries = []
    for i in range(b):
        summaries.append({
            'scheme': scheme,
            'uncertainty': float(uncertainties[i]),
            'seed': int(seeds[i]),
            'duration': duration,
            **run_metrics(t_conv[i], diverged[i], ctrl.state.stopped[i], fin['err_sum'][i],
                          fin['err_count']),
            't_conv': None if not np.isfinite(t_conv[i]) else float(t_conv[i]),
            'phi_final': float(fin['phi'][i]),
            'phi_stop': gains.phi_stop,
            'formation_error_m': float(fin['error'][i]),
            'switches': int(ctrl.state.switches[i]),
            'stopped': bool(ctrl.state.stopped[i]),
            't_stop': None if not np.isfinite(ctrl.state.t_stop[i])
            else float(ctrl.state.t_stop[i]),
            'theta_hat_final': [float(q) for q in ctrl.state.theta_hat[i]],
            'theta_true': [float(q) for q in theta],
            'energy': {'V0': float(fin['v0'][i]), 'V_final': float(fin['V'][i]),
                       'dissipated': float(fin['dissipated'][i]),
                       'residual': float(fin['residual'][i]),
                       'max_leak': float(max(fin['max_leak'][i], 0.0))},
            'diverged': bool(diverged[i]),
            't_diverged': None if not np.isfinite(t_div[i]) else float(t_div[i]),
            # the torque asked for before the driver's saturation (wheel_torque_limit set)
            'peak_wheel_torque': None if su.limit is None else float(su.peak_torque[i]),
            'wall_s': wall / b,
        })
    return SimResult(scheme=scheme, t=tgrid, series=fin['series'], summaries=summaries,
                     wall_s=wall,
                     meta={'robots': list(fleet.names), 'control_rate': v['control_rate'],
                           'substeps': su.sub, 'k_s': gains.k_s, 'phi_stop': gains.phi_stop,
                           'plant': plant})


_VEC_NAMES = ('x', 'y', 'th', 'v', 'w', 'theta_hat', 'u_s', 'u_r')
_SCAL_NAMES = ('phi', 'V', 'D', 'residual', 'error', 'sigma', 'stopped')


def record_step(series, k, fields, phi, val, ledger, res, error, cstate) -> None:
    """Row ``k`` of the batched series: the (name, array) ``fields``, the energy audit
    (phi, V, D, residual), the formation ``error`` and the controller's sigma / stopped."""
    for nm, arr in fields:
        series[nm][k] = arr
    series['phi'][k] = phi
    series['V'][k] = val
    series['D'][k] = ledger.dissipated
    series['residual'][k] = res
    series['error'][k] = error
    series['sigma'][k] = cstate.sigma
    series['stopped'][k] = cstate.stopped


def _loop_batch(su: _Setup, record: bool) -> dict:
    """The closed loop on arrays (B, N) for a batch of scenarios."""
    b, n, dt, steps = su.b, su.n, su.dt, su.steps
    fleet, gains, ctrl, form = su.fleet, su.gains, su.ctrl, su.form
    mass, inertia, theta = fleet.mass, fleet.inertia, fleet.theta
    gamma, estimator = su.gamma, su.estimator
    state = su.state
    k_s = gains.k_s
    noisy = su.pos_std > 0 or su.yaw_std > 0

    def true_energy(st, theta_hat):
        # kappa_s of dyn.kinetic_energy (the same operations), phi of the true positions
        v = st[:, dyn.V]
        kappa = 0.5 * sum_robots(mass * v * v)
        phi = form.potential(st[:, dyn.X], st[:, dyn.Y], k_s)
        return phi, lyapunov(kappa, phi, theta, theta_hat, gamma)

    def not_finite(st):
        # a finite sum means every entry is finite; only other rows are looked at entry by
        # entry (a sum can overflow), so this is ~isfinite(st).all(axis=(-2, -1))
        bad = ~np.isfinite(np.add.reduce(st.reshape(b, -1), axis=-1))
        if bad.any():
            bad[bad] = ~np.isfinite(st[bad]).all(axis=(-2, -1))
        return bad

    phi0, v0 = true_energy(state, ctrl.state.theta_hat)
    ledger = EnergyLedger(v0)
    k_rec = steps + 1
    series = {}
    if record:
        series = {nm: np.full((k_rec, b, n), np.nan) for nm in _VEC_NAMES}
        series.update({nm: np.full((k_rec, b), np.nan) for nm in _SCAL_NAMES})
    phi_stop = gains.phi_stop
    t_conv = np.full(b, np.nan)
    diverged = np.zeros(b, dtype=bool)
    t_div = np.full(b, np.nan)
    u_s = np.zeros((b, n))
    u_r = np.zeros((b, n))
    z_prev = state[:, dyn.Z].copy()
    phi = val = None
    err_sum = np.zeros(b)
    k_mean = su.k_mean
    with np.errstate(all='ignore'):
        for k in range(k_rec):
            t = k * dt
            x, y, th = state[:, dyn.X], state[:, dyn.Y], state[:, dyn.TH]
            phi, val = true_energy(state, ctrl.state.theta_hat)
            error = form.error(x, y) if record or k >= k_mean else None
            if k >= k_mean:
                err_sum = err_sum + error
            z = state[:, dyn.Z]
            res = ledger.update(val, sum_robots(z - z_prev), ctrl.gains.b_s)
            z_prev = z
            hit = (phi <= phi_stop) & np.isnan(t_conv)
            if hit.any():
                t_conv[hit] = t
            bad = not_finite(state) | (np.abs(phi) > 1e12)
            newly = bad & ~diverged
            if newly.any():
                t_div[newly] = t
                diverged |= newly
            # measurement and control for this instant
            if noisy:
                mx, my, mth = su.noise.apply(x, y, th)
            else:
                mx, my, mth = x, y, th
            if estimator is not None:
                mv, mw = estimator.update(mx, my, mth, dt if k > 0 else 0.0)
            else:
                mv, mw = state[:, dyn.V], state[:, dyn.W]
            if k < steps:
                out = ctrl.step(t, mx, my, mth, mv, mw, dt)
                u_s, u_r = su.saturate(out.u_s, out.u_r)
                if su.limit is not None:
                    ctrl.applied(u_s)
                if diverged.any():
                    u_s = np.where(diverged[:, None], 0.0, u_s)
                    u_r = np.where(diverged[:, None], 0.0, u_r)
            if record:
                record_step(series, k, (('x', x), ('y', y), ('th', th),
                                        ('v', state[:, dyn.V]), ('w', state[:, dyn.W]),
                                        ('theta_hat', ctrl.state.theta_hat), ('u_s', u_s),
                                        ('u_r', u_r)),
                            phi, val, ledger, res, error, ctrl.state)
            if k == steps:
                break
            new = dyn.integrate_hold(state, u_s, u_r, dt, su.sub, mass, inertia, theta)
            state = np.where(diverged[:, None, None], state, new) if diverged.any() else new
    return {'series': series, 't_conv': t_conv, 'diverged': diverged, 't_div': t_div,
            'phi': phi, 'V': val, 'error': form.error(state[:, dyn.X], state[:, dyn.Y]),
            'v0': ledger.v0, 'dissipated': ledger.dissipated, 'residual': ledger.residual,
            'max_leak': ledger.max_leak, 'err_sum': err_sum, 'err_count': k_rec - k_mean}


def _loop_single(su: _Setup, record: bool) -> dict:
    """The closed loop of :func:`_loop_batch` for one scenario, on Python floats.

    Same order of operations; potential, energy and formation error are taken robot by robot
    (sums in index order), the plant by :func:`dyn.integrate_hold_floats`.
    """
    n, dt, steps, sub = su.n, su.dt, su.steps, su.sub
    fleet, gains, ctrl, form = su.fleet, su.gains, su.ctrl, su.form
    mass, inertia, theta = (a.tolist() for a in (fleet.mass, fleet.inertia, fleet.theta))
    gamma, estimator = su.gamma, su.estimator
    k_s, phi_stop = gains.k_s, gains.phi_stop
    ox, oy = form.ox.tolist(), form.oy.tolist()
    lap_cols = laplacian_columns(form.lap)
    noisy = su.pos_std > 0 or su.yaw_std > 0
    isfinite = math.isfinite

    def potential(xs, ys):
        return potential_floats(xs, ys, ox, oy, lap_cols, k_s)

    def error(xs, ys):
        erx = [a - c for a, c in zip(xs, ox)]
        ery = [a - c for a, c in zip(ys, oy)]
        mx = sum(erx) / n
        my = sum(ery) / n
        acc = 0.0
        for a, c in zip(erx, ery):
            a -= mx
            c -= my
            acc += a * a + c * c
        return math.sqrt(acc)

    def energy(xs, ys, vs, th_hat):
        phi = potential(xs, ys)
        kappa = 0.0
        for m, vi in zip(mass, vs):
            kappa += m * vi * vi
        val = 0.5 * kappa + phi
        if gamma is not None:
            acc = 0.0
            for tq, q in zip(theta, th_hat):
                e = tq - q
                acc += e * e
            val = val + acc / (2.0 * gamma)
        return phi, val

    xs, ys, ths, vs, ws, zs = su.state[0].tolist()
    th_hat = ctrl.state.theta_hat.ravel().tolist()
    phi, v0 = energy(xs, ys, vs, th_hat)
    dissipated = 0.0
    residual = 0.0
    max_leak = 0.0
    t_conv = math.nan
    diverged = False
    t_div = math.nan
    us = [0.0] * n
    ur = [0.0] * n
    z_prev = zs
    rec = {nm: [] for nm in _VEC_NAMES + _SCAL_NAMES} if record else None
    val = v0
    step_floats = ctrl.step_floats if su.limit is None else None
    err_sum = 0.0
    k_mean = su.k_mean
    with np.errstate(all='ignore'):
        for k in range(steps + 1):
            t = k * dt
            phi, val = energy(xs, ys, vs, th_hat)
            err_k = error(xs, ys) if record or k >= k_mean else None
            if k >= k_mean:
                err_sum += err_k
            dz = 0.0
            for a, c in zip(zs, z_prev):
                dz += a - c
            dissipated = dissipated + ctrl.gains.b_s * dz
            residual = val - v0 + dissipated
            if residual > max_leak:     # np.fmax: a NaN residual is ignored
                max_leak = residual
            z_prev = zs
            if phi <= phi_stop and t_conv != t_conv:
                t_conv = t
            if not diverged:
                # a finite total means every entry is finite; else look at each one
                fin = isfinite(sum(xs) + sum(ys) + sum(ths) + sum(vs) + sum(ws) + sum(zs)) \
                    or all(isfinite(q) for r in (xs, ys, ths, vs, ws, zs) for q in r)
                if not fin or abs(phi) > 1e12:
                    diverged = True
                    t_div = t
            if noisy:
                mx, my, mth = su.noise.apply(np.array([xs]), np.array([ys]), np.array([ths]))
            else:
                mx, my, mth = xs, ys, ths
            if estimator is not None:
                mv, mw = estimator.update(np.asarray(mx, float).reshape(1, n),
                                          np.asarray(my, float).reshape(1, n),
                                          np.asarray(mth, float).reshape(1, n),
                                          dt if k > 0 else 0.0)
            else:
                mv, mw = vs, ws
            if k < steps:
                if step_floats is not None:
                    u_s, u_r = step_floats(t, mx, my, mth, mv, mw, dt)[:2]
                else:
                    out = ctrl.step(t, mx, my, mth, mv, mw, dt)
                    u_s, u_r = su.saturate(out.u_s, out.u_r)
                    ctrl.applied(u_s)
                    u_s, u_r = u_s.ravel().tolist(), u_r.ravel().tolist()
                if diverged:
                    us = [0.0] * n
                    ur = [0.0] * n
                else:
                    us, ur = u_s, u_r
                th_hat = ctrl.state.theta_hat.ravel().tolist()
            if record:
                for nm, arr in (('x', xs), ('y', ys), ('th', ths), ('v', vs), ('w', ws),
                                ('theta_hat', th_hat), ('u_s', us), ('u_r', ur)):
                    rec[nm].append(arr)
                for nm, val_k in (('phi', phi), ('V', val), ('D', dissipated),
                                  ('residual', residual), ('error', err_k),
                                  ('sigma', ctrl.state.sigma.item()),
                                  ('stopped', ctrl.state.stopped.item())):
                    rec[nm].append(val_k)
            if k == steps:
                break
            if not diverged:
                xs, ys, ths, vs, ws, zs = dyn.integrate_hold_rows(
                    (xs, ys, ths, vs, ws, zs), us, ur, dt, sub, mass, inertia, theta)
    series = {}
    if record:
        series = {nm: np.array(rec[nm], dtype=float)[:, None, :] for nm in _VEC_NAMES}
        series.update({nm: np.array(rec[nm], dtype=float)[:, None] for nm in _SCAL_NAMES})

    def one(q):
        return np.array([q], dtype=float)

    return {'series': series, 't_conv': one(t_conv), 'diverged': np.array([diverged]),
            't_div': one(t_div), 'phi': one(phi), 'V': one(val), 'error': one(error(xs, ys)),
            'v0': one(v0), 'dissipated': one(dissipated), 'residual': one(residual),
            'max_leak': one(max_leak), 'err_sum': one(err_sum), 'err_count': steps + 1 - k_mean}


def simulate(cfg: Config, scheme: str | None = None, uncertainty: float | None = None,
             seed: int | None = None, duration: float | None = None) -> SimResult:
    """One scenario (batch of one)."""
    u = cfg.values['uncertainty'] if uncertainty is None else uncertainty
    s = cfg.values['seed'] if seed is None else seed
    return simulate_batch(cfg, scheme, [u], [s], duration)
