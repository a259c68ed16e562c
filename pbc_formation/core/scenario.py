"""Headless closed loop: plant (true parameters) + controller (estimates), batched.

Per control period (``1 / control_rate``): measure the pose (optionally with mocap noise),
estimate velocities (ground truth or differentiated), run the controller, hold its output
(zero-order hold) over ``substeps`` RK4 steps of the plant, and audit the energy with the
true parameters. A leading batch axis B runs several scenarios (seeds, uncertainties) of one
scheme together; every scenario keeps its own supervisor, stop flag and energy ledger.
A scenario whose state turns non-finite is flagged ``diverged`` and frozen; the others go on.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from pbc_formation.core import drive
from pbc_formation.core import dynamics as dyn
from pbc_formation.core.config import Config
from pbc_formation.core.controllers import make_controller
from pbc_formation.core.energy import EnergyLedger, lyapunov
from pbc_formation.core.estimation import VelocityEstimator, add_pose_noise

__all__ = ['SimResult', 'simulate', 'simulate_batch', 'first_crossing']


@dataclass
class SimResult:
    """Time series (first axis time, K samples at the control rate) and per-run summaries.

    ``t`` (K,) [s]; ``x, y, th, v, w, theta_hat, u_s, u_r`` (K, B, N); ``phi, V, D,
    residual, error, sigma, stopped`` (K, B). ``summaries``: one dict per scenario.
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


