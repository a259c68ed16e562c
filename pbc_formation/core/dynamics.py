"""WMR plant: the full Lagrangian form (5.1) and the reduced dynamics (2.8)-(2.9).

State layout (explicit, batched): an array ``X`` of shape (..., 6, N) with rows
``x, y, th, v, w, z``: geometric centre [m], yaw [rad], forward speed [m/s], yaw rate
[rad/s] and the dissipation quadrature ``z`` with z' = v^2 [m^2/s] (used by the energy audit).
Inputs: ``u_s`` [N] and ``u_r`` [N m], shape (..., N), held constant over a step
(zero-order hold). Parameters: :class:`~pbc_formation.core.params.Fleet` (true values).

Reduced dynamics per robot (docs/theory.md)::

    x' = v cos th,  y' = v sin th,  th' = w
    m v' - m d w^2 = u_s          (H_s = m, Q_sr = -m d w)
    I w' + m d w v = u_r          (H_r = I, Q_rs = +m d w)

Plant kernel: :func:`integrate_hold` runs the C extension ``_plant`` (built by setup.py
when a C compiler is there) and falls back to the numpy form :func:`integrate_hold_numpy`
when the module is missing. :data:`PLANT_KERNEL` says which one, and the environment
variable ``PBC_FORMATION_PLANT`` chooses it at import:

* ``'c'`` (default when built): the RK4 operations of :func:`integrate_hold_numpy` in the
  same order, four robots at a time, with the kernel's own vectorised sin/cos (fdlibm
  polynomials, Cody-Waite reduction; within 1 ulp of libm for |th| <= 1e5, libm
  beyond). Equal to the numpy form to 1e-12 relative per hold period (tested);
  3-8x faster than the numpy form at B = 500, N = 4.
* ``'c-libm'``: the same kernel robot by robot with libm's cos/sin, bit for bit the numpy
  form wherever numpy's cos/sin are libm's (tested); about 3x faster than numpy.
* ``'numpy'``: :func:`integrate_hold_numpy`.

:func:`cos_sin` gives the vectorised controllers the same choice of cos/sin (one pass).
"""

from __future__ import annotations

import math
import os

import numpy as np

try:
    from pbc_formation.core import _plant
except ImportError:     # not built (no compiler): the numpy integrator
    _plant = None
PLANT_KERNELS = ('c', 'c-libm', 'numpy')
_wanted = os.environ.get('PBC_FORMATION_PLANT', 'c')
if _wanted not in PLANT_KERNELS:
    raise ValueError(f'PBC_FORMATION_PLANT: invalid value {_wanted!r}; '
                     f'allowed: {", ".join(PLANT_KERNELS)}')

__all__ = ['X', 'Y', 'TH', 'V', 'W', 'Z', 'NSTATE', 'PLANT_KERNEL', 'PLANT_KERNELS',
           'make_state', 'cos_sin', 'reduced_rhs', 'rk4_step', 'integrate_hold',
           'integrate_hold_numpy', 'integrate_hold_c', 'integrate_hold_scalar',
           'integrate_hold_floats', 'integrate_hold_rows', 'full_matrices', 'kinetic_energy']

X, Y, TH, V, W, Z = range(6)
NSTATE = 6
#: the plant kernel :func:`integrate_hold` uses: 'c', 'c-libm' (extension) or 'numpy'
PLANT_KERNEL = 'numpy' if _plant is None else _wanted


def cos_sin(a):
    """(cos a, sin a) for an array ``a`` [rad], in one pass with the plant kernel's trig:
    the kernel's 4-wide sin/cos for ``PLANT_KERNEL == 'c'`` (within 1 ulp of libm for
    |a| <= 1e5, see the module docstring), libm's for ``'c-libm'`` (numpy's bits where numpy
    uses libm), ``np.cos``, ``np.sin`` for ``'numpy'``.
    """
    a = np.asarray(a, dtype=float)
    if PLANT_KERNEL == 'numpy' or _plant is None:
        return np.cos(a), np.sin(a)
    a = np.ascontiguousarray(a)
    c = np.empty_like(a)
    s = np.empty_like(a)
    _plant.sincos(a, s, c, PLANT_KERNEL == 'c')
    return c, s


def make_state(x, y, th, v=None, w=None) -> np.ndarray:
    """Stack per-robot arrays (..., N) into a state of shape (..., 6, N)."""
    x = np.asarray(x, dtype=float)
    zeros = np.zeros_like(x)
    y = np.broadcast_to(np.asarray(y, dtype=float), x.shape)
    th = np.broadcast_to(np.asarray(th, dtype=float), x.shape)
    v = zeros if v is None else np.broadcast_to(np.asarray(v, dtype=float), x.shape)
    w = zeros if w is None else np.broadcast_to(np.asarray(w, dtype=float), x.shape)
    return np.stack([x, y, th, v, w, zeros], axis=-2)


