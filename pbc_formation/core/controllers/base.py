"""Shared interface of the four passivity-based schemes (thesis Ch. 3-4).

A controller is a discrete-time system run at the control rate:

* state (:class:`ControllerState`, inspectable and copyable): ``theta_hat`` (..., N)
  estimated Theta = m d [kg m]; ``sigma`` (...) switching index; ``switches`` (...) count;
  ``stopped`` (...) practical-stop flag and ``t_stop`` [s]; ``ref_heading`` [rad] and
  ``ref_t0`` [s], the heading reference th_ref(t) = ref_heading + omega (t - ref_t0);
  ``t_last_switch`` [s].
* input: time ``t`` [s] and a measurement x, y [m], th [rad], v [m/s], w [rad/s], each
  (..., N); the control period ``dt`` [s].
* output (:class:`ControlOutput`): ``u_s`` [N], ``u_r`` [N m], each (..., N), plus the
  potential phi [J] and the heading reference used.
* parameters: :class:`Gains` and the nominal :class:`~pbc_formation.core.params.Estimates`.

External forces delta_s, delta_r are taken as zero (no known disturbance model).
"""

from __future__ import annotations

import abc
import copy
import dataclasses
from dataclasses import dataclass, field

import numpy as np

from pbc_formation.core.arrays import sum_robots
from pbc_formation.core.dynamics import cos_sin
from pbc_formation.core.formation import Formation, projected_gradient, wrap_angle

__all__ = ['Gains', 'ControllerState', 'ControlOutput', 'Controller']


@dataclass(frozen=True)
class Gains:
    """Gains of all schemes (each uses a subset), SI units.

    Common: ``k_s`` potential gain [N/m], ``b_s`` damping [N s/m], ``k_p`` [N m/rad] and
    ``k_d`` [N m s/rad] heading PD gains, ``phi_stop`` [J] stopping threshold,
    ``stop_speed`` [m/s] max ||v|| for the practical stop, ``final_heading`` [rad] r_d
    (NaN: hold the current common heading), ``restart_ratio``: resume when phi exceeds
    ``restart_ratio * phi_stop`` after a stop (0 disables).
    Time-varying (PBVC/APBVC): ``omega_o`` [rad/s], ``heading0`` th_o(0) [rad];
    ``gamma`` adaptation gain [kg m / (rad^2 m) ... i.e. 1/(kg s)] of (3.10).
    Switching (PBSC/RPBSC): ``headings`` [rad], ``delta_m`` [m] strip half-width,
    ``eps_v`` [m/s], ``heading_tol`` [rad], ``rate_tol`` [rad/s] (settled headings),
    ``min_dwell`` [s] between switches.
    Robust (RPBSC): ``eta`` [kg m/s] (4.5), ``rho`` [kg m] (4.10), ``eps_r`` (4.11),
    ``eps_s`` [m/s] sat boundary layer (4.13), ``leak_norm`` 'robot' (|w_i|) or
    'stacked' (||r'||).
    ``sliding``: realisation of RPBSC's signum at the control rate: 'equivalent',
    'implicit' or 'sgn' (see :meth:`RPBSC._sliding_s`).
    ``predict``: evaluate the position- and heading-dependent terms at the middle of the
    hold interval, s(t + dt/2) ~ s + D_s v dt/2, th + w dt/2 (ZOH compensation; the held
    output is then second-order accurate in dt). False evaluates them at the sample.
    ``pose_filter``, ``phi_bias`` [J]: the practical stop, the restart and the switching
    supervisor test the exponential average of the measured poses, p_f += pose_filter
    (p - p_f), and its phi less ``phi_bias``; the control law always uses the poses as
    measured (1 and 0: no average; set from the declared mocap noise by
    :func:`pbc_formation.core.noise.widen_for_noise`).
    ``pose_predict``: between two updates the average is first carried forward with the
    measured twist, p_f += h (v cos th_m, v sin th_m, w), th_m = th_f + h w / 2, h the time
    between the steps (a
    complementary filter: no lag behind the motion, the noise averaged as before). Only
    for velocities that do not come from the same poses (``velocity.source: plant``,
    ground truth or odometry); with differentiated poses the plain average is used.
    ``turn_time`` [s] (switching schemes; 0: a step, (4.1) as in the thesis): every change
    of the heading set-point (a switch, the stop's r_d, a restart, and the first set-point
    from each robot's own heading) is followed over ``turn_time`` as a minimum-jerk
    reference r_o(t) with its rate and acceleration, tracked as in (3.5):
    u_r = Q_rs,hat v + I_hat r_o'' - k_d (w - r_o') - k_p (th - r_o). The supervisor does
    not switch during such a transition.
    """

    k_s: float = 500.0
    b_s: float = 60.0
    k_p: float = 20.0
    k_d: float = 5.0
    phi_stop: float = 1e-5
    stop_speed: float = 0.01
    final_heading: float = float('nan')
    restart_ratio: float = 100.0
    omega_o: float = 1.0
    heading0: float = 0.0
    gamma: float = 50.0
    headings: tuple = (0.0, np.pi / 2)
    delta_m: float = 1e-4
    eps_v: float = 1e-3
    heading_tol: float = 1e-3
    rate_tol: float = 1e-2
    min_dwell: float = 0.5
    eta: float = 5.0
    rho: float = 1.0
    eps_r: float = 1e-3
    eps_s: float = 1e-3
    leak_norm: str = 'robot'
    predict: bool = True
    sliding: str = 'equivalent'
    pose_filter: float = 1.0
    phi_bias: float = 0.0
    pose_predict: bool = False
    turn_time: float = 0.0

    def replace(self, **changes) -> 'Gains':
        """A copy with ``changes`` applied."""
        return dataclasses.replace(self, **changes)


