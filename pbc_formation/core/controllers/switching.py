"""Passivity-based switching control: PBSC (3.1)+(4.1) and RPBSC (4.5), (4.9)-(4.11), (4.13).

Headings are held at r_sigma = th_sigma 1_N, th_sigma from ``gains.headings``::

    PBSC   u_s = -Theta_hat w^2 - b_s v - g
           u_r = Theta_hat w v - k_d w - k_p wrap(th - th_sigma)          (Q_rs,hat v)
    RPBSC  u_s = -Theta_hat w^2 - b_s v - g - eta |w| sgn(v)   (sat(v/eps_s) once |w| small)
           u_r = (v w)(Theta_hat + du_r) - k_d w - k_p wrap(th - th_sigma)
           du_r = -rho y / ||y|| if ||y|| > eps_r else -rho y / eps_r,  y = (v_i w_i^2)_i

Supervisor (Th. 3 / Th. 4): switch sigma -> sigma + 1 (mod p_s) when (1) phi > phi_stop,
(2) dist(s, G_sigma) <= delta_m (exact, see
:class:`~pbc_formation.core.formation.ManifoldDistance`), (3) ||v|| <= eps_v, and the headings
have settled (max |th - th_sigma| <= heading_tol, max |w| <= rate_tol), at least
``min_dwell`` after the previous switch. The settling condition is applied to PBSC too: it
is the "s stabilises on G_sigma" premise of Th. 3. When phi <= phi_stop (and ||v|| <=
stop_speed) the last switch goes to r_d (default: keep th_sigma).

Shaped set-points (``Gains.turn_time`` T > 0, our extension; T = 0 is the thesis's step):
each change of the set-point r_sigma (a switch, r_d, a restart, and the first set-point
from each robot's measured heading) is followed as the minimum-jerk transition
r_o(t) = r_from + wrap(r_sigma - r_from) p(tau), p = tau^3 (10 - 15 tau + 6 tau^2),
tau = (t - t_0) / T in [0, 1], tracked as in (3.5)::

    u_r = (v w) Theta_hat [+ du_r] + I_hat r_o'' - k_d (w - r_o') - k_p wrap(th - r_o)

The s-side law and its energetics do not depend on how r moves (the decoupling term
cancels Q_sr r'); what the shaping changes is the size of the leak (Theta - Theta_hat) w^2
that RPBSC's sliding term must absorb: a step of pi/2 under k_p = 50, k_d = 8 turns at up to
9 rad/s, a transition of 0.6 s at most 1.875 (pi/2) / T = 4.9 rad/s, so about 3.4x less
leak, spread over the transition instead of a few periods. No switch is taken during a
transition.
"""

from __future__ import annotations

import numpy as np

from pbc_formation.core.arrays import max_robots, sum_robots
from pbc_formation.core.controllers.base import ControlOutput, Controller
from pbc_formation.core.formation import ManifoldDistance, wrap_angle

__all__ = ['PBSC', 'RPBSC']


