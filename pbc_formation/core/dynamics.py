"""WMR plant: the full Lagrangian form (5.1) and the reduced dynamics (2.8)-(2.9).

State layout (explicit, batched): an array ``X`` of shape (..., 6, N) with rows
``x, y, th, v, w, z``: geometric centre [m], yaw [rad], forward speed [m/s], yaw rate
[rad/s] and the dissipation quadrature ``z`` with z' = v^2 [m^2/s] (used by the energy audit).
Inputs: ``u_s`` [N] and ``u_r`` [N m], shape (..., N), held constant over a step
(zero-order hold). Parameters: :class:`~pbc_formation.core.params.Fleet` (true values).
Optional viscous wheel friction ``friction = (b_w, r_w, c)``: each wheel feels
tau_f = -b_w omega at its speed omega_{L,R} = (v -+ c w) / r_w, mapped to the body by the
actuator's wheel map (:func:`~pbc_formation.core.drive.body_wrench`) and added to the held
inputs at every RK4 stage (state dependent: the ODE, not a held torque); on the s-side it is
u_s,f = -(2 b_w / r_w^2) v, so its work is (2 b_w / r_w^2) z (the audit's friction term).
The C kernel has no friction: with friction :func:`integrate_hold` runs the reference.

Reduced dynamics per robot (docs/theory.md)::

    x' = v cos th,  y' = v sin th,  th' = w
    m v' - m d w^2 = u_s          (H_s = m, Q_sr = -m d w)
    I w' + m d w v = u_r          (H_r = I, Q_rs = +m d w)

Plant kernel: :func:`integrate_hold` runs the C extension ``_plant`` (built by setup.py
when a C compiler is there) and falls back to the numpy reference :func:`integrate_hold_numpy`
(repeated :func:`rk4_step`) when the module is missing or ``PBC_FORMATION_PLANT=numpy``.
:data:`PLANT_KERNEL` says which one. The C kernel does the RK4 operations of the reference
in the same order, four robots at a time, with its own vectorised sin/cos (fdlibm
polynomials, Cody-Waite reduction; within 1 ulp of libm for |th| <= 1e5, libm beyond): equal
to the reference to 1e-12 relative per hold period (tested), 3-8x faster at B = 500, N = 4.
:func:`cos_sin` gives the vectorised controllers the same cos/sin (one pass).
"""

from __future__ import annotations

import math
import os

import numpy as np

from pbc_formation.core import drive

try:
    from pbc_formation.core import _plant
except ImportError:     # not built (no compiler): the numpy integrator
    _plant = None
PLANT_KERNELS = ('c', 'numpy')
_wanted = os.environ.get('PBC_FORMATION_PLANT', 'c')
if _wanted not in PLANT_KERNELS:
    raise ValueError(f'PBC_FORMATION_PLANT: invalid value {_wanted!r}; '
                     f'allowed: {", ".join(PLANT_KERNELS)}')

__all__ = ['X', 'Y', 'TH', 'V', 'W', 'Z', 'NSTATE', 'PLANT_KERNEL', 'PLANT_KERNELS',
           'make_state', 'cos_sin', 'friction_wrench', 'reduced_rhs', 'rk4_step',
           'integrate_hold', 'integrate_hold_numpy', 'integrate_hold_c', 'bind_hold',
           'full_matrices', 'kinetic_energy', 'quaternion_yaw']

X, Y, TH, V, W, Z = range(6)
NSTATE = 6
#: the plant kernel :func:`integrate_hold` uses: 'c' (extension) or 'numpy'
PLANT_KERNEL = 'numpy' if _plant is None else _wanted


def quaternion_yaw(qx: float, qy: float, qz: float, qw: float) -> float:
    """The heading th [rad] in [-pi, pi] of an orientation quaternion (x, y, z, w): its yaw
    (ZYX convention, REP 103), for the measured and the recorded poses alike."""
    return math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


def cos_sin(a):
    """(cos a, sin a) for an array ``a`` [rad] with the plant kernel's trig: the C kernel's
    4-wide sin/cos (one pass), or ``np.cos``, ``np.sin`` for the numpy kernel."""
    a = np.asarray(a, dtype=float)
    if PLANT_KERNEL == 'numpy' or _plant is None:
        return np.cos(a), np.sin(a)
    a = np.ascontiguousarray(a)
    c = np.empty_like(a)
    s = np.empty_like(a)
    _plant.sincos(a, s, c)
    return c, s