@dataclass
class ControllerState:
    """Explicit state of a controller (see module docstring)."""

    theta_hat: np.ndarray
    sigma: np.ndarray
    switches: np.ndarray
    stopped: np.ndarray
    t_stop: np.ndarray
    ref_heading: np.ndarray
    ref_t0: np.ndarray
    t_last_switch: np.ndarray
    pose_f: np.ndarray = None    # (3, ..., N) supervisor's average x, y, th (NaN: none yet)
    pose_f_t: np.ndarray = None  # (...) time of its last update [s]
    turn_from: np.ndarray = None  # (..., N) set-point transition: start heading [rad],
    turn_to: np.ndarray = None    # (...) its target [rad] (NaN: no set-point yet)
    turn_t0: np.ndarray = None    # (...) and its start time [s]
    extra: dict = field(default_factory=dict)

    def copy(self) -> 'ControllerState':
        """Deep copy."""
        return copy.deepcopy(self)


class ControlOutput:
    """One control step's output (arrays (..., N) unless noted): ``u_s``, ``u_r``, ``phi``
    (...), ``heading_ref`` (..., N), ``g`` (the projected gradient [N]). With ``shape``,
    ``heading_ref`` is broadcast to it when first read (the loops never read it, and a
    ``np.broadcast_to`` costs ~3 us a step)."""

    __slots__ = ('u_s', 'u_r', 'phi', 'g', '_ref', '_shape')

    def __init__(self, u_s, u_r, phi, heading_ref, g, shape=None):
        self.u_s, self.u_r, self.phi, self.g = u_s, u_r, phi, g
        self._ref, self._shape = heading_ref, shape

    @property
    def heading_ref(self) -> np.ndarray:
        """The heading reference [rad] (..., N)."""
        if self._shape is not None:
            self._ref, self._shape = np.broadcast_to(self._ref, self._shape), None
        return self._ref


