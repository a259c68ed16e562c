"""THE closed loop, composed of blocks; it owns the true energy audit and the run summary.

    controller --(u_s, u_r)--> actuator --> plant (true parameters) --> sensor --> controller

Blocks, batched over a leading scenario axis B (robots N last), built once from the config:

* :class:`Plant`: the true fleet and the zero-order hold over ``substeps`` RK4 steps
  (:func:`~pbc_formation.core.dynamics.integrate_hold`: the C kernel or the numpy reference).
* :class:`Sensor`: the mocap. Gaussian pose noise from one generator per scenario
  (:class:`~pbc_formation.core.estimation.PoseNoise`); for one scenario (the simulator
  node, ``simulate``) also the radio link: ``jitter`` (frame k shows the plant at
  t_k - j_k, j_k uniform in [0, jitter), seeded, linear interpolation between the states
  at the frame boundaries, nominal stamp kept), ``drop_rate`` (seeded) and a latency of
  ``latency_frames`` (:meth:`Loop.run`: the controller steps on the frames delivered).
* :class:`TorqueActuator`: the drivers' wheel-torque saturation (``wheel_torque_limit``,
  ratio kept) and their brake (a wheel-speed loop to rest, ``brake_damping``); or
  :class:`~pbc_formation.core.velocity_base.VelocityActuator`: the driver's nominal
  integrator and the velocity base's wheel-speed loop.
* the controller (:mod:`~pbc_formation.core.controllers`) with the velocity estimator.

:class:`Loop` composes them. Per frame k: :meth:`Loop.measure` audits the true energy
(V with the true parameters, D from the plant's quadrature z, the residual), the metrics
(t_conv, divergence, the error window of ``mean_error_m``) and returns the measurement;
then the control step and the actuator's command, and :meth:`Loop.advance` (actuator and
plant hold, k -> k + 1). :meth:`Loop.run` is the headless loop of ``simulate``, ``sweep``
(batched) and the velocity chain; the simulator node steps the same loop frame by frame
(:class:`FrameLoop`, with the commands that came back over DDS), so the lock-step runs and
``simulate`` agree by construction. One scenario of a small fleet is audited on Python
floats (:meth:`Loop._audit_floats`, the same sums as :meth:`Loop._audit`, tested equal).
A scenario whose state turns non-finite is flagged ``diverged`` and frozen (the node
raises instead); the others go on.
"""

from __future__ import annotations

import collections
import math
import time
from dataclasses import dataclass, field

import numpy as np

from pbc_formation.core import drive
from pbc_formation.core import dynamics as dyn
from pbc_formation.core.arrays import sum_robots
from pbc_formation.core.controllers import make_controller
from pbc_formation.core.controllers.scalar import SCALAR_MAX_ROBOTS
from pbc_formation.core.energy import EnergyLedger, lyapunov
from pbc_formation.core.errors import ConfigError
from pbc_formation.core.estimation import PoseNoise, VelocityEstimator
from pbc_formation.core.formation import errors_and_potential_floats, laplacian_columns
from pbc_formation.core.velocity_base import (NominalIntegrator, VelocityActuator,
                                              base_from_config, limits_from_config)

__all__ = ['SimResult', 'Frame', 'Plant', 'Sensor', 'TorqueActuator', 'Loop', 'FrameLoop',
           'run_metrics', 'MEAN_ERROR_WINDOW', 'mean_error_start', 'mean_error_first',
           'frame_stamp_ns']

NS = 1_000_000_000
#: The thesis' metric for runs that do not converge (Sec. 5.2): the average Euclidean norm
#: of the formation error over the run's last part, the last 10 s (or the last quarter of a
#: shorter run).
MEAN_ERROR_WINDOW = 10.0


@dataclass
class SimResult:
    """Time series (first axis time, K samples at the control rate) and per-run summaries.

    ``t`` (K,) [s]; ``x, y, th, v, w, theta_hat, u_s, u_r`` (K, B, N) (velocity base: also
    ``v_cmd, w_cmd``); ``phi, V, D, residual, error, sigma, stopped`` (K, B); ``series`` is
    empty for ``record=False``. ``summaries``: one dict per scenario.
    """

    scheme: str
    t: np.ndarray
    series: dict
    summaries: list
    wall_s: float
    meta: dict = field(default_factory=dict)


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


