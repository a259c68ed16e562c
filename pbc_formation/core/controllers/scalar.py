"""Scalar fast path of the four schemes for one scenario of a small fleet.

For a single scenario (batch shape () or (1,)) of a few robots, the vectorised control step
costs numpy call overhead on N-element arrays (about 0.18 ms at N = 4), not arithmetic. The
classes here are the schemes of :mod:`~pbc_formation.core.controllers.time_varying` and
:mod:`~pbc_formation.core.controllers.switching` with ``step`` rewritten robot by robot on
Python floats: the same equations in the same operation order, the same supervisor, practical
stop, restart and RPBSC sliding realisations, the same :class:`ControllerState` (read at the
start of each step and written back, so it can be inspected, copied or set between steps) and
the same :class:`ControlOutput` shapes. Results equal the vector step's to rounding (sums may
be taken in another order; ``math.cos`` may differ from ``numpy.cos`` in the last bit): the
tests compare both over random states and gains and over whole runs (t_conv identical).

:func:`~pbc_formation.core.controllers.make_controller` picks these for batch shapes () and
(1,) with at most :data:`SCALAR_MAX_ROBOTS` (24) robots (``impl='auto'``); ``impl='vector'`` or
``'scalar'`` forces a choice.
"""

from __future__ import annotations

import math

import numpy as np

from pbc_formation.core.controllers.base import ControlOutput
from pbc_formation.core.controllers.switching import PBSC, RPBSC
from pbc_formation.core.controllers.time_varying import APBVC, PBVC
from pbc_formation.core.formation import errors_and_potential_floats, laplacian_columns

__all__ = ['SCALAR_MAX_ROBOTS', 'ScalarPBVC', 'ScalarAPBVC', 'ScalarPBSC', 'ScalarRPBSC',
           'SCALAR_SCHEMES']

#: Largest fleet for which ``impl='auto'`` takes the scalar step. Measured (loaded 2-core
#: machine): scalar / vector step 80 / 224 us (APBVC) and 107 / 598 us (RPBSC) at N = 4,
#: 167 / 309 and 329 / 618 us at N = 24, break-even near N = 32 (RPBSC) and 50 (APBVC).
SCALAR_MAX_ROBOTS = 24

_PI = math.pi
_TWO_PI = 2.0 * math.pi


def _flat(a, n):
    """A length-n list of floats from an array-like of n (or 1) values."""
    if type(a) is list and len(a) == n:
        return a
    out = (a if isinstance(a, np.ndarray) else np.asarray(a, dtype=float)).ravel().tolist()
    return out if len(out) == n else np.broadcast_to(np.asarray(out, dtype=float), (n,)).tolist()


def _item(a):
    return a.item() if isinstance(a, np.ndarray) else a


def _wrap(a):
    return (a + _PI) % _TWO_PI - _PI


def _clip(x, lo, hi):
    # np.clip = minimum(maximum(x, lo), hi), NaN propagating
    if x < lo:
        x = lo
    if x > hi:
        return hi
    return x


def _norm(seq):
    # np.sqrt(np.sum(a * a, axis=-1)): the squares added left to right
    ss = 0.0
    for a in seq:
        ss += a * a
    return math.sqrt(ss)


def _max_abs(seq):
    # np.max(np.abs(.)): NaN wins
    m = 0.0
    for a in seq:
        a = abs(a)
        if a > m or a != a:
            m = a
    return m


def _sign(x):
    if x > 0.0:
        return 1.0
    if x < 0.0:
        return -1.0
    return x * 0.0 if x == x else x     # +-0 keeps its sign, NaN stays NaN