def simulate_batch(cfg: Config, scheme: str | None = None, uncertainties=None, seeds=None,
                   duration: float | None = None, record: bool = True) -> SimResult:
    """Simulate B = len(seeds) scenarios of one scheme (uncertainty per scenario)."""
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
    ctrl = make_controller(scheme, gains, cfg.formation, theta_hat0, (b,),
                           mass_hat=np.stack([e.mass for e in est]))
    poses = [cfg.initial_poses(s) for s in seeds]
    state = dyn.make_state(np.stack([p[0] for p in poses]), np.stack([p[1] for p in poses]),
                           np.stack([p[2] for p in poses]))
    dt = cfg.control_period
    sub = cfg.substeps
    steps = int(round(duration / dt))
    mass, inertia, theta = fleet.mass, fleet.inertia, fleet.theta
    gamma = gains.gamma if scheme == 'apbvc' else None
    pos_std, yaw_std = v['mocap.position_noise'], v['mocap.yaw_noise']
    rng = np.random.default_rng([v['seed'], *seeds, 7919])
    differentiate = v['velocity.source'] == 'differentiate'
    estimator = VelocityEstimator(v['velocity.filter_hz'], v['velocity.window']) \
        if differentiate else None
    form = cfg.formation
    limit = v.get('wheel_torque_limit')

    def true_energy(st, theta_hat):
        kappa, _ = dyn.kinetic_energy(st, mass, inertia)
        phi = form.potential(st[:, dyn.X], st[:, dyn.Y], gains.k_s)
        return phi, lyapunov(kappa, phi, theta, theta_hat, gamma)

    phi0, v0 = true_energy(state, ctrl.state.theta_hat)
    ledger = EnergyLedger(v0)
    k_rec = steps + 1
    names = ('x', 'y', 'th', 'v', 'w', 'theta_hat', 'u_s', 'u_r')
    series = {nm: np.full((k_rec, b, n), np.nan) for nm in names} if record else {}
    scal = ('phi', 'V', 'D', 'residual', 'error', 'sigma', 'stopped')
    series.update({nm: np.full((k_rec, b), np.nan) for nm in scal})
    diverged = np.zeros(b, dtype=bool)
    t_div = np.full(b, np.nan)
    u_s = np.zeros((b, n))
    u_r = np.zeros((b, n))
    z_prev = state[:, dyn.Z].copy()
    wall0 = time.perf_counter()
    with np.errstate(all='ignore'):
        for k in range(k_rec):
            t = k * dt
            x, y, th = state[:, dyn.X], state[:, dyn.Y], state[:, dyn.TH]
            phi, val = true_energy(state, ctrl.state.theta_hat)
            res = ledger.update(val, np.sum(state[:, dyn.Z] - z_prev, axis=-1),
                                ctrl.gains.b_s)
            z_prev = state[:, dyn.Z].copy()
            bad = ~np.all(np.isfinite(state), axis=(-2, -1)) | (np.abs(phi) > 1e12)
            newly = bad & ~diverged
            if np.any(newly):
                t_div = np.where(newly, t, t_div)
                diverged |= newly
            # measurement and control for this instant
            mx, my, mth = add_pose_noise(rng, x, y, th, pos_std, yaw_std)
            if differentiate:
                mv, mw = estimator.update(mx, my, mth, dt if k > 0 else 0.0)
            else:
                mv, mw = state[:, dyn.V], state[:, dyn.W]
            if k < steps:
                out = ctrl.step(t, mx, my, mth, mv, mw, dt)
                u_s, u_r = out.u_s, out.u_r
                if limit is not None:   # the driver's saturation, ratio kept
                    tl, tr = drive.wheel_torques(u_s, u_r, fleet.wheel_radius, fleet.half_track)
                    tl, tr, _ = drive.saturate_pair(tl, tr, limit)
                    u_s, u_r = drive.body_wrench(tl, tr, fleet.wheel_radius, fleet.half_track)
                u_s = np.where(diverged[:, None], 0.0, u_s)
                u_r = np.where(diverged[:, None], 0.0, u_r)
            if record:
                for nm, arr in (('x', x), ('y', y), ('th', th), ('v', state[:, dyn.V]),
                                ('w', state[:, dyn.W]), ('theta_hat', ctrl.state.theta_hat),
                                ('u_s', u_s), ('u_r', u_r)):
                    series[nm][k] = arr
            series['phi'][k] = phi
            series['V'][k] = val
            series['D'][k] = ledger.dissipated
            series['residual'][k] = res
            series['error'][k] = form.error(x, y)
            series['sigma'][k] = ctrl.state.sigma
            series['stopped'][k] = ctrl.state.stopped
            if k == steps:
                break
            new = dyn.integrate_hold(state, u_s, u_r, dt, sub, mass, inertia, theta)
            state = np.where(diverged[:, None, None], state, new)
    wall = time.perf_counter() - wall0
    tgrid = np.arange(k_rec) * dt
    phi_stop = gains.phi_stop
    t_conv = first_crossing(tgrid, series['phi'], phi_stop)
    summaries = []
    for i in range(b):
        summaries.append({
            'scheme': scheme,
            'uncertainty': float(uncertainties[i]),
            'seed': int(seeds[i]),
            'duration': duration,
            'converged': bool(np.isfinite(t_conv[i])) and not diverged[i],
            't_conv': None if not np.isfinite(t_conv[i]) else float(t_conv[i]),
            'phi_final': float(series['phi'][-1, i]),
            'phi_stop': phi_stop,
            'formation_error_m': float(series['error'][-1, i]),
            'switches': int(ctrl.state.switches[i]),
            'stopped': bool(ctrl.state.stopped[i]),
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
        })
    return SimResult(scheme=scheme, t=tgrid, series=series, summaries=summaries, wall_s=wall,
                     meta={'robots': list(fleet.names), 'control_rate': v['control_rate'],
                           'substeps': sub, 'k_s': gains.k_s, 'phi_stop': phi_stop})


def simulate(cfg: Config, scheme: str | None = None, uncertainty: float | None = None,
             seed: int | None = None, duration: float | None = None) -> SimResult:
    """One scenario (batch of one)."""
    u = cfg.values['uncertainty'] if uncertainty is None else uncertainty
    s = cfg.values['seed'] if seed is None else seed
    return simulate_batch(cfg, scheme, [u], [s], duration)