def frame_stamp_ns(k: int, rate_hz: float) -> int:
    """Stamp of frame ``k`` on the sim clock: round(k / rate) in ns (drift-free)."""
    return int(round(k * NS / rate_hz))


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


def _opt(q):
    return None if not np.isfinite(q) else float(q)


class Plant:
    """The robots with the true parameters: state (B, 6, N) (rows of
    :mod:`~pbc_formation.core.dynamics`), held inputs (u_s, u_r) (B, N) over one period;
    ``wheel_friction`` b_w [N m s/rad] (0: none): viscous friction of every wheel inside
    the RK4 stages (:func:`~pbc_formation.core.dynamics.reduced_rhs`; the numpy reference
    then, the C kernel has none), its work on the s-dynamics ``work`` * dz per robot."""

    def __init__(self, fleet, state, period: float, substeps: int, wheel_friction=0.0):
        self.fleet = fleet
        self.state = state
        self.period = period
        self.substeps = substeps
        self.params = (fleet.mass, fleet.inertia, fleet.theta)
        self.friction = None
        self.kernel = dyn.PLANT_KERNEL
        if wheel_friction:
            b_w, r_w = float(wheel_friction), np.asarray(fleet.wheel_radius, float)
            self.friction = (b_w, r_w, np.asarray(fleet.half_track, float))
            self.work = 2.0 * b_w / (r_w * r_w)     # u_s,f v = -(2 b_w / r_w^2) v^2
            self.kernel = 'numpy'
        #: ``hold(state, u_s, u_r)``: ``state`` after one control period with (u_s, u_r) held
        self.hold = dyn.bind_hold(period, substeps, *self.params, self.friction)


class Sensor:
    """The mocap (module docstring). ``seeds``: one noise generator per scenario; jitter,
    drops and latency (the node's faults) are for one scenario (B = 1)."""

    def __init__(self, file_seed, seeds, n, position_std, yaw_std, period,
                 latency_frames=0, drop_rate=0.0, jitter=0.0):
        self.noise = PoseNoise(file_seed, seeds, n, position_std, yaw_std)
        self.period = period
        self.latency_frames = int(latency_frames)
        self.drop_rate = float(drop_rate)
        self.jitter = float(jitter)
        if not 0.0 <= self.jitter <= period * (1 + 1e-9):
            raise ConfigError('mocap.jitter', jitter,
                              f'a number in [0, {period:g}] [s] (at most one control period)')
        seed = int(seeds[0])
        self._drop_rng = np.random.default_rng([seed, 104729])
        self._jitter_rng = np.random.default_rng([seed, 15485863])
        self._queue = collections.deque()
        self.dropped = 0

    @property
    def delivers(self) -> bool:
        """True when frames go over the radio link (latency or drops): :meth:`deliver`."""
        return self.latency_frames > 0 or self.drop_rate > 0

    @property
    def noise_std(self) -> tuple:
        """(position [m], yaw [rad]) standard deviations of the pose noise."""
        return self.noise.position_std, self.noise.yaw_std

    def measure(self, state, prev):
        """(x, y, th) measured and the (jittered) state they are taken from."""
        if self.jitter > 0:     # the pose is j_k old: a = j_k / dt of the way back
            a = self._jitter_rng.uniform(0.0, self.jitter, state.shape[-1]) / self.period
            state = state - a * (state - prev)
        x, y, th = self.noise.apply(state[:, dyn.X], state[:, dyn.Y], state[:, dyn.TH])
        return x, y, th, state

    def deliver(self, item):
        """The item to publish now after drops and latency (None: nothing this frame)."""
        if self.drop_rate > 0 and self._drop_rng.random() < self.drop_rate:
            self.dropped += 1
            item = None
        if not self.latency_frames:
            return item
        self._queue.append(item)
        return self._queue.popleft() if len(self._queue) > self.latency_frames else None