class _ScalarMixin:
    """Shared scalar helpers; the mixin goes before the scheme class in the MRO."""

    impl = 'scalar'

    def reset(self, t0: float = 0.0) -> None:
        super().reset(t0)
        form = self.formation
        self._n = n = form.n
        self._lap_cols = laplacian_columns(form.lap)
        self._ox = form.ox.tolist()
        self._oy = form.oy.tolist()
        self._bshape = self.batch_shape
        self._nshape = self.batch_shape + (n,)
        self._mass_list = None if self.mass_hat is None else _flat(self.mass_hat, n)
        self._inertia_list = None if self.inertia_hat is None else _flat(self.inertia_hat, n)

    def _out_array(self, vals):
        return np.array(vals, dtype=float).reshape(self._nshape)

    def _set_scalar(self, name, value, dtype=float):
        setattr(self.state, name, np.full(self._bshape, value, dtype=dtype))

    def _inputs(self, x, y, th, v, w, dt):
        n = self._n
        x, y, th, v, w = (_flat(a, n) for a in (x, y, th, v, w))
        if self.gains.predict:      # as Controller._predict
            h = 0.5 * dt
            hh = 0.5 * h
            xp, yp, tp = [], [], []
            cos, sin = math.cos, math.sin
            for xi, yi, ti, vi, wi in zip(x, y, th, v, w):
                thm = ti + hh * wi
                hv = h * vi
                xp.append(xi + hv * cos(thm))
                yp.append(yi + hv * sin(thm))
                tp.append(ti + h * wi)
            x, y, th = xp, yp, tp
        return x, y, th, v, w

    def _common_scalar(self, x, y, th):
        """Laplacian errors, phi and the projected gradient (as Controller._common)."""
        k_s = self.gains.k_s
        ex, ey, phi = errors_and_potential_floats(x, y, self._ox, self._oy, self._lap_cols, k_s)
        cos, sin = math.cos, math.sin
        g = [k_s * (cos(t) * a + sin(t) * b) for t, a, b in zip(th, ex, ey)]
        return ex, ey, phi, g

    def _supervised_scalar(self, t, x, y, th, v, w, ex, ey, phi):
        """As Controller._supervised, on lists of floats."""
        gn = self.gains
        if gn.pose_filter >= 1.0:
            return ex, ey, phi, th
        a = gn.pose_filter
        st = self.state
        f = st.pose_f.reshape(3, self._n)
        if f[0, 0] != f[0, 0]:
            fx, fy, ft = list(x), list(y), list(th)
        else:
            fx, fy, ft = f.tolist()
            if gn.pose_predict:
                t0 = _item(st.pose_f_t)
                h = 0.0 if t0 != t0 else t - t0
                cos, sin = math.cos, math.sin
                hh = 0.5 * h
                fm = [q + hh * wi for q, wi in zip(ft, w)]
                fx = [p + h * vi * cos(q) for p, vi, q in zip(fx, v, fm)]
                fy = [p + h * vi * sin(q) for p, vi, q in zip(fy, v, fm)]
                ft = [p + h * wi for p, wi in zip(ft, w)]
            fx = [p + a * (q - p) for p, q in zip(fx, x)]
            fy = [p + a * (q - p) for p, q in zip(fy, y)]
            ft = [p + a * _wrap(q - p) for p, q in zip(ft, th)]
        st.pose_f = np.array((fx, fy, ft), dtype=float).reshape((3,) + self._nshape)
        if gn.pose_predict:
            self._set_scalar('pose_f_t', t)
        exf, eyf, phif = errors_and_potential_floats(fx, fy, self._ox, self._oy, self._lap_cols,
                                                     gn.k_s)
        return exf, eyf, phif - gn.phi_bias, ft

    def _stop_scalar(self, t, phi, v, hold, stopped):
        """Practical stop and restart (as Controller._practical_stop); returns stopped."""
        gn = self.gains
        if not stopped and phi <= gn.phi_stop and _norm(v) <= gn.stop_speed:
            final = hold if math.isnan(gn.final_heading) else gn.final_heading
            self._set_scalar('ref_heading', final)
            self._set_scalar('t_stop', t)
            self._set_scalar('stopped', True, bool)
            stopped = True
        if gn.restart_ratio > 0 and stopped and phi > gn.restart_ratio * gn.phi_stop:
            stopped = False
            self._set_scalar('stopped', False, bool)
            self._set_scalar('ref_t0', t)
            self._set_scalar('t_last_switch', t)
        return stopped

    def step(self, t, x, y, th, v, w, dt):
        """Controller.step: the :class:`ControlOutput` of ``step_floats``, which each scheme's
        class defines: the step on Python floats, inputs lists (or arrays) of N values,
        returning (u_s, u_r, phi, ref, g): u_s, u_r and g lists, phi and the heading
        reference floats; it updates the state as ``step`` does."""
        return self._output(*self.step_floats(t, x, y, th, v, w, dt))

    def _output(self, u_s, u_r, phi, ref, g):
        n = self._n
        refs = ref if isinstance(ref, list) else [ref] * n
        arr = np.array((u_s, u_r, g, refs), dtype=float).reshape((4,) + self._nshape)
        phi_out = np.float64(phi) if not self._bshape else np.full(self._bshape, phi)
        return ControlOutput(u_s=arr[0], u_r=arr[1], phi=phi_out, heading_ref=arr[3], g=arr[2])