def make_state(x, y, th, v=None, w=None) -> np.ndarray:
    """Stack per-robot arrays (..., N) into a state of shape (..., 6, N)."""
    x = np.asarray(x, dtype=float)
    zeros = np.zeros_like(x)
    rows = (np.broadcast_to(np.asarray(zeros if a is None else a, dtype=float), x.shape)
            for a in (y, th, v, w))
    return np.stack([x, *rows, zeros], axis=-2)


def friction_wrench(v, w, friction):
    """(u_s, u_r) of the viscous wheel friction ``friction = (b_w, r_w, c)`` at the body
    velocity (v, w): tau = -b_w omega per wheel through the wheel map (module docstring)."""
    b_w, radius, half_track = friction
    om_l, om_r = drive.wheel_speeds(v, w, radius, half_track)
    f_s, f_r = drive.body_wrench(om_l, om_r, radius, half_track)
    return -b_w * f_s, -b_w * f_r


def reduced_rhs(state: np.ndarray, u_s: np.ndarray, u_r: np.ndarray, mass: np.ndarray,
                inertia: np.ndarray, theta: np.ndarray, friction=None) -> np.ndarray:
    """Time derivative of ``state`` (..., 6, N) under inputs ``u_s``, ``u_r`` (..., N).

    ``theta`` is the true Theta = m d [kg m]; ``friction``: (b_w, r_w, c) of the viscous
    wheel friction (None: none). Pure function.
    """
    th = state[..., TH, :]
    v = state[..., V, :]
    w = state[..., W, :]
    if friction is not None:
        f_s, f_r = friction_wrench(v, w, friction)
        u_s, u_r = u_s + f_s, u_r + f_r
    out = np.empty_like(state)
    out[..., X, :] = v * np.cos(th)
    out[..., Y, :] = v * np.sin(th)
    out[..., TH, :] = w
    out[..., V, :] = (u_s + theta * w * w) / mass
    out[..., W, :] = (u_r - theta * w * v) / inertia
    out[..., Z, :] = v * v
    return out


def rk4_step(state, u_s, u_r, dt, mass, inertia, theta, friction=None):
    """One classical Runge-Kutta step of length ``dt`` [s] with inputs held."""
    k1 = reduced_rhs(state, u_s, u_r, mass, inertia, theta, friction)
    k2 = reduced_rhs(state + 0.5 * dt * k1, u_s, u_r, mass, inertia, theta, friction)
    k3 = reduced_rhs(state + 0.5 * dt * k2, u_s, u_r, mass, inertia, theta, friction)
    k4 = reduced_rhs(state + dt * k3, u_s, u_r, mass, inertia, theta, friction)
    return state + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def integrate_hold(state, u_s, u_r, period, substeps, mass, inertia, theta, friction=None):
    """Advance ``state`` (..., 6, N) by one control ``period`` [s] in ``substeps`` RK4 steps
    with the inputs ``u_s``, ``u_r`` (..., N) held (ZOH); returns the new state.

    The C kernel (:func:`integrate_hold_c`) when it is built, else
    :func:`integrate_hold_numpy` (see :data:`PLANT_KERNEL`); with wheel ``friction``
    (:func:`reduced_rhs`) always the numpy reference.
    """
    if friction is not None:
        return integrate_hold_numpy(state, u_s, u_r, period, substeps, mass, inertia, theta,
                                    friction)
    if PLANT_KERNEL == 'numpy' or _plant is None:
        return integrate_hold_numpy(state, u_s, u_r, period, substeps, mass, inertia, theta)
    return integrate_hold_c(state, u_s, u_r, period, substeps, mass, inertia, theta)


def bind_hold(period, substeps, mass, inertia, theta, friction=None):
    """:func:`integrate_hold` with the period, the sub-steps and the parameters bound once:
    ``hold(state, u_s, u_r)``, the same results. With the C kernel the parameters are made
    contiguous here and a call whose arrays the kernel takes as they are (C-contiguous
    float64, (u_s, u_r) of the state's (..., N)) goes to it straight (the plant's hot path,
    ~10 us a period less at B = 1); any other call takes :func:`integrate_hold_c`."""
    if friction is not None or PLANT_KERNEL == 'numpy' or _plant is None:
        def hold(state, u_s, u_r):
            return integrate_hold(state, u_s, u_r, period, substeps, mass, inertia, theta,
                                  friction)
        return hold
    params = [np.ascontiguousarray(a, dtype=float) for a in (mass, inertia, theta)]
    h = period / substeps
    consts = (h, 0.5 * h, h / 6.0, int(substeps))
    kernel = _plant.integrate_hold

    def hold(state, u_s, u_r):
        # the kernel checks the buffers (types, contiguity, sizes) and raises on any other
        if getattr(state, 'ndim', 0) >= 2 and state.shape[-2] == NSTATE:
            out = np.empty_like(state)
            try:
                kernel(state, out, u_s, u_r, *params, state.shape[-1], *consts)
                return out
            except (TypeError, ValueError, BufferError):
                pass
        return integrate_hold_c(state, u_s, u_r, period, substeps, mass, inertia, theta)
    return hold