class TorqueActuator:
    """Wheel-torque drivers: saturation at ``limit`` [N m] (ratio kept; None: none) and the
    brake (:func:`~pbc_formation.core.drive.brake_torques`, ``brake_damping``)."""

    extra = ()

    def __init__(self, fleet, b, period, limit=None, brake_damping=0.0):
        self.fleet = fleet
        self.period = period
        self.limit = limit
        self.brake_damping = float(brake_damping)
        self.peak_torque = np.zeros(b)   # largest |wheel torque| asked for (limit set)

    def command(self, ctrl, u_s, u_r, diverged):
        """The controller's output as the plant receives it: ((u_s, u_r) held, recorded)."""
        if self.limit is not None:
            fl = self.fleet
            tl, tr = drive.wheel_torques(u_s, u_r, fl.wheel_radius, fl.half_track)
            self.peak_torque = np.fmax(self.peak_torque,
                                       np.max(np.maximum(np.abs(tl), np.abs(tr)), axis=-1))
            tl, tr, _ = drive.saturate_pair(tl, tr, self.limit)
            u_s, u_r = drive.body_wrench(tl, tr, fl.wheel_radius, fl.half_track)
            ctrl.applied(u_s)
        if np.count_nonzero(diverged):
            u_s = np.where(diverged[:, None], 0.0, u_s)
            u_r = np.where(diverged[:, None], 0.0, u_r)
        return (u_s, u_r), (u_s, u_r)

    def wheels(self, state, tau_l, tau_r, brake=None):
        """The command of wheel torques (N,) [N m] as sent, ``brake`` (N,) bool: these
        robots' drivers brake instead, evaluated at the start of the period and held."""
        fl = self.fleet
        if brake is not None and np.any(brake):
            b_l, b_r = drive.brake_torques(state[dyn.V], state[dyn.W], fl.wheel_radius,
                                           fl.half_track, self.brake_damping, self.limit)
            tau_l = np.where(brake, b_l, tau_l)
            tau_r = np.where(brake, b_r, tau_r)
        u_s, u_r = drive.body_wrench(tau_l, tau_r, fl.wheel_radius, fl.half_track)
        return np.asarray(u_s)[None], np.asarray(u_r)[None]

    def hold(self, plant, state, cmd):
        """``state`` after one period with the command (u_s, u_r) held by the plant."""
        return plant.hold(state, *cmd)

    def observe(self, state):
        """Nothing to observe (the velocity base tracks its error here)."""

    def summary(self, i, steps, substeps) -> dict:
        """The torque asked for before the saturation (``wheel_torque_limit`` set)."""
        return {'peak_wheel_torque': None if self.limit is None
                else float(self.peak_torque[i])}


_VEC_NAMES = ('x', 'y', 'th', 'v', 'w', 'theta_hat', 'u_s', 'u_r')
_SCAL_NAMES = ('phi', 'V', 'D', 'residual', 'error', 'sigma', 'stopped')


