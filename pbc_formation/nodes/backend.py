"""Pure numpy backends of the nodes (no rclpy): plant, controller, motor model, frame assembly.

The ROS nodes in this package only convert messages (:mod:`pbc_formation.nodes.msgs`) and
call these blocks, so each block is deterministic given its state and tested without ROS.

* :class:`PlantBackend` -- the simulator's physics and true energy audit. State: plant state
  (6, N), frame index ``k``, energy ledger, mocap noise/drop generators, a latency queue.
  Per frame it reproduces the loop of :func:`pbc_formation.core.scenario.simulate` exactly:
  audit energy -> measure (noise) -> [controller] -> zero-order hold over ``substeps`` RK4
  steps.
* :class:`ControllerBackend` -- one control step per assembled frame: velocities (odometry or
  differentiation), ``Controller.step``, wheel torques, the controller's own energy estimate
  (with m_hat) and convergence bookkeeping.
* :class:`MotorModel` -- the driver's map from requested wheel torques to commanded wheel
  torques through the gearbox and the motor limits.
* :class:`FrameAssembler` -- groups per-robot poses / twists into frames by time stamp.

Time stamps are integer nanoseconds; times in seconds are relative to the first frame.
"""

from __future__ import annotations

import collections
import math
import time
from dataclasses import dataclass

import numpy as np

from pbc_formation.core import dynamics as dyn
from pbc_formation.core.config import Config
from pbc_formation.core.controllers import make_controller
from pbc_formation.core.drive import (body_wrench, brake_torques, saturate_pair,
                                      wheel_torques, wheel_torques_floats)
from pbc_formation.core.errors import ConfigError
from pbc_formation.core.energy import EnergyLedger, lyapunov
from pbc_formation.core.estimation import VelocityEstimator, add_pose_noise, noise_rng
from pbc_formation.core.formation import laplacian_columns, potential_floats
from pbc_formation.core.scenario import mean_error_first, run_metrics

__all__ = ['Frame', 'PlantBackend', 'ControllerBackend', 'StepResult', 'MotorModel',
           'FrameAssembler', 'period_ns', 'SCALAR_MAX_ROBOTS']

NS = 1_000_000_000
SCALAR_MAX_ROBOTS = 24


def period_ns(rate_hz: float) -> int:
    """Control period in integer nanoseconds."""
    return int(round(NS / rate_hz))


def frame_stamp_ns(k: int, rate_hz: float) -> int:
    """Stamp of frame ``k`` on the sim clock: round(k / rate) in ns (drift-free)."""
    return int(round(k * NS / rate_hz))


@dataclass
class Frame:
    """One mocap frame as published: stamp [ns], measured pose (N,) and true state (N,)."""

    k: int
    stamp_ns: int
    x: np.ndarray
    y: np.ndarray
    th: np.ndarray
    true_x: np.ndarray
    true_y: np.ndarray
    true_th: np.ndarray
    v: np.ndarray
    w: np.ndarray


