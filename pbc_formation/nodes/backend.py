"""The controller node's frame logic (no rclpy): control step per stamped frame, frame assembly.

The simulator node's plant is the core's closed loop stepped frame by frame
(:class:`pbc_formation.core.loop.FrameLoop`); the driver's motor model is
:class:`pbc_formation.core.drive.MotorModel`. What is left here is node-side:

* :class:`ControllerBackend` -- one control step per assembled frame: velocities (odometry or
  differentiation), ``Controller.step``, wheel torques, the controller's own energy estimate
  (with m_hat) and convergence bookkeeping.
* :class:`FrameAssembler` -- groups per-robot poses / twists into frames by time stamp.

Time stamps are integer nanoseconds; times in seconds are relative to the first frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pbc_formation.core.config import Config
from pbc_formation.core.controllers import make_controller
from pbc_formation.core.drive import (body_wrench, saturate_pair, wheel_torques,
                                      wheel_torques_floats)
from pbc_formation.core.estimation import VelocityEstimator

__all__ = ['ControllerBackend', 'StepResult', 'FrameAssembler', 'period_ns']

NS = 1_000_000_000


def period_ns(rate_hz: float) -> int:
    """Control period in integer nanoseconds."""
    return int(round(NS / rate_hz))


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
        self._limit = self.cfg.values.get('wheel_torque_limit')   # read once, not per step

    def _make_estimator(self):
        v = self.cfg.values
        self.differentiate = v['velocity.source'] == 'differentiate'
        self.estimator = None
        if self.differentiate:
            self.estimator = VelocityEstimator(v['velocity.filter_hz'], v['velocity.window'])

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
        limit = self._limit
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
            # np.sum's reduction without its Python wrapper (the same sums)
            kappa = float(0.5 * np.add.reduce(self.mass_hat * v * v, axis=None))
            vv = float(np.add.reduce(v * v, axis=None))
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