class Loop:
    """The closed loop of one scheme over B = len(seeds) scenarios (module docstring).

    Built from a :class:`~pbc_formation.core.config.Config` (read once here):
    ``uncertainties`` (per scenario), ``seeds``, ``duration``, ``record`` (keep the time
    series), ``impl`` (:func:`~pbc_formation.core.controllers.make_controller`),
    ``actuator`` ('torque' or 'velocity'; default: the config's ``driver.output``), and the
    node's sensor faults and brake (``latency_frames``, ``drop_rate``, ``jitter`` [s],
    ``brake_damping`` [N m s/rad]). State: the plant state, frame index ``k``, the energy
    ledger, the metrics and the series.
    """

    def __init__(self, cfg, scheme=None, uncertainties=None, seeds=None, duration=None,
                 record=True, impl='auto', actuator=None, latency_frames=0, drop_rate=0.0,
                 jitter=0.0, brake_damping=0.0):
        v = cfg.values
        self.scheme = scheme = scheme or cfg.scheme
        self.seeds = seeds = [v['seed']] if seeds is None else [int(s) for s in seeds]
        self.b = b = len(seeds)
        if uncertainties is None:
            uncertainties = [v['uncertainty']] * b
        self.uncertainties = np.broadcast_to(np.asarray(uncertainties, float), (b,))
        self.duration = v['duration'] if duration is None else float(duration)
        self.rate = v['control_rate']
        self.fleet = fleet = cfg.fleet
        self.n = n = fleet.n
        self.form = cfg.formation
        self.gains = gains = cfg.gains(scheme)
        self.k_s, self.b_s = gains.k_s, gains.b_s
        self.gamma = gains.gamma if scheme == 'apbvc' else None
        est = [cfg.estimates(u) for u in self.uncertainties]
        self.theta_hat0 = np.stack([e.theta for e in est])
        self.mass_hat = np.stack([e.mass for e in est])
        self.inertia_hat = np.stack([e.inertia for e in est])
        self.impl = impl
        self.dt = dt = cfg.control_period
        self.steps = int(round(self.duration / dt))
        self.k_mean = mean_error_first(self.duration, dt)
        poses = [cfg.initial_poses(s) for s in seeds]
        state = dyn.make_state(*(np.stack([p[j] for p in poses]) for j in range(3)))
        self.plant = Plant(fleet, state, dt, cfg.substeps, v['wheel_friction'])
        if b != 1 and (latency_frames or drop_rate or jitter):
            raise ValueError('the radio link (latency_frames, drop_rate, jitter) is '
                             'modelled for one scenario (B = 1)')
        self.sensor = Sensor(v['seed'], seeds, n, v['mocap.position_noise'],
                             v['mocap.yaw_noise'], dt, latency_frames, drop_rate, jitter)
        self.differentiate = v['velocity.source'] == 'differentiate'
        self.filter = (v['velocity.filter_hz'], v['velocity.window'])
        limit = v.get('wheel_torque_limit')
        self.velocity_base = (actuator or v['driver.output']) == 'velocity'
        if self.velocity_base and self.plant.friction is not None:
            raise ConfigError('wheel_friction', v['wheel_friction'],
                              '0 with the velocity base (modelled for torque drivers)')
        if self.velocity_base:
            integ = NominalIntegrator(self.mass_hat, self.inertia_hat, self.theta_hat0.copy(),
                                      fleet.wheel_radius, fleet.half_track,
                                      limits_from_config(v))
            self.actuator = VelocityActuator(fleet, b, dt, integ, *base_from_config(v), limit)
            self.meta_extra = {'driver_output': 'velocity',
                               'base_bandwidth_hz': v['base.bandwidth']}
        else:
            self.actuator = TorqueActuator(fleet, b, dt, limit, brake_damping)
            self.meta_extra = {}
        self.record = record
        self.k = 0
        self.measured = 0
        self.prev_state = state.copy()
        self.z_prev = state[:, dyn.Z]
        # one scenario of a small fleet: the audit on Python floats (the scalar controllers' rule)
        self.floats = b == 1 and n <= SCALAR_MAX_ROBOTS and impl != 'vector' and \
            self.plant.friction is None     # the float audit has no friction term
        self._z_list = state[0, dyn.Z].tolist()
        self._lists = (np.broadcast_to(fleet.mass, (n,)).tolist(),
                       np.broadcast_to(fleet.theta, (n,)).tolist(), self.form.ox.tolist(),
                       self.form.oy.tolist(), laplacian_columns(self.form.lap)) \
            if self.floats else None
        self._audit_frame = self._audit_floats if self.floats else self._audit
        plant = self.plant
        self._hold = (lambda st, cmd: plant.hold(st, *cmd)) \
            if type(self.actuator).hold is TorqueActuator.hold \
            else (lambda st, cmd: self.actuator.hold(plant, st, cmd))
        # the torque drivers observe nothing (TorqueActuator.observe): no call per frame
        self._observe = None if type(self.actuator).observe is TorqueActuator.observe \
            else self.actuator.observe
        self.t_conv = np.full(b, np.nan)
        self.diverged = np.zeros(b, dtype=bool)
        self.t_div = np.full(b, np.nan)
        self.err_sum = np.zeros(b)
        self.err_count = 0
        self.phi = self.val = self.kappa = None
        self.ledger = EnergyLedger(self._energy(state, self.theta_hat0)[2])
        self.series = {}
        if record:
            k_rec = self.steps + 1
            self.series = {nm: np.full((k_rec, b, n), np.nan)
                           for nm in _VEC_NAMES + self.actuator.extra}
            self.series.update({nm: np.full((k_rec, b), np.nan) for nm in _SCAL_NAMES})
        self.wall0 = time.perf_counter()

    # -- the blocks' state -------------------------------------------------------------------
    @property
    def state(self) -> np.ndarray:
        """The plant state (B, 6, N)."""
        return self.plant.state

    @property
    def t(self) -> float:
        """Simulated time of the current frame [s]."""
        return self.k * self.dt

    def controller(self):
        """A controller of the scheme for these scenarios (their estimates)."""
        return make_controller(self.scheme, self.gains, self.form, self.theta_hat0, (self.b,),
                               mass_hat=self.mass_hat, impl=self.impl,
                               inertia_hat=self.inertia_hat)

    def estimator(self):
        """The velocity estimator of ``velocity.source: differentiate`` (else None)."""
        return VelocityEstimator(*self.filter) if self.differentiate else None

    def _energy(self, st, theta_hat):
        # kappa_s of dyn.kinetic_energy (the same operations), phi of the true positions
        v = st[:, dyn.V]
        kappa = 0.5 * sum_robots(self.fleet.mass * v * v)
        phi = self.form.potential(st[:, dyn.X], st[:, dyn.Y], self.k_s)
        return kappa, phi, lyapunov(kappa, phi, self.fleet.theta, theta_hat, self.gamma)

    # -- one frame ---------------------------------------------------------------------------
    def measure(self, theta_hat):
        """Audit frame k (true energy, metrics, series) and measure it: (x, y, th) measured
        and the state they come from (its v, w are the true twist), each (B, N)."""
        st = self.plant.state
        self._audit_frame(st, theta_hat)
        if self._observe is not None:
            self._observe(st)
        self.measured = self.k + 1
        return self.sensor.measure(st, self.prev_state)

    def _audit(self, st, theta_hat):
        k = self.k
        t = k * self.dt
        x, y = st[:, dyn.X], st[:, dyn.Y]
        self.kappa, self.phi, self.val = kappa, phi, val = self._energy(st, theta_hat)
        z = st[:, dyn.Z]
        dz = z - self.z_prev
        work = None if self.plant.friction is None else sum_robots(self.plant.work * dz)
        self.ledger.update(val, sum_robots(dz), self.b_s, work)
        self.z_prev = z
        hit = (phi <= self.gains.phi_stop) & np.isnan(self.t_conv)
        if np.count_nonzero(hit):
            self.t_conv[hit] = t
        bad = self._not_finite(st) | (np.abs(phi) > 1e12)
        newly = bad & ~self.diverged
        if np.count_nonzero(newly):
            self.t_div[newly] = t
            self.diverged |= newly
        error = None
        if k >= self.k_mean or self.record:
            error = self.form.error(x, y)
        if k >= self.k_mean:
            self.err_sum = self.err_sum + error
            self.err_count += 1
        if self.record:
            self._record_audit(k, st, error)

    def _audit_floats(self, st, theta_hat):
        """:meth:`_audit` of one scenario on Python floats: the same sums in the same order
        (equal to rounding, tested), a few times faster for a small fleet."""
        k = self.k
        t = k * self.dt
        rows = st[0].tolist()
        x, y, _, v, _, z = rows
        mass, theta, ox, oy, cols = self._lists
        kappa = 0.0
        for m, q in zip(mass, v):
            kappa += m * q * q
        kappa = 0.5 * kappa
        phi = errors_and_potential_floats(x, y, ox, oy, cols, self.k_s)[2]
        val = kappa + phi
        if self.gamma is not None:
            acc = 0.0
            for a, b in zip(theta, np.ravel(theta_hat).tolist()):
                acc += (a - b) * (a - b)
            val = val + acc / (2.0 * self.gamma)
        dz = 0.0
        for a, b in zip(z, self._z_list):
            dz += a - b
        self._z_list = z
        led = self.ledger
        dis = led.dissipated[0] + self.b_s * dz
        res = val - led.v0[0] + dis
        led.dissipated[0], led.residual[0] = dis, res
        if res > led.max_leak[0]:       # np.fmax: a NaN residual is ignored
            led.max_leak[0] = res
        self.kappa, self.phi, self.val = [kappa], [phi], [val]
        if phi <= self.gains.phi_stop and self.t_conv[0] != self.t_conv[0]:
            self.t_conv[0] = t
        if not self.diverged[0]:
            # a finite total means every entry is finite; else look at each one
            if not (math.isfinite(sum(map(sum, rows))) or
                    all(math.isfinite(q) for r in rows for q in r)) or abs(phi) > 1e12:
                self.diverged[0] = True
                self.t_div[0] = t
        error = None
        if k >= self.k_mean or self.record:
            n = self.n
            erx = [a - c for a, c in zip(x, ox)]
            ery = [a - c for a, c in zip(y, oy)]
            mx, my = sum(erx) / n, sum(ery) / n
            acc = 0.0
            for a, c in zip(erx, ery):
                acc += (a - mx) * (a - mx) + (c - my) * (c - my)
            error = math.sqrt(acc)
        if k >= self.k_mean:
            self.err_sum[0] += error
            self.err_count += 1
        if self.record:
            self._record_audit(k, st, error)

    def _record_audit(self, k, st, error):
        ser = self.series
        for nm, row in (('x', dyn.X), ('y', dyn.Y), ('th', dyn.TH), ('v', dyn.V),
                        ('w', dyn.W)):
            ser[nm][k] = st[:, row]
        for nm, val_k in (('phi', self.phi), ('V', self.val), ('D', self.ledger.dissipated),
                          ('residual', self.ledger.residual), ('error', error)):
            ser[nm][k] = val_k

    def _not_finite(self, st):
        # a finite sum means every entry is finite; only other rows are looked at entry by
        # entry (a sum can overflow), so this is ~isfinite(st).all(axis=(-2, -1))
        bad = ~np.isfinite(np.add.reduce(st.reshape(self.b, -1), axis=-1))
        if np.count_nonzero(bad):
            bad[bad] = ~np.isfinite(st[bad]).all(axis=(-2, -1))
        return bad

    def _record_control(self, ctrl, u_s, u_r):
        if not self.record:
            return
        ser, k, cs = self.series, self.k, ctrl.state
        ser['theta_hat'][k] = cs.theta_hat
        ser['u_s'][k] = u_s
        ser['u_r'][k] = u_r
        ser['sigma'][k] = cs.sigma
        ser['stopped'][k] = cs.stopped
        for nm, arr in zip(self.actuator.extra, getattr(self.actuator, 'cmd', ())):
            ser[nm][k] = arr

    def advance(self, cmd) -> None:
        """Hold the plant command over one control period (actuator, plant); k -> k + 1.
        Diverged scenarios stay frozen."""
        st = self.plant.state
        new = self._hold(st, cmd)
        if np.count_nonzero(self.diverged):
            new = np.where(self.diverged[:, None, None], st, new)
        self.prev_state = st
        self.plant.state = new
        self.k += 1

    # -- headless ----------------------------------------------------------------------------
    def run(self, ctrl=None):
        """The whole run with ``ctrl`` (default: :meth:`controller`); returns it.

        Frame k is audited and measured on time. Over the radio link (``latency_frames``,
        ``drop_rate``; one scenario) it is then delivered (:meth:`Sensor.deliver`: frame
        k - latency, or none), as the simulator node runs in lock-step with the controller
        node: the controller steps only on a delivered frame, at that frame's time (t from
        the first frame it received, as the node's stamps; the velocity estimate over the
        time between the frames it received), and the plant holds the last command while
        none arrives (zero before the first). Without the link every frame is delivered at
        once, so the same loop is the plain closed loop. The simulator's ``cmd_timeout``
        brake is not modelled: it needs 12 frames in a row without a command at 240 Hz
        (0.05 s)."""
        ctrl = ctrl or self.controller()
        estimator = self.estimator()
        dt, steps = self.dt, self.steps
        link = self.sensor.delivers
        u = cmd = (np.zeros((self.b, self.n)),) * 2
        first = last = None
        # the per-frame calls bound once (~200 us a frame at B = 1: every call counts)
        measure, step, advance = self.measure, ctrl.step, self.advance
        command, deliver = self.actuator.command, self.sensor.deliver
        record = self._record_control if self.record else None
        diverged = self.diverged
        with np.errstate(all='ignore'):
            for k in range(steps + 1):
                mx, my, mth, meas = measure(ctrl.state.theta_hat)
                if link:        # the frame waits in the link: its own copy of the velocities
                    got = deliver((k, mx, my, mth, meas[:, dyn.V].copy(),
                                   meas[:, dyn.W].copy()))
                    if got is None:
                        mx = None
                    else:
                        j, mx, my, mth, mv, mw = got
                else:
                    j, mv, mw = k, meas[:, dyn.V], meas[:, dyn.W]
                if mx is not None and k < steps:
                    first = j if first is None else first
                    if estimator is not None:
                        mv, mw = estimator.update(mx, my, mth,
                                                  0.0 if last is None else (j - last) * dt)
                    last = j
                    out = step((j - first) * dt, mx, my, mth, mv, mw, dt)
                    cmd, u = command(ctrl, out.u_s, out.u_r, diverged)
                if record is not None:
                    record(ctrl, *u)
                if k == steps:
                    break
                advance(cmd)
        return ctrl

    def summaries(self, facts, wall: float) -> list:
        """One summary dict per scenario; ``facts``: per scenario the controller's
        (switches, stopped, t_stop, theta_hat)."""
        gains, fleet = self.gains, self.fleet
        error = self.form.error(self.state[:, dyn.X], self.state[:, dyn.Y])
        led = self.ledger
        out = []
        for i, (switches, stopped, t_stop, theta_hat) in enumerate(facts):
            out.append({
                'scheme': self.scheme, 'uncertainty': float(self.uncertainties[i]),
                'seed': int(self.seeds[i]), 'duration': self.duration,
                **run_metrics(self.t_conv[i], self.diverged[i], stopped, self.err_sum[i],
                              self.err_count),
                't_conv': _opt(self.t_conv[i]),
                'phi_final': float(self.phi[i]) if self.phi is not None else math.nan,
                'phi_stop': gains.phi_stop, 'formation_error_m': float(error[i]),
                'switches': int(switches), 'stopped': bool(stopped), 't_stop': _opt(t_stop),
                'theta_hat_final': [float(q) for q in theta_hat],
                'theta_true': [float(q) for q in fleet.theta],
                'energy': {'V0': float(led.v0[i]),
                           'V_final': float(self.val[i]) if self.val is not None
                           else math.nan,
                           'dissipated': float(led.dissipated[i]),
                           'residual': float(led.residual[i]),
                           'max_leak': float(max(led.max_leak[i], 0.0)),
                           'friction': float(led.friction[i])},
                'diverged': bool(self.diverged[i]), 't_diverged': _opt(self.t_div[i]),
                **self.actuator.summary(i, self.steps, self.plant.substeps),
                'wall_s': wall / self.b,
            })
        return out

    def result(self, ctrl, wall: float) -> SimResult:
        """The :class:`SimResult` of a finished headless run with ``ctrl``."""
        cs = ctrl.state
        facts = zip(cs.switches, cs.stopped, cs.t_stop, cs.theta_hat)
        return SimResult(
            scheme=self.scheme, t=np.arange(self.steps + 1) * self.dt, series=self.series,
            summaries=self.summaries(facts, wall), wall_s=wall,
            meta={'robots': list(self.fleet.names), 'control_rate': self.rate,
                  'substeps': self.plant.substeps, 'k_s': self.k_s,
                  'phi_stop': self.gains.phi_stop, 'plant': self.plant.kernel,
                  **self.meta_extra})