class PlantBackend:
    """The plant with the true parameters and the true energy audit (docs/theory.md).

    Parameters: a :class:`Config` (fleet, formation, scheme's ``k_s`` and ``gamma``, seed,
    initial poses, mocap noise) plus ``latency_frames`` (delay of published measurements, in
    frames), ``drop_rate`` (probability of a dropped frame, seeded), ``jitter`` [s] (the
    measurement of frame k is the plant at t_k - j_k, j_k uniform in [0, jitter), seeded,
    linear interpolation between the states at the frame boundaries; at most one control
    period; the frame keeps its nominal stamp, so the controller does not know the age)
    and ``brake_damping`` [N m s/rad] (the motor drivers' brake, see :meth:`advance`).
    Inputs: wheel torques (tau_L, tau_R) (N,) [N m] held over one control period, and a
    brake mask (N,). Outputs: :class:`Frame` (or None when the frame is dropped / still in
    the latency queue) and the energy tuple (V, kappa_s, phi, dissipated, residual) [J].
    """

    def __init__(self, cfg: Config, latency_frames: int = 0, drop_rate: float = 0.0,
                 jitter: float = 0.0, brake_damping: float = 0.0):
        v = cfg.values
        self.cfg = cfg
        self.scheme = cfg.scheme
        self.fleet = cfg.fleet
        self.formation = cfg.formation
        self.gains = cfg.gains()
        self.seed = int(v['seed'])
        self.uncertainty = float(v['uncertainty'])
        self.duration = float(v['duration'])
        self.rate = float(v['control_rate'])
        self.dt = cfg.control_period
        self.substeps = cfg.substeps
        self.steps = int(round(self.duration / self.dt))
        # the formation error summed over the window of mean_error_m (as simulate does)
        self.k_mean = mean_error_first(self.duration, self.dt)
        self._err_sum = 0.0
        self._err_count = 0
        self.gamma = self.gains.gamma if self.scheme == 'apbvc' else None
        self.theta_hat0 = cfg.estimates().theta.copy()
        x, y, th = cfg.initial_poses(self.seed)
        self.state = dyn.make_state(x, y, th)
        self.k = 0
        self._noise = (float(v['mocap.position_noise']), float(v['mocap.yaw_noise']))
        # the same generator (and draw order) as simulate(), so noisy runs agree too
        self._rng = noise_rng(self.seed, self.seed)     # as simulate() with this seed
        self._drop_rng = np.random.default_rng([self.seed, 104729])
        self.latency_frames = int(latency_frames)
        self.drop_rate = float(drop_rate)
        self.jitter = float(jitter)
        if not 0.0 <= self.jitter <= self.dt * (1 + 1e-9):
            raise ConfigError('mocap.jitter', jitter,
                              f'a number in [0, {self.dt:g}] [s] (at most one control period)')
        self._jitter_rng = np.random.default_rng([self.seed, 15485863])
        self._prev_state = self.state.copy()
        self.brake_damping = float(brake_damping)
        self.brake_limit = v.get('wheel_torque_limit')
        self.braked = np.zeros(self.n, dtype=bool)   # robots braked in the last period
        self._queue = collections.deque()
        self._z_prev = None
        self._audit_data = None
        self.ledger = None
        self.records = {name: [] for name in ('t', 'phi', 'V', 'D', 'residual')}
        self.dropped = 0
        self.energy = (math.nan,) * 5
        self.wall0 = time.perf_counter()

    @property
    def n(self) -> int:
        """Number of robots."""
        return self.fleet.n

    @property
    def t(self) -> float:
        """Simulated time of the current frame [s]."""
        return self.k * self.dt

    @property
    def done(self) -> bool:
        """True once the frame at ``duration`` has been measured."""
        return self.k >= self.steps and len(self.records['t']) > self.steps

    def stamp_ns(self, k: int | None = None) -> int:
        """Stamp of frame ``k`` (default: the current one) [ns]."""
        return frame_stamp_ns(self.k if k is None else k, self.rate)

    def set_noise(self, position_std: float, yaw_std: float) -> None:
        """Change the mocap noise (takes effect on the next frame)."""
        self._noise = (float(position_std), float(yaw_std))

    def audit(self, theta_hat) -> tuple:
        """True energy of the current state; ``theta_hat`` enters V for APBVC only."""
        st = self.state
        if self.n <= SCALAR_MAX_ROBOTS:
            kappa, phi, val, dz = self._audit_floats(theta_hat)
        else:
            kappa, _ = dyn.kinetic_energy(st, self.fleet.mass, self.fleet.inertia)
            kappa = float(kappa)
            phi = float(self.formation.potential(st[dyn.X], st[dyn.Y], self.gains.k_s))
            val = float(lyapunov(kappa, phi, self.fleet.theta, theta_hat, self.gamma))
            dz = None if self._z_prev is None else float(np.sum(st[dyn.Z] - self._z_prev))
            self._z_prev = st[dyn.Z].copy()
        if self.ledger is None:
            self.ledger = EnergyLedger(val)
            res = 0.0
        else:
            res = float(self.ledger.update(val, dz, self.gains.b_s))
        self.energy = (val, kappa, phi, float(self.ledger.dissipated), res)
        return self.energy

    def _audit_floats(self, theta_hat) -> tuple:
        """(kappa_s, phi, V, sum dz) on Python floats: the same sums as the array audit
        (kinetic_energy, potential, lyapunov) for a small fleet, a few times faster."""
        if self._audit_data is None:
            fl, form = self.fleet, self.formation
            n = self.n
            self._audit_data = (np.broadcast_to(fl.mass, (n,)).tolist(),
                                laplacian_columns(form.lap),
                                form.ox.tolist(), form.oy.tolist(),
                                np.broadcast_to(fl.theta, (n,)).tolist())
        mass, cols, ox, oy, theta = self._audit_data
        x, y, _, v, _, z = self.state.tolist()
        kappa = 0.0
        for m, q in zip(mass, v):
            kappa += m * q * q
        kappa *= 0.5
        phi = potential_floats(x, y, ox, oy, cols, self.gains.k_s)
        val = kappa + phi
        if self.gamma is not None:
            est = 0.0
            for a, b in zip(theta, np.asarray(theta_hat, float).ravel().tolist()):
                est += (a - b) * (a - b)
            val += est / (2.0 * self.gamma)
        zp = self._z_prev
        dz = None
        if zp is not None:
            dz = 0.0
            for a, b in zip(z, zp):
                dz += a - b
        self._z_prev = z
        return kappa, phi, val, dz

    def measure(self, theta_hat, stamp_ns: int | None = None) -> Frame | None:
        """Audit and measure frame ``k``; returns the frame to publish now (or None).

        ``stamp_ns`` (default: sim time of frame k) is the stamp the frame carries.
        """
        val, _, phi, dis, res = self.audit(theta_hat)
        st = self.state
        x, y, th = st[dyn.X], st[dyn.Y], st[dyn.TH]
        rec = self.records
        rec['t'].append(self.t)
        rec['phi'].append(phi)
        rec['V'].append(val)
        rec['D'].append(dis)
        rec['residual'].append(res)
        if self.k >= self.k_mean and self.k <= self.steps:
            self._err_sum += float(self.formation.error(x, y))
            self._err_count += 1
        meas = st
        if self.jitter > 0:
            # the pose is j_k old: a = j_k / dt of the way back to the previous frame's state
            a = self._jitter_rng.uniform(0.0, self.jitter, self.n) / self.dt
            meas = st - a * (st - self._prev_state)
        mx, my, mth = add_pose_noise(self._rng, meas[dyn.X], meas[dyn.Y], meas[dyn.TH],
                                     *self._noise)
        stamp = self.stamp_ns() if stamp_ns is None else int(stamp_ns)
        frame = Frame(self.k, stamp, np.array(mx, float), np.array(my, float),
                      np.array(mth, float), x.copy(), y.copy(), th.copy(),
                      meas[dyn.V].copy(), meas[dyn.W].copy())
        if self.drop_rate > 0 and self._drop_rng.random() < self.drop_rate:
            self.dropped += 1
            frame = None
        self._queue.append(frame)
        if len(self._queue) > self.latency_frames:
            return self._queue.popleft()
        return None

    def advance(self, tau_l, tau_r, brake=None) -> None:
        """Hold wheel torques (N,) [N m] over one control period; k -> k + 1.

        ``brake`` (N,) bool: these robots' motor drivers brake instead (stop command or
        command timeout): the wheel-speed loop of
        :func:`pbc_formation.core.drive.brake_torques` with ``brake_damping`` and the
        scenario's ``wheel_torque_limit``, evaluated at the start of the period and held
        (zero torque, i.e. coasting, when ``brake_damping`` is 0).
        """
        fl = self.fleet
        self.braked = np.zeros(self.n, bool) if brake is None else np.asarray(brake, bool)
        if self.braked.any():
            st = self.state
            b_l, b_r = brake_torques(st[dyn.V], st[dyn.W], fl.wheel_radius, fl.half_track,
                                     self.brake_damping, self.brake_limit)
            tau_l = np.where(self.braked, b_l, tau_l)
            tau_r = np.where(self.braked, b_r, tau_r)
        self._prev_state = self.state
        u_s, u_r = body_wrench(tau_l, tau_r, fl.wheel_radius, fl.half_track)
        # the C kernel when built (9 us at N = 4), else floats for a small fleet (65 us)
        integrate = dyn.integrate_hold_scalar if self.n <= SCALAR_MAX_ROBOTS and \
            dyn.PLANT_KERNEL == 'numpy' else dyn.integrate_hold
        self.state = integrate(self.state, u_s, u_r, self.dt, self.substeps, fl.mass,
                               fl.inertia, fl.theta)
        if not np.all(np.isfinite(self.state)):
            raise FloatingPointError(f'plant state not finite at t = {self.t:.4f} s')
        self.k += 1

    def advance_velocity(self, v_cmd, w_cmd) -> None:
        """Velocity-controlled base (issue 7): hold the twist (v_cmd [m/s], w_cmd [rad/s])
        (N,) over one control period, tracked by the base's wheel-speed loop
        (:func:`pbc_formation.core.velocity_base.base_hold`, ``base.*``); k -> k + 1."""
        from pbc_formation.core.velocity_base import base_from_config, base_hold
        fl = self.fleet
        omega_b, limit = base_from_config(self.cfg.values)
        self.state, sat = base_hold(self.state, np.asarray(v_cmd, float),
                                    np.asarray(w_cmd, float), self.dt, self.substeps,
                                    fl.mass, fl.inertia, fl.theta, fl.wheel_radius,
                                    fl.half_track, omega_b, limit)
        self.base_saturated = getattr(self, 'base_saturated', 0) + int(np.sum(sat))
        if not np.all(np.isfinite(self.state)):
            raise FloatingPointError(f'plant state not finite at t = {self.t:.4f} s')
        self.k += 1

    def summary(self, controller: dict | None = None) -> dict:
        """The summary dict of :func:`~pbc_formation.core.scenario.simulate` (same keys).

        ``controller`` supplies what only the controller knows: switches, stopped, t_stop,
        theta_hat_final (absent: zeros / the initial estimates).
        """
        c = controller or {}
        rec = self.records
        phi = np.asarray(rec['phi'])
        hit = np.nonzero(phi <= self.gains.phi_stop)[0]
        t_conv = float(rec['t'][hit[0]]) if hit.size else None
        led = self.ledger
        return {
            'scheme': self.scheme,
            'uncertainty': self.uncertainty,
            'seed': self.seed,
            'duration': self.duration,
            **run_metrics(math.nan if t_conv is None else t_conv, False,
                          c.get('stopped', False), self._err_sum, self._err_count),
            't_conv': t_conv,
            'phi_final': float(phi[-1]) if phi.size else math.nan,
            'phi_stop': self.gains.phi_stop,
            'formation_error_m': float(self.formation.error(self.state[dyn.X],
                                                            self.state[dyn.Y])),
            'switches': int(c.get('switches', 0)),
            'stopped': bool(c.get('stopped', False)),
            't_stop': c.get('t_stop'),
            'theta_hat_final': [float(q) for q in c.get('theta_hat', self.theta_hat0)],
            'theta_true': [float(q) for q in self.fleet.theta],
            'energy': {'V0': float(led.v0) if led else math.nan,
                       'V_final': float(rec['V'][-1]) if rec['V'] else math.nan,
                       'dissipated': float(led.dissipated) if led else math.nan,
                       'residual': float(led.residual) if led else math.nan,
                       'max_leak': float(max(led.max_leak, 0.0)) if led else math.nan},
            'diverged': False,
            't_diverged': None,
            'wall_s': time.perf_counter() - self.wall0,
            'frames_dropped': self.dropped,
        }