def _as_robot_arrays(shape, arrays, shared=True):
    """Contiguous float64 copies (the arrays themselves when already so) broadcast to
    ``shape`` (..., N); with ``shared``, one of shape (N,) stays (N,) (the kernel shares it
    over the batch)."""
    n = shape[-1]
    out = []
    for a in arrays:
        a = np.asarray(a, dtype=float)
        if a.shape != shape and not (shared and a.shape == (n,)):
            a = np.broadcast_to(a, shape)
        out.append(np.ascontiguousarray(a))
    return out


def integrate_hold_c(state, u_s, u_r, period, substeps, mass, inertia, theta, out=None):
    """:func:`integrate_hold_numpy` in the C extension: all sub-steps of the whole batch in
    one call, no fused multiply-add, the kernel's 4-wide sin/cos. ``out``: optional
    contiguous float64 array of the state's shape to write to (may be ``state`` itself).

    Raises RuntimeError when the extension is not built.
    """
    if _plant is None:
        raise RuntimeError('the C plant kernel (pbc_formation.core._plant) is not built')
    state = np.ascontiguousarray(state, dtype=float)
    if state.ndim < 2 or state.shape[-2] != NSTATE:
        raise ValueError(f'state: shape (..., 6, N) expected, got {state.shape}')
    shape = state.shape[:-2] + state.shape[-1:]
    u_s, u_r = _as_robot_arrays(shape, (u_s, u_r), shared=False)
    mass, inertia, theta = _as_robot_arrays(shape, (mass, inertia, theta))
    if out is None:
        out = np.empty_like(state)
    h = period / substeps
    _plant.integrate_hold(state, out, u_s, u_r, mass, inertia, theta, shape[-1],
                          h, 0.5 * h, h / 6.0, int(substeps))
    return out


def integrate_hold_numpy(state, u_s, u_r, period, substeps, mass, inertia, theta,
                         friction=None):
    """:func:`integrate_hold` on numpy arrays: ``substeps`` :func:`rk4_step` calls (the
    reference the C kernel is tested against, and the fallback)."""
    h = period / substeps
    for _ in range(substeps):
        state = rk4_step(state, u_s, u_r, h, mass, inertia, theta, friction)
    return np.array(state, dtype=float)


def kinetic_energy(state, mass, inertia):
    """kappa_s = sum m v^2 / 2 and kappa_r = sum I w^2 / 2 [J], each shape (...)."""
    v = state[..., V, :]
    w = state[..., W, :]
    return 0.5 * np.sum(mass * v * v, axis=-1), 0.5 * np.sum(inertia * w * w, axis=-1)


def full_matrices(th: float, w: float, m: float, inertia: float, d: float):
    """Full Lagrangian matrices of one robot, thesis (5.1) with q = [x, y, th].

    Returns ``M`` (3x3), ``C`` (3x3, with w = th'), ``A`` (1x3, no side slip),
    ``D`` (3x2, unconstrained distribution [[cos, 0], [sin, 0], [0, 1]]) and ``dM``, the
    time derivative of M along th' = w. Used by the tests that check the reduced form.
    """
    s, c = np.sin(th), np.cos(th)
    mass_matrix = np.array([[m, 0.0, -m * d * s], [0.0, m, m * d * c],
                            [-m * d * s, m * d * c, inertia]])
    coriolis = np.array([[0.0, 0.0, -m * d * w * c], [0.0, 0.0, -m * d * w * s],
                         [0.0, 0.0, 0.0]])
    constraint = np.array([[s, -c, 0.0]])
    dist = np.array([[c, 0.0], [s, 0.0], [0.0, 1.0]])
    dmass = np.array([[0.0, 0.0, -m * d * c * w], [0.0, 0.0, -m * d * s * w],
                      [-m * d * c * w, -m * d * s * w, 0.0]])
    return mass_matrix, coriolis, constraint, dist, dmass