def reduced_rhs(state: np.ndarray, u_s: np.ndarray, u_r: np.ndarray, mass: np.ndarray,
                inertia: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Time derivative of ``state`` (..., 6, N) under inputs ``u_s``, ``u_r`` (..., N).

    ``theta`` is the true Theta = m d [kg m]. Pure function.
    """
    th = state[..., TH, :]
    v = state[..., V, :]
    w = state[..., W, :]
    out = np.empty_like(state)
    out[..., X, :] = v * np.cos(th)
    out[..., Y, :] = v * np.sin(th)
    out[..., TH, :] = w
    out[..., V, :] = (u_s + theta * w * w) / mass
    out[..., W, :] = (u_r - theta * w * v) / inertia
    out[..., Z, :] = v * v
    return out


def rk4_step(state, u_s, u_r, dt, mass, inertia, theta):
    """One classical Runge-Kutta step of length ``dt`` [s] with inputs held."""
    k1 = reduced_rhs(state, u_s, u_r, mass, inertia, theta)
    k2 = reduced_rhs(state + 0.5 * dt * k1, u_s, u_r, mass, inertia, theta)
    k3 = reduced_rhs(state + 0.5 * dt * k2, u_s, u_r, mass, inertia, theta)
    k4 = reduced_rhs(state + dt * k3, u_s, u_r, mass, inertia, theta)
    return state + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def integrate_hold(state, u_s, u_r, period, substeps, mass, inertia, theta):
    """Advance ``state`` (..., 6, N) by one control ``period`` [s] in ``substeps`` RK4 steps
    with the inputs ``u_s``, ``u_r`` (..., N) held (ZOH); returns the new state.

    The C kernel (:func:`integrate_hold_c`) when it is built, else
    :func:`integrate_hold_numpy` (see :data:`PLANT_KERNEL`).
    """
    kernel = 'numpy' if _plant is None else PLANT_KERNEL
    if kernel == 'numpy':
        return integrate_hold_numpy(state, u_s, u_r, period, substeps, mass, inertia, theta)
    return integrate_hold_c(state, u_s, u_r, period, substeps, mass, inertia, theta,
                            trig='libm' if kernel == 'c-libm' else 'fast')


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


def integrate_hold_c(state, u_s, u_r, period, substeps, mass, inertia, theta, out=None,
                     trig='fast'):
    """:func:`integrate_hold_numpy` in the C extension: all sub-steps of the whole batch in
    one call, no fused multiply-add. ``trig``: ``'fast'`` (the kernel's 4-wide sin/cos) or
    ``'libm'`` (bit for bit the numpy form where numpy uses libm). ``out``: optional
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
    if trig not in ('fast', 'libm'):
        raise ValueError(f"trig: invalid value {trig!r}; allowed: 'fast', 'libm'")
    _plant.integrate_hold(state, out, u_s, u_r, mass, inertia, theta, shape[-1],
                          h, 0.5 * h, h / 6.0, int(substeps), trig == 'fast')
    return out


def integrate_hold_numpy(state, u_s, u_r, period, substeps, mass, inertia, theta):
    """:func:`integrate_hold` on numpy arrays (the reference and the fallback).

    The same classical RK4 as :func:`rk4_step`, operation for operation (results are bit
    for bit equal), written on the rows of the state: x, y and z do not feed back into the
    derivatives, so only (th, v, w) are staged, and no (6, N) temporaries are built. About
    3x faster than repeated :func:`rk4_step` calls.
    """
    h = period / substeps
    hh = 0.5 * h
    h6 = h / 6.0
    x, y, th, v, w, z = (np.ascontiguousarray(state[..., k, :]) for k in range(NSTATE))
    cos, sin = np.cos, np.sin
    for _ in range(substeps):
        a1 = v * cos(th)
        b1 = v * sin(th)
        d1 = (u_s + theta * w * w) / mass
        e1 = (u_r - theta * w * v) / inertia
        th2 = th + hh * w
        v2 = v + hh * d1
        w2 = w + hh * e1
        a2 = v2 * cos(th2)
        b2 = v2 * sin(th2)
        d2 = (u_s + theta * w2 * w2) / mass
        e2 = (u_r - theta * w2 * v2) / inertia
        th3 = th + hh * w2
        v3 = v + hh * d2
        w3 = w + hh * e2
        a3 = v3 * cos(th3)
        b3 = v3 * sin(th3)
        d3 = (u_s + theta * w3 * w3) / mass
        e3 = (u_r - theta * w3 * v3) / inertia
        th4 = th + h * w3
        v4 = v + h * d3
        w4 = w + h * e3
        a4 = v4 * cos(th4)
        b4 = v4 * sin(th4)
        d4 = (u_s + theta * w4 * w4) / mass
        e4 = (u_r - theta * w4 * v4) / inertia
        x = x + h6 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
        y = y + h6 * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
        z = z + h6 * (v * v + 2.0 * (v2 * v2) + 2.0 * (v3 * v3) + v4 * v4)
        th = th + h6 * (w + 2.0 * w2 + 2.0 * w3 + w4)
        v = v + h6 * (d1 + 2.0 * d2 + 2.0 * d3 + d4)
        w = w + h6 * (e1 + 2.0 * e2 + 2.0 * e3 + e4)
    return np.stack([x, y, th, v, w, z], axis=-2)


def integrate_hold_scalar(state, u_s, u_r, period, substeps, mass, inertia, theta):
    """:func:`integrate_hold` for one (6, N) state, robot by
    robot on Python floats.

    The same RK4 with the same operation order, so the result is bit for bit the core's
    wherever ``math.cos`` and ``numpy.cos`` agree (checked by the tests). For a handful of
    robots it is ~6x faster than the vectorised form, whose cost at N = 4 is numpy call
    overhead; the simulator node uses it for small fleets.
    """
    cols = integrate_hold_floats(state.T.tolist(), np.ravel(u_s).tolist(),
                                 np.ravel(u_r).tolist(), period, substeps,
                                 np.ravel(mass).tolist(), np.ravel(inertia).tolist(),
                                 np.ravel(theta).tolist())
    return np.array(cols, dtype=float).T.copy()


def integrate_hold_rows(rows, u_s, u_r, period, substeps, mass, inertia, theta) -> tuple:
    """:func:`integrate_hold_floats` on the six rows (x, y, th, v, w, z), each a list of N
    floats; returns the six new rows (lists)."""
    out = integrate_hold_floats(zip(*rows), u_s, u_r, period, substeps, mass, inertia, theta)
    return tuple(list(r) for r in zip(*out))


def integrate_hold_floats(cols, u_s, u_r, period, substeps, mass, inertia, theta) -> list:
    """:func:`integrate_hold` on lists: ``cols`` one (x, y, th, v, w, z) per robot, inputs
    and parameters lists of N floats; returns the new list of per-robot 6-tuples."""
    h = period / substeps
    hh = 0.5 * h
    h6 = h / 6.0
    cos, sin = math.cos, math.sin
    out = []
    for (x, y, th, v, w, z), us, ur, m, inr, tq in zip(cols, u_s, u_r, mass, inertia, theta):
        for _ in range(substeps):
            a1 = v * cos(th)
            b1 = v * sin(th)
            c1 = w
            tw = tq * w
            d1 = (us + tw * w) / m
            e1 = (ur - tw * v) / inr
            f1 = v * v
            th2 = th + hh * c1
            v2 = v + hh * d1
            w2 = w + hh * e1
            a2 = v2 * cos(th2)
            b2 = v2 * sin(th2)
            c2 = w2
            tw = tq * w2
            d2 = (us + tw * w2) / m
            e2 = (ur - tw * v2) / inr
            f2 = v2 * v2
            th3 = th + hh * c2
            v3 = v + hh * d2
            w3 = w + hh * e2
            a3 = v3 * cos(th3)
            b3 = v3 * sin(th3)
            c3 = w3
            tw = tq * w3
            d3 = (us + tw * w3) / m
            e3 = (ur - tw * v3) / inr
            f3 = v3 * v3
            th4 = th + h * c3
            v4 = v + h * d3
            w4 = w + h * e3
            a4 = v4 * cos(th4)
            b4 = v4 * sin(th4)
            c4 = w4
            tw = tq * w4
            d4 = (us + tw * w4) / m
            e4 = (ur - tw * v4) / inr
            f4 = v4 * v4
            x = x + h6 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
            y = y + h6 * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
            th = th + h6 * (c1 + 2.0 * c2 + 2.0 * c3 + c4)
            v = v + h6 * (d1 + 2.0 * d2 + 2.0 * d3 + d4)
            w = w + h6 * (e1 + 2.0 * e2 + 2.0 * e3 + e4)
            z = z + h6 * (f1 + 2.0 * f2 + 2.0 * f3 + f4)
        out.append((x, y, th, v, w, z))
    return out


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