@dataclass
class StepResult:
    """Output of one control step: wheel torques (N,) [N m] and the published estimates."""

    stamp_ns: int
    t: float
    tau_l: np.ndarray
    tau_r: np.ndarray
    u_s: np.ndarray
    u_r: np.ndarray
    phi: float
    kappa_s: float
    V: float
    dissipated: float
    theta_hat: np.ndarray


class ControllerBackend:
    """The configured scheme behind frames of measurements.

    State: the core controller (its :class:`ControllerState`), the velocity estimator, the
    first frame stamp ``t0_ns`` (controller time t = stamp - t0), the previous stamp, the
    estimated dissipation and ``t_conv``. Input per frame: stamp [ns], pose (N,), and, for
    ``velocity.source = plant``, (v, w) (N,). Output: :class:`StepResult`.
    Parameters: :class:`Config` (gains of the scheme, nominal estimates, wheel geometry).
    """

    def __init__(self, cfg: Config):
        self.cfg = cfg
        est = cfg.estimates()
        self.mass_hat = est.mass
        self.ctrl = make_controller(cfg.scheme, cfg.gains(), cfg.formation, est.theta,
                                    mass_hat=est.mass, inertia_hat=est.inertia)
        self._float_setup()
        self._make_estimator()
        self.t0_ns = None
        self.last_ns = None
        self.t = 0.0
        self.dissipated = 0.0
        self.t_conv = None
        self.steps = 0
        self.last = None
        self._pending = None

    def _float_setup(self):
        """Use the controller's float step (and float wheel map and energy) when it has one."""
        n = self.cfg.fleet.n
        self._floats = hasattr(self.ctrl, 'step_floats')
        fl = self.cfg.fleet
        self._radius = np.broadcast_to(np.asarray(fl.wheel_radius, float), (n,)).tolist()
        self._half_track = np.broadcast_to(np.asarray(fl.half_track, float), (n,)).tolist()
        self._mass_hat = np.broadcast_to(np.asarray(self.mass_hat, float), (n,)).tolist()

    def _make_estimator(self):
        v = self.cfg.values
        self.differentiate = v['velocity.source'] == 'differentiate'
        self.estimator = None
        if self.differentiate:
            # velocity.window exists from the core's least-squares estimator on
            extra = (v['velocity.window'],) if 'velocity.window' in v else ()
            self.estimator = VelocityEstimator(v['velocity.filter_hz'], *extra)

    @property
    def scheme(self) -> str:
        """Scheme currently running."""
        return self.ctrl.scheme

    def reconfigure(self, cfg: Config) -> None:
        """Apply a new validated config from the next step on (gains, scheme, velocity)."""
        old = self.cfg
        self.cfg = cfg
        if cfg.scheme != self.ctrl.scheme:
            st = self.ctrl.state
            est = cfg.estimates()
            self.ctrl = make_controller(cfg.scheme, cfg.gains(), cfg.formation,
                                        st.theta_hat.copy(), mass_hat=est.mass,
                                        inertia_hat=est.inertia)
            self.ctrl.reset(self.t)
        else:
            self.ctrl.set_gains(cfg.gains())
        self._float_setup()
        ov, nv = old.values, cfg.values
        keys = ('velocity.source', 'velocity.filter_hz', 'velocity.window')
        if any(ov.get(k) != nv.get(k) for k in keys):
            self._make_estimator()

    def step(self, stamp_ns: int, x, y, th, v=None, w=None) -> StepResult:
        """One control step for the frame stamped ``stamp_ns``."""
        cfg = self.cfg
        dt = cfg.control_period
        if self.t0_ns is None:
            self.t0_ns = stamp_ns
        t = (stamp_ns - self.t0_ns) * 1e-9
        if self.differentiate:
            dt_meas = 0.0 if self.last_ns is None else (stamp_ns - self.last_ns) * 1e-9
            v, w = self.estimator.update(x, y, th, dt_meas)
        elif v is None or w is None:
            raise ValueError('velocity.source is plant but the frame has no twist')
        fl = cfg.fleet
        if self._floats:
            # small fleet, scalar controller: the step on Python floats (same bits as the
            # array step, see core.controllers.scalar), arrays built once for the result
            v = np.asarray(v, float).tolist()
            w = np.asarray(w, float).tolist()
            u_s, u_r, phi, _, _ = self.ctrl.step_floats(
                t, np.asarray(x, float).tolist(), np.asarray(y, float).tolist(),
                np.asarray(th, float).tolist(), v, w, dt)
            tau_l, tau_r = wheel_torques_floats(u_s, u_r, self._radius, self._half_track)
            tau_l, tau_r, u_s, u_r = (np.array(q, float) for q in (tau_l, tau_r, u_s, u_r))
        else:
            v = np.asarray(v, float)
            w = np.asarray(w, float)
            out = self.ctrl.step(t, x, y, th, v, w, dt)
            u_s, u_r, phi = out.u_s, out.u_r, out.phi
            tau_l, tau_r = wheel_torques(u_s, u_r, fl.wheel_radius, fl.half_track)
        limit = cfg.values.get('wheel_torque_limit')
        if limit is not None:
            # the drivers saturate (ratio kept): RPBSC's leak estimate uses the force the
            # plant receives, as the headless loop does (core.controllers.Controller.applied)
            sat_l, sat_r, _ = saturate_pair(tau_l, tau_r, limit)
            self.ctrl.applied(body_wrench(sat_l, sat_r, fl.wheel_radius, fl.half_track)[0])
        first = self.last_ns is None
        self.last_ns = stamp_ns
        self.t = t
        self.steps += 1
        self._pending = (v, first)
        self.last = StepResult(stamp_ns, t, tau_l, tau_r, u_s, u_r, float(phi),
                               math.nan, math.nan, self.dissipated,
                               self.ctrl.state.theta_hat.copy())
        return self.last

    def account(self) -> StepResult:
        """Energy estimate and convergence of the last step (after its torques went out):
        kappa_s = sum m_hat v^2 / 2, V = kappa_s + phi, D += b_s sum v^2 dt."""
        res = self.last
        if self._pending is None:
            return res
        v, first = self._pending
        self._pending = None
        gains = self.ctrl.gains
        if self._floats:
            kappa = 0.0
            vv = 0.0
            for m, q in zip(self._mass_hat, v):
                kappa += m * q * q
                vv += q * q
            kappa *= 0.5
        else:
            kappa = float(0.5 * np.sum(self.mass_hat * v * v))
            vv = float(np.sum(v * v))
        if not first:
            self.dissipated += gains.b_s * vv * self.cfg.control_period
        if self.t_conv is None and res.phi <= gains.phi_stop:
            self.t_conv = res.t
        res.kappa_s, res.V, res.dissipated = kappa, kappa + res.phi, self.dissipated
        return res

    def status(self) -> dict:
        """Controller facts for summaries and diagnostics."""
        self.account()
        st = self.ctrl.state
        t_stop = float(st.t_stop) if np.isfinite(st.t_stop) else None
        return {'scheme': self.scheme, 'sigma': int(st.sigma), 'switches': int(st.switches),
                'stopped': bool(st.stopped), 't_stop': t_stop,
                'converged': self.t_conv is not None, 't_conv': self.t_conv,
                'theta_hat': [float(q) for q in st.theta_hat],
                'phi': None if self.last is None else self.last.phi}