class _ScalarTimeVarying(_ScalarMixin):
    """PBVC / APBVC step on floats (see PBVC.step in time_varying.py)."""

    def step_floats(self, t, x, y, th, v, w, dt):
        gn = self.gains
        st = self.state
        n = self._n
        w_in = _flat(w, n)
        v_in = _flat(v, n)
        th_hat = _flat(st.theta_hat, n)
        if self.adaptive:
            gd = gn.gamma * dt
            th_hat = [q + gd * wi * wi * vi for q, wi, vi in zip(th_hat, w_in, v_in)]
            st.theta_hat = self._out_array(th_hat)
        x, y, th, v, w = self._inputs(x, y, th, v_in, w_in, dt)
        t = t + (0.5 * dt if gn.predict else 0.0)
        ex, ey, phi, g = self._common_scalar(x, y, th)
        phi_s = self._supervised_scalar(t, x, y, th, v, w, ex, ey, phi)[2]
        stopped = bool(_item(st.stopped))
        omega = 0.0 if stopped else gn.omega_o
        ref = _item(st.ref_heading) + omega * (t - _item(st.ref_t0))
        stopped = self._stop_scalar(t, phi_s, v, ref, stopped)
        omega = 0.0 if stopped else gn.omega_o
        ref = _item(st.ref_heading) + omega * (t - _item(st.ref_t0))
        b_s, k_d, k_p = gn.b_s, gn.k_d, gn.k_p
        u_s = [-q * wi * wi - b_s * vi - gi for q, wi, vi, gi in zip(th_hat, w, v, g)]
        u_r = [-k_d * (wi - omega) - k_p * _wrap(ti - ref) for wi, ti in zip(w, th)]
        return u_s, u_r, phi, ref, g


class ScalarPBVC(_ScalarTimeVarying, PBVC):
    """PBVC, scalar step."""


class ScalarAPBVC(_ScalarTimeVarying, APBVC):
    """APBVC, scalar step."""