class PBSC(Controller):
    """Nominal passivity-based switching control."""

    scheme = 'pbsc'
    switching = True
    robust = False

    def __init__(self, gains, formation, theta_hat0, batch_shape=(), mass_hat=None,
                 inertia_hat=None):
        self._dist = ManifoldDistance(formation.lap, gains.headings)
        super().__init__(gains, formation, theta_hat0, batch_shape, mass_hat, inertia_hat)

    def _initial_heading(self) -> float:
        return float(self.gains.headings[0])

    def _gains_changed(self) -> None:
        self._dist = ManifoldDistance(self.formation.lap, self.gains.headings)

    def manifold_distance(self, x, y):
        """dist(s, G_sigma) [m] for the current switching index, shape (...)."""
        ex, ey = self.formation.errors(x, y)
        return self._dist(ex, ey, self.state.sigma)

    def target_heading(self):
        """Current set-point th_sigma (or r_d after the stop) [rad], shape (...)."""
        hd = np.asarray(self.gains.headings, dtype=float)[self.state.sigma]
        return np.where(self.state.stopped, self.state.ref_heading, hd)

    def _supervise(self, t, ex, ey, phi, th, v, w):
        """Practical stop and the switching rule; returns the switch flags (...).

        The cheap conditions (not stopped, phi, speed, dwell) are taken first; the settled
        headings and dist(s, G_sigma) only for the scenarios that pass them (the same
        decisions as evaluating all of them everywhere)."""
        gn = self.gains
        st = self.state
        hd = np.asarray(gn.headings, dtype=float)[st.sigma]
        speed = np.sqrt(sum_robots(v * v))
        self._practical_stop(t, phi, v, hd, speed)
        switch = ((~st.stopped) & (phi > gn.phi_stop) & (speed <= gn.eps_v)
                  & (t - st.t_last_switch >= gn.min_dwell))
        if gn.turn_time > 0:     # not during a set-point transition
            switch = switch & ~(t - st.turn_t0 < gn.turn_time)
        if not np.count_nonzero(switch):
            return switch
        if switch.ndim:     # the candidates only
            cand = switch
            ex, ey, th, w, hd, sigma = ex[cand], ey[cand], th[cand], w[cand], hd[cand], \
                st.sigma[cand]
        else:
            sigma = st.sigma
        ok = (max_robots(np.abs(self.heading_error(th, hd[..., None]))) <= gn.heading_tol) \
            & (max_robots(np.abs(w)) <= gn.rate_tol) & (self._dist(ex, ey, sigma) <= gn.delta_m)
        if switch.ndim:
            switch = switch.copy()
            switch[cand] = ok
        else:
            switch = switch & ok
        if np.count_nonzero(switch):
            st.sigma = np.where(switch, (st.sigma + 1) % len(gn.headings), st.sigma)
            st.switches = st.switches + switch
            st.t_last_switch = np.where(switch, t, st.t_last_switch)
        return switch

    def _sliding_s(self, v, w, dt):
        return 0.0

    def _sliding_r(self, v, w):
        return 0.0

    def _remember(self, v, w, u_s):
        pass

    def transition(self, t):
        """The shaped reference at ``t`` (``Gains.turn_time`` > 0): r_o, r_o', r_o''
        [rad, rad/s, rad/s^2], each (..., N), from the state's transition (NaN before the
        first set-point)."""
        st = self.state
        big_t = self.gains.turn_time
        tau = np.minimum(np.maximum((t - st.turn_t0) / big_t, 0.0), 1.0)[..., None]
        to = st.turn_to[..., None]
        d = wrap_angle(to - st.turn_from)
        one = 1.0 - tau
        p = tau * tau * tau * (10.0 - 15.0 * tau + 6.0 * tau * tau)
        dp = 30.0 * tau * tau * one * one / big_t
        ddp = 60.0 * tau * one * (1.0 - 2.0 * tau) / (big_t * big_t)
        r = np.where(tau >= 1.0, to, st.turn_from + d * p)
        return r, d * dp, d * ddp

    def _reference(self, t, th):
        """The heading reference of this step (..., N); during a transition also its rate
        and acceleration (else None): a new set-point starts a transition from the
        reference of this instant (the measured heading for the first one)."""
        target = self.target_heading()
        if self.gains.turn_time <= 0:
            return target[..., None], None, None
        st = self.state
        new = ~(st.turn_to == target)
        if np.count_nonzero(new):
            cur = np.where(np.isnan(st.turn_to)[..., None], th, self.transition(t)[0])
            st.turn_from = np.where(new[..., None], cur, st.turn_from)
            st.turn_t0 = np.where(new, t, st.turn_t0)
            st.turn_to = np.where(new, target, st.turn_to)
        elif not np.count_nonzero(t - st.turn_t0 < self.gains.turn_time):
            # every transition is over: r_o is the set-point, its rate and acceleration
            # zero (the values of transition(t) up to the sign of zeros, at less cost)
            return target[..., None], None, None
        return self.transition(t)

    def step(self, t, x, y, th, v, w, dt):
        gn = self.gains
        st = self.state
        x, y, th = self._predict(x, y, th, v, w, dt)
        ex, ey, phi, g = self._common(x, y, th)
        self._supervise(t, *self._supervised(t, x, y, th, v, w, ex, ey, phi), v, w)
        ref, rate, acc = self._reference(t, th)
        u_s = -st.theta_hat * w * w - gn.b_s * v - g - self._sliding_s(v, w, dt)
        if rate is None:
            u_r = (v * w) * (st.theta_hat + self._sliding_r(v, w)) - gn.k_d * w \
                - gn.k_p * self.heading_error(th, ref)
        else:
            u_r = (v * w) * (st.theta_hat + self._sliding_r(v, w)) - gn.k_d * (w - rate) \
                - gn.k_p * self.heading_error(th, ref)
            if self.inertia_hat is not None:
                u_r = u_r + self.inertia_hat * acc
        self._remember(v, w, u_s)
        return ControlOutput(u_s=u_s, u_r=u_r, phi=phi,
                             heading_ref=ref, g=g, shape=th.shape)