class MotorModel:
    """Wheel torque request -> commanded wheel torque through gearbox and limits.

    Parameters: gear ratio ``G`` (motor turns per wheel turn), torque constant ``k_t``
    [N m/A], ``current_limit`` [A], motor ``torque_limit`` [N m] and ``wheel_limit``
    [N m] at the wheel shaft (the scenario's ``wheel_torque_limit``); 0 or None: no limit.
    Map: tau_motor = tau_wheel / G, i = tau_motor / k_t. When a limit is exceeded both
    wheels are scaled by the same factor (the smallest over the limits), so their ratio is
    kept (as :func:`pbc_formation.core.drive.saturate_pair`); otherwise the request passes
    unchanged, bit for bit. Stateless.
    """

    def __init__(self, gear_ratio: float, torque_constant: float, current_limit: float = 0.0,
                 torque_limit: float = 0.0, wheel_limit: float | None = None):
        if not gear_ratio > 0 or not torque_constant > 0:
            raise ValueError('gear_ratio and torque_constant must be > 0')
        self.gear_ratio = float(gear_ratio)
        self.torque_constant = float(torque_constant)
        self.current_limit = float(current_limit)
        self.torque_limit = float(torque_limit)
        self.wheel_limit = float(wheel_limit or 0.0)

    def __call__(self, tau_l: float, tau_r: float):
        """(tau_L, tau_R) wheel torques [N m], (i_L, i_R) motor currents [A], saturated."""
        g, kt = self.gear_ratio, self.torque_constant
        peak = max(abs(tau_l), abs(tau_r))           # at the wheel [N m]
        limits = []
        if self.current_limit > 0:
            limits.append(self.current_limit * kt * g)   # current limit seen at the wheel
        if self.torque_limit > 0:
            limits.append(self.torque_limit * g)
        if self.wheel_limit > 0:
            limits.append(self.wheel_limit)
        binding = min(limits) if limits else math.inf
        sat = peak > binding
        if sat:
            scale = binding / peak
            tau_l, tau_r = tau_l * scale, tau_r * scale
        return (float(tau_l), float(tau_r)), (tau_l / g / kt, tau_r / g / kt), sat