class _ScalarSwitching(_ScalarMixin):
    """PBSC / RPBSC step on floats (see PBSC.step, RPBSC._sliding_s in switching.py)."""

    def step_floats(self, t, x, y, th, v, w, dt):
        gn = self.gains
        st = self.state
        n = self._n
        x, y, th, v, w = self._inputs(x, y, th, v, w, dt)
        ex, ey, phi, g = self._common_scalar(x, y, th)
        # supervisor (PBSC._supervise)
        hdgs, chs, shs, pinv = self._dist.lists
        sigma = int(_item(st.sigma))
        hd = hdgs[sigma]
        exs, eys, phi_s, ths = self._supervised_scalar(t, x, y, th, v, w, ex, ey, phi)
        stopped = self._stop_scalar(t, phi_s, v, hd, bool(_item(st.stopped)))
        ch, sh = chs[sigma], shs[sigma]
        h = [ch * a + sh * b for a, b in zip(exs, eys)]
        d2 = 0.0
        for hi, row in zip(h, pinv[sigma]):
            acc = 0.0
            for pij, hj in zip(row, h):
                acc += pij * hj
            d2 += hi * acc
        dist = math.sqrt(d2) if d2 > 0.0 else (0.0 if d2 == d2 else d2)
        if (not stopped) and phi_s > gn.phi_stop and dist <= gn.delta_m:
            if (_norm(v) <= gn.eps_v
                    and _max_abs(_wrap(ti - hd) for ti in ths) <= gn.heading_tol
                    and _max_abs(w) <= gn.rate_tol
                    and t - _item(st.t_last_switch) >= gn.min_dwell
                    and not (t - _item(st.turn_t0) < gn.turn_time)):
                sigma = (sigma + 1) % len(gn.headings)
                self._set_scalar('sigma', sigma, int)
                self._set_scalar('switches', int(_item(st.switches)) + 1, int)
                self._set_scalar('t_last_switch', t)
        ref = _item(st.ref_heading) if stopped else hdgs[sigma]
        th_hat = _flat(st.theta_hat, n)
        b_s, k_d, k_p = gn.b_s, gn.k_d, gn.k_p
        if self.robust:
            slide_s = self._sliding_s_scalar(v, w, dt)
            slide_r = self._sliding_r_scalar(v, w)
            u_s = [-q * wi * wi - b_s * vi - gi - si
                   for q, wi, vi, gi, si in zip(th_hat, w, v, g, slide_s)]
            cross = [(vi * wi) * (q + ri) for vi, wi, q, ri in zip(v, w, th_hat, slide_r)]
            # RPBSC._remember
            st.extra['prev'] = (v, u_s, [q * wi * wi for q, wi in zip(th_hat, w)])
        else:
            u_s = [-q * wi * wi - b_s * vi - gi for q, wi, vi, gi in zip(th_hat, w, v, g)]
            cross = [(vi * wi) * q for vi, wi, q in zip(v, w, th_hat)]
        # None: no shaping, or the transition is over (the set-point, as a step)
        shaped = self._reference_scalar(t, th, ref) if gn.turn_time > 0 else None
        if shaped is None:
            u_r = [c - k_d * wi - k_p * _wrap(ti - ref) for c, wi, ti in zip(cross, w, th)]
            return u_s, u_r, phi, ref, g
        refs, rates, accs = shaped
        u_r = [c - k_d * (wi - ri) - k_p * _wrap(ti - r)
               for c, wi, ri, ti, r in zip(cross, w, rates, th, refs)]
        if self._inertia_list is not None:
            u_r = [u + ji * ai for u, ji, ai in zip(u_r, self._inertia_list, accs)]
        return u_s, u_r, phi, refs, g

    def _transition_scalar(self, t, frm, to, t0):
        """PBSC.transition on floats: (r_o, r_o', r_o'') lists."""
        big_t = self.gains.turn_time
        tau = _clip((t - t0) / big_t, 0.0, 1.0)
        one = 1.0 - tau
        p = tau * tau * tau * (10.0 - 15.0 * tau + 6.0 * tau * tau)
        dp = 30.0 * tau * tau * one * one / big_t
        ddp = 60.0 * tau * one * (1.0 - 2.0 * tau) / (big_t * big_t)
        ds = [_wrap(to - f) for f in frm]
        if tau >= 1.0:
            r = [to] * len(frm)
        else:
            r = [f + d * p for f, d in zip(frm, ds)]
        return r, [d * dp for d in ds], [d * ddp for d in ds]

    def _reference_scalar(self, t, th, target):
        """PBSC._reference on floats, for the set-point ``target``: (r_o, r_o', r_o'')
        lists, or None once the transition is over."""
        st = self.state
        to = _item(st.turn_to)
        if not to == target:
            if to != to:
                cur = list(th)
            else:
                cur = self._transition_scalar(t, _flat(st.turn_from, self._n), to,
                                              _item(st.turn_t0))[0]
            st.turn_from = self._out_array(cur)
            self._set_scalar('turn_t0', t)
            self._set_scalar('turn_to', target)
        elif not t - _item(st.turn_t0) < self.gains.turn_time:
            return None
        return self._transition_scalar(t, _flat(st.turn_from, self._n), _item(st.turn_to),
                                       _item(st.turn_t0))

    def _sliding_s_scalar(self, v, w, dt):
        gn = self.gains
        n = self._n
        if gn.leak_norm == 'stacked':
            wn = [_norm(w)] * n
        else:
            wn = [abs(a) for a in w]
        eta, rate_tol, eps_s = gn.eta, gn.rate_tol, gn.eps_s
        force = [eta * a for a in wn]
        mode = 'sgn' if self._mass_list is None else gn.sliding
        out = []
        if mode == 'sgn':
            for fi, vi, wi in zip(force, v, w):
                s = _sign(vi) if abs(wi) > rate_tol else _clip(vi / eps_s, -1.0, 1.0)
                out.append(fi * s)
            return out
        mass = self._mass_list
        if mode == 'implicit':
            for fi, vi, wi, mi in zip(force, v, w, mass):
                layer = fi * dt / mi
                if layer <= 1e-12:      # np.maximum(., 1e-12), NaN kept
                    layer = 1e-12
                if not abs(wi) > rate_tol:
                    layer = eps_s if layer < eps_s else layer
                out.append(fi * _clip(vi / layer, -1, 1))
            return out
        extra = self.state.extra
        prev = extra.get('prev')
        leak = extra.get('leak')
        leak = [0.0] * n if leak is None else _flat(leak, n)
        if prev is not None:
            pv, pu, pff = (_flat(a, n) for a in prev)
            gain = self.LEAK_GAIN
            leak = [lk + gain * (mi * (vi - pvi) / dt - (pui + pfi) - lk)
                    for lk, mi, vi, pvi, pui, pfi in zip(leak, mass, v, pv, pu, pff)]
        extra['leak'] = leak
        db = self.DEADBEAT
        for lk, mi, vi, wi, fi in zip(leak, mass, v, w, force):
            if abs(wi) > rate_tol:
                out.append(_clip(lk + db * mi * vi / dt, -fi, fi))
            else:
                out.append(_clip(vi / eps_s, -1.0, 1.0) * fi)
        return out

    def _sliding_r_scalar(self, v, w):
        gn = self.gains
        y = [vi * wi * wi for vi, wi in zip(v, w)]
        norm = _norm(y)
        den = norm if norm > gn.eps_r or norm != norm else gn.eps_r
        rho = -gn.rho
        return [rho * a / den for a in y]


class ScalarPBSC(_ScalarSwitching, PBSC):
    """PBSC, scalar step."""


class ScalarRPBSC(_ScalarSwitching, RPBSC):
    """RPBSC, scalar step."""


SCALAR_SCHEMES = {'pbvc': ScalarPBVC, 'apbvc': ScalarAPBVC, 'pbsc': ScalarPBSC,
                  'rpbsc': ScalarRPBSC}