class RPBSC(PBSC):
    """Robust passivity-based switching control (sliding-mode terms (4.5), (4.11))."""

    scheme = 'rpbsc'
    robust = True
    LEAK_GAIN = 0.5   # smoothing of the leak estimate (equivalent control)
    DEADBEAT = 0.5    # share of m_hat v / dt removed per period

    def _sliding_s(self, v, w, dt):
        """The s-side sliding term: eta |w| sgn(v) (4.5), eta |w| sat(v / eps_s) (4.13) once
        |w| <= rate_tol. Returned as the force subtracted from u_s [N].

        ``gains.sliding`` selects how the signum is realised at the control rate:

        * ``sgn``: literally, explicit. At 240 Hz it chatters with amplitude
          eta |w| dt / m and lets the leak Theta_tilde w^2 through on average, O(dt).
        * ``implicit``: backward Euler of the set-valued sgn (Acary & Brogliato 2010),
          sgn(v) -> sat(m_hat v / (eta |w| dt)); chattering-free, always dissipative.
        * ``equivalent`` (default): the sliding term takes the value of its equivalent
          control (Utkin), estimated from the last period with a one-step delay (Su,
          Drakunov & Ozguner 2000): the leak estimate
          d_raw = m_hat (v_k - v_{k-1}) / dt - (u_{k-1} + Theta_hat w_{k-1}^2), smoothed
          d_hat += 0.5 (d_raw - d_hat), plus a deadbeat share 0.5 m_hat v / dt, clipped to
          the thesis bound eta |w|. At rest in the sliding phase d_hat is exact whatever
          m_hat is, so the leak is cancelled instead of averaged. The loop is stable for
          m_hat / m in [0.1, 2.2] (spectral radius <= 0.92 on [0.2, 1.8], i.e. U in
          [-0.8, 0.8]; checked in test_core_controllers). The magnitude never exceeds
          eta |w|, as in (4.5).
        """
        gn = self.gains
        if gn.leak_norm == 'stacked':
            wn = np.sqrt(np.sum(w * w, axis=-1, keepdims=True))
        else:
            wn = np.abs(w)
        force = gn.eta * wn
        turning = (wn if gn.leak_norm != 'stacked' else np.abs(w)) > gn.rate_tol
        mass = self.mass_hat
        if gn.sliding == 'sgn' or mass is None:
            sgn = np.where(turning, np.sign(v), np.clip(v / gn.eps_s, -1.0, 1.0))
            return force * sgn
        if gn.sliding == 'implicit':
            layer = np.maximum(force * dt / mass, 1e-12)
            sgn = np.clip(v / np.where(turning, layer, np.maximum(layer, gn.eps_s)), -1, 1)
            return force * sgn
        prev = self.state.extra.get('prev')
        leak = self.state.extra.get('leak')
        if leak is None:
            leak = np.zeros_like(v)
        if prev is not None:
            pv, pu, pff = prev
            leak = leak + self.LEAK_GAIN * (mass * (v - pv) / dt - (pu + pff) - leak)
        self.state.extra['leak'] = leak
        want = leak + self.DEADBEAT * mass * v / dt
        # np.clip(a, lo, hi) as minimum(maximum(a, lo), hi): the same values (NaN and
        # signed zeros included), without np.clip's Python-level wrapper
        slide = np.minimum(np.maximum(want, -force), force)
        settled = np.minimum(np.maximum(v / gn.eps_s, -1.0), 1.0) * force
        return np.where(turning, slide, settled)

    def _remember(self, v, w, u_s):
        self.state.extra['prev'] = (np.array(v, dtype=float), np.array(u_s, dtype=float),
                                    self.state.theta_hat * w * w)

    def applied(self, u_s) -> None:
        """The leak estimate of the next step uses the force the plant received (the
        saturated u_s when a wheel torque limit is set), not the one computed."""
        prev = self.state.extra.get('prev')
        if prev is not None:
            self.state.extra['prev'] = (prev[0], np.array(u_s, dtype=float), prev[2])

    def _sliding_r(self, v, w):
        gn = self.gains
        y = v * w * w
        norm = np.sqrt(sum_robots(y * y))[..., None]
        return -gn.rho * y / np.maximum(norm, gn.eps_r)