class FrameLoop:
    """The :class:`Loop` of one scenario stepped frame by frame: the simulator node's plant.

    Built from a config plus the node's faults: ``latency_frames``, ``drop_rate``,
    ``jitter`` [s] (:class:`Sensor`) and ``brake_damping`` [N m s/rad]
    (:class:`TorqueActuator`). Per frame: :meth:`measure` (audit, then the :class:`Frame`
    to publish, or None), then :meth:`advance` with the wheel torques that came back (or
    :meth:`advance_velocity` with the twist, velocity base). ``state`` is the plant state
    (6, N) (a view: writable).
    """

    def __init__(self, cfg, latency_frames: int = 0, drop_rate: float = 0.0,
                 jitter: float = 0.0, brake_damping: float = 0.0, record: bool = False):
        # record: the Loop's series too (tests); the node keeps its own per-frame records
        # (below), and a frame costs ~16 us less without (its budget: one 240 Hz period)
        self.loop = lp = Loop(cfg, record=record, latency_frames=latency_frames,
                              drop_rate=drop_rate, jitter=jitter, brake_damping=brake_damping)
        self.scheme, self.fleet, self.gains, self.n = lp.scheme, lp.fleet, lp.gains, lp.n
        self.duration, self.steps, self.dt, self.rate = lp.duration, lp.steps, lp.dt, lp.rate
        self.sensor, self.actuator = lp.sensor, lp.actuator
        self.theta_hat0 = lp.theta_hat0[0].copy()
        self.latency_frames = lp.sensor.latency_frames
        self._no_brake = np.zeros(self.n, dtype=bool)
        self._no_brake.flags.writeable = False
        self.braked = self._no_brake   # robots braked in the last period
        #: (t, phi, V, D, residual) of every frame measured, lists of floats
        self.records = {name: [] for name in ('t', 'phi', 'V', 'D', 'residual')}
        self._appends = [rec.append for rec in self.records.values()]
        self.wall0 = time.perf_counter()

    @property
    def state(self) -> np.ndarray:
        """The plant state (6, N)."""
        return self.loop.plant.state[0]

    @property
    def k(self) -> int:
        """Index of the current frame."""
        return self.loop.k

    @property
    def t(self) -> float:
        """Simulated time of the current frame [s]."""
        return self.loop.k * self.dt

    @property
    def done(self) -> bool:
        """True once the frame at ``duration`` has been measured."""
        return self.loop.k >= self.steps and self.loop.measured > self.steps

    @property
    def dropped(self) -> int:
        """Frames dropped so far."""
        return self.sensor.dropped

    @property
    def energy(self) -> tuple:
        """The last audit (V, kappa_s, phi, dissipated, residual) [J]."""
        lp = self.loop
        if lp.phi is None:
            return (math.nan,) * 5
        return tuple(float(q[0]) for q in (lp.val, lp.kappa, lp.phi, lp.ledger.dissipated,
                                           lp.ledger.residual))

    def stamp_ns(self, k: int | None = None) -> int:
        """Stamp of frame ``k`` (default: the current one) [ns]."""
        return frame_stamp_ns(self.loop.k if k is None else k, self.rate)

    def set_noise(self, position_std: float, yaw_std: float) -> None:
        """Change the mocap noise (from the next frame on)."""
        self.sensor.noise.set_std(position_std, yaw_std)

    def set_brake(self, damping: float) -> None:
        """Change the drivers' brake damping [N m s/rad] (from the next period on)."""
        self.actuator.brake_damping = float(damping)

    def measure(self, theta_hat, stamp_ns: int | None = None) -> Frame | None:
        """Audit and measure frame k (``theta_hat`` enters V for APBVC only); the frame to
        publish now, stamped ``stamp_ns`` (default: sim time of frame k), or None."""
        lp = self.loop
        mx, my, mth, meas = lp.measure(np.asarray(theta_hat, float))
        led = lp.ledger
        k = lp.k
        for append, q in zip(self._appends, (k * self.dt, lp.phi[0], lp.val[0],
                                             led.dissipated[0], led.residual[0])):
            append(float(q))
        stamp = frame_stamp_ns(k, self.rate) if stamp_ns is None else int(stamp_ns)
        st = lp.plant.state[0].copy()       # one copy: the rows are views of it
        if meas is lp.plant.state:          # no jitter: v, w are the plant's
            v, w = st[dyn.V], st[dyn.W]
        else:
            v, w = meas[0, dyn.V].copy(), meas[0, dyn.W].copy()
        return self.sensor.deliver(Frame(k, stamp, mx[0].copy(), my[0].copy(), mth[0].copy(),
                                         st[dyn.X], st[dyn.Y], st[dyn.TH], v, w))

    def _advance(self, cmd) -> None:
        lp = self.loop
        lp.advance(cmd)
        if not math.isfinite(np.add.reduce(lp.plant.state, axis=None)) and \
                np.count_nonzero(lp._not_finite(lp.plant.state)):
            raise FloatingPointError(f'plant state not finite at t = {self.t:.4f} s')

    def advance(self, tau_l, tau_r, brake=None) -> None:
        """Hold wheel torques (N,) [N m] over one period; ``brake`` (N,) bool: these robots'
        drivers brake instead (:meth:`TorqueActuator.wheels`); k -> k + 1."""
        if brake is None:
            self.braked = self._no_brake
            self._advance(self.actuator.wheels(self.state, tau_l, tau_r))
        else:
            self.braked = np.asarray(brake, bool)
            self._advance(self.actuator.wheels(self.state, tau_l, tau_r, self.braked))

    def advance_velocity(self, v_cmd, w_cmd) -> None:
        """Velocity base: hold the twist (N,) [m/s], [rad/s] over one period; k -> k + 1."""
        self._advance(self.actuator.twist(v_cmd, w_cmd))

    def summary(self, controller: dict | None = None) -> dict:
        """The summary of :func:`~pbc_formation.core.scenario.simulate` (same keys);
        ``controller`` supplies what only the controller knows: switches, stopped, t_stop,
        theta_hat (absent: zeros / the initial estimates)."""
        c = controller or {}
        facts = [(c.get('switches', 0), c.get('stopped', False),
                  math.nan if c.get('t_stop') is None else c['t_stop'],
                  c.get('theta_hat', self.theta_hat0))]
        s = self.loop.summaries(facts, time.perf_counter() - self.wall0)[0]
        s['frames_dropped'] = self.sensor.dropped
        return s