class Controller(abc.ABC):
    """Base class: potential, projected gradient, practical stop and state handling."""

    scheme = ''
    switching = False
    impl = 'vector'     # 'scalar' for the fast path of controllers/scalar.py

    def __init__(self, gains: Gains, formation: Formation, theta_hat0, batch_shape=(),
                 mass_hat=None, inertia_hat=None):
        self.gains = gains
        self.mass_hat = None if mass_hat is None else np.asarray(mass_hat, dtype=float)
        self.inertia_hat = (None if inertia_hat is None
                            else np.asarray(inertia_hat, dtype=float))
        self.formation = formation
        self.batch_shape = tuple(batch_shape)
        self._theta_hat0 = np.broadcast_to(np.asarray(theta_hat0, dtype=float),
                                           self.batch_shape + (formation.n,)).copy()
        self.reset()

    # -- state -------------------------------------------------------------------------
    def reset(self, t0: float = 0.0) -> None:
        """Return to the initial state at time ``t0``."""
        b = self.batch_shape
        self.state = ControllerState(  # extra: per-scheme memory (RPBSC: last v, u_s)
            theta_hat=self._theta_hat0.copy(),
            sigma=np.zeros(b, dtype=int),
            switches=np.zeros(b, dtype=int),
            stopped=np.zeros(b, dtype=bool),
            t_stop=np.full(b, np.nan),
            ref_heading=np.full(b, float(self._initial_heading())),
            ref_t0=np.full(b, float(t0)),
            t_last_switch=np.full(b, float(t0)),
            pose_f=np.full((3,) + b + (self.formation.n,), np.nan),
            pose_f_t=np.full(b, np.nan),
            turn_from=np.full(b + (self.formation.n,), np.nan),
            turn_to=np.full(b, np.nan),
            turn_t0=np.full(b, np.nan),
        )

    def _initial_heading(self) -> float:
        return self.gains.heading0

    def set_gains(self, gains: Gains) -> None:
        """Replace the gains; takes effect at the next step. State is kept."""
        if self.switching and len(gains.headings) != len(self.gains.headings):
            self.state.sigma = np.minimum(self.state.sigma, len(gains.headings) - 1)
        self.gains = gains
        self._gains_changed()

    def _gains_changed(self) -> None:
        pass

    # -- helpers -----------------------------------------------------------------------
    def _predict(self, x, y, th, v, w, dt):
        if not self.gains.predict:
            return x, y, th
        h = 0.5 * dt
        thm = th + 0.5 * h * w
        hv = h * v
        c, s = cos_sin(thm)
        return x + hv * c, y + hv * s, th + h * w

    def _common(self, x, y, th):
        ex, ey, phi = self.formation.errors_and_potential(x, y, self.gains.k_s)
        g = projected_gradient(ex, ey, th, self.gains.k_s)
        return ex, ey, phi, g

    def _supervised(self, t, x, y, th, v, w, ex, ey, phi):
        """(ex, ey, phi, th) of the pose the stop and switching tests see: the measured
        one, or its average when ``Gains.pose_filter`` < 1 (phi then less ``phi_bias``),
        carried forward with the twist (v, w) between steps when ``Gains.pose_predict``."""
        gn = self.gains
        if gn.pose_filter >= 1.0:
            return ex, ey, phi, th
        a = gn.pose_filter
        st = self.state
        f = st.pose_f
        first = np.isnan(f[0])
        if gn.pose_predict:
            h = np.where(np.isnan(st.pose_f_t), 0.0, t - st.pose_f_t)[..., None]
            c, s = cos_sin(f[2] + 0.5 * h * w)      # midpoint: second order in h
            hv = h * v
            f[0] = f[0] + hv * c
            f[1] = f[1] + hv * s
            f[2] = f[2] + h * w
            st.pose_f_t = np.full(np.shape(st.pose_f_t), float(t))
        f[0] = np.where(first, x, f[0] + a * (x - f[0]))
        f[1] = np.where(first, y, f[1] + a * (y - f[1]))
        f[2] = np.where(first, th, f[2] + a * wrap_angle(th - f[2]))
        exf, eyf, phif = self.formation.errors_and_potential(f[0], f[1], gn.k_s)
        return exf, eyf, phif - gn.phi_bias, f[2]

    def _practical_stop(self, t, phi, v, hold_heading, speed=None):
        """Latch the practical stop (end of Sec. 3.2 / 4.2) and re-arm if phi grew back.

        ``speed``: ||v|| (...) when the caller has it already."""
        gn = self.gains
        st = self.state
        if speed is None:
            speed = np.sqrt(sum_robots(v * v))
        newly = (~st.stopped) & (phi <= gn.phi_stop) & (speed <= gn.stop_speed)
        if np.count_nonzero(newly):
            final = hold_heading if np.isnan(gn.final_heading) else np.full_like(
                hold_heading, gn.final_heading)
            st.ref_heading = np.where(newly, final, st.ref_heading)
            st.t_stop = np.where(newly, t, st.t_stop)
            st.stopped = st.stopped | newly
        if gn.restart_ratio > 0:
            resume = st.stopped & (phi > gn.restart_ratio * gn.phi_stop)
            if np.count_nonzero(resume):
                st.stopped = st.stopped & ~resume
                st.ref_t0 = np.where(resume, t, st.ref_t0)
                st.t_last_switch = np.where(resume, t, st.t_last_switch)
        return newly

    def applied(self, u_s) -> None:
        """The s-side force [N] (..., N) the plant received for the last step's output,
        after the driver's saturation (``wheel_torque_limit``); schemes that estimate from
        the applied force (RPBSC's equivalent control) use it. Others ignore it."""

    @abc.abstractmethod
    def step(self, t: float, x, y, th, v, w, dt: float) -> ControlOutput:
        """Compute (u_s, u_r) from the measurement at time ``t``; ``dt`` is the period."""

    @staticmethod
    def heading_error(th, ref):
        """th - ref wrapped to [-pi, pi) [rad]."""
        return wrap_angle(th - ref)