class FrameAssembler:
    """Group per-robot inputs into frames by time stamp.

    A frame is complete when every robot has a pose (and a twist, if ``need_twist``) whose
    stamps lie within ``tolerance_ns`` of the frame's first stamp. A complete frame is
    emitted at once; pending frames older than it are discarded and counted as ``stale``,
    and so are inputs older than the last emitted frame. At most ``max_pending`` frames wait.

    Pending frames hold plain Python lists and counters (one input is a few list stores, not
    numpy calls: the controller adds N + 1 inputs per frame with odometry); the emitted frame
    is fresh arrays (N,).
    """

    def __init__(self, n: int, need_twist: bool, tolerance_ns: int = 0, max_pending: int = 16):
        self.n = n
        self.need_twist = need_twist
        self.tolerance_ns = int(tolerance_ns)
        self.max_pending = int(max_pending)
        self.pending = []   # list of _Pending, oldest first
        self.last_ns = None
        self.stale = 0

    def _slot(self, stamp_ns):
        if self.last_ns is not None and stamp_ns <= self.last_ns + self.tolerance_ns:
            self.stale += 1
            return None
        for fr in self.pending:
            if abs(stamp_ns - fr.stamp) <= self.tolerance_ns:
                return fr
        fr = _Pending(stamp_ns, self.n)
        self.pending.append(fr)
        self.pending.sort(key=lambda f: f.stamp)
        while len(self.pending) > self.max_pending:
            self.pending.pop(0)
            self.stale += 1
        return fr

    def _complete(self, fr):
        if fr.n_pose < self.n or (self.need_twist and fr.n_twist < self.n):
            return None
        older = [f for f in self.pending if f.stamp < fr.stamp]
        self.stale += len(older)
        self.pending = [f for f in self.pending if f.stamp > fr.stamp]
        self.last_ns = fr.stamp
        return (fr.stamp, np.array(fr.x, float), np.array(fr.y, float), np.array(fr.th, float),
                np.array(fr.v, float) if self.need_twist else None,
                np.array(fr.w, float) if self.need_twist else None)

    def add_poses(self, stamp_ns, x, y, th):
        """A whole frame of poses (N,); returns a complete frame tuple or None."""
        if not self.need_twist and not self.pending:
            # the common case (mocap/poses, differentiated velocities): complete at once
            if self.last_ns is not None and stamp_ns <= self.last_ns + self.tolerance_ns:
                self.stale += 1
                return None
            self.last_ns = stamp_ns
            return (stamp_ns, np.array(x, float), np.array(y, float), np.array(th, float),
                    None, None)
        fr = self._slot(stamp_ns)
        if fr is None:
            return None
        fr.x = np.asarray(x, float).tolist()
        fr.y = np.asarray(y, float).tolist()
        fr.th = np.asarray(th, float).tolist()
        fr.have_pose = [True] * self.n
        fr.n_pose = self.n
        return self._complete(fr)

    def add_pose(self, i: int, stamp_ns, x, y, th):
        """Robot ``i``'s pose; returns a complete frame tuple or None."""
        fr = self._slot(stamp_ns)
        if fr is None:
            return None
        fr.x[i], fr.y[i], fr.th[i] = x, y, th
        if not fr.have_pose[i]:
            fr.have_pose[i] = True
            fr.n_pose += 1
        return self._complete(fr)

    def add_twists(self, stamp_ns, v, w):
        """Every robot's (v, w) (N,) at once (the fleet wheel-state message); returns a
        complete frame tuple or None."""
        if not self.need_twist:
            return None
        fr = self._slot(stamp_ns)
        if fr is None:
            return None
        fr.v = [float(a) for a in v]
        fr.w = [float(b) for b in w]
        fr.have_twist = [True] * self.n
        fr.n_twist = self.n
        return self._complete(fr)

    def add_twist(self, i: int, stamp_ns, v, w):
        """Robot ``i``'s (v, w); returns a complete frame tuple or None."""
        if not self.need_twist:
            return None
        fr = self._slot(stamp_ns)
        if fr is None:
            return None
        fr.v[i], fr.w[i] = v, w
        if not fr.have_twist[i]:
            fr.have_twist[i] = True
            fr.n_twist += 1
        return self._complete(fr)


class _Pending:
    """One frame being assembled: stamp [ns], per-robot values (NaN until set), flags."""

    __slots__ = ('stamp', 'x', 'y', 'th', 'v', 'w', 'have_pose', 'have_twist', 'n_pose',
                 'n_twist')

    def __init__(self, stamp: int, n: int):
        nan = math.nan
        self.stamp = stamp
        self.x, self.y, self.th = [nan] * n, [nan] * n, [nan] * n
        self.v, self.w = [nan] * n, [nan] * n
        self.have_pose, self.have_twist = [False] * n, [False] * n
        self.n_pose = self.n_twist = 0
