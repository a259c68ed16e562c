"""Passivity-based time-varying control: PBVC (3.1)+(3.14) and APBVC (3.7), (3.10).

All robots track one heading reference th_o(t) = th_o(0) + omega_o t (Sec. 5.1)::

    u_s = -Theta_hat w^2 - b_s v - g                      (Q_sr,hat w = -Theta_hat w^2)
    u_r = -k_d (w - omega_ref) - k_p wrap(th - th_ref(t))

APBVC adapts Theta_hat' = +gamma w^2 v (3.10 written out: -gamma Y_sr^T D_s nu_s with
Y_sr = [-w^2 cos th; -w^2 sin th]). Discretisation: at each step Theta_hat is first advanced
with the *current* measurement, then u is computed with the new estimate (semi-implicit,
symplectic Euler on the (v, Theta_tilde) pair). Forward Euler (old measurement) has
|eigenvalue| > 1 without damping; this order keeps |eigenvalue| <= 1 for
omega_a dt < 2, omega_a^2 = gamma w^4 / m.

Practical stop: once phi <= phi_stop and ||v|| <= stop_speed, th_ref freezes at the final
heading r_d (default: the reference heading at that instant) and omega_ref = 0.
"""

from __future__ import annotations

import numpy as np

from pbc_formation.core.controllers.base import ControlOutput, Controller

__all__ = ['PBVC', 'APBVC']


class PBVC(Controller):
    """Nominal passivity-based time-varying control; Theta_hat fixed at the nominal value."""

    scheme = 'pbvc'
    adaptive = False

    def reference(self, t):
        """Heading reference th_ref [rad] and its rate [rad/s], each shape (...)."""
        st = self.state
        omega = np.where(st.stopped, 0.0, self.gains.omega_o)
        return st.ref_heading + omega * (t - st.ref_t0), omega

    def step(self, t, x, y, th, v, w, dt):
        gn = self.gains
        st = self.state
        if self.adaptive:
            st.theta_hat = st.theta_hat + gn.gamma * dt * w * w * v
        x, y, th = self._predict(x, y, th, v, w, dt)
        t = t + (0.5 * dt if gn.predict else 0.0)
        ex, ey, phi, g = self._common(x, y, th)
        ref, omega = self.reference(t)
        # latch the stop with the reference heading of this instant
        phi_s = self._supervised(t, x, y, th, v, w, ex, ey, phi)[2]
        before = (st.stopped, st.ref_heading, st.ref_t0)
        self._practical_stop(t, phi_s, v, ref)
        if any(a is not b for a, b in zip(before, (st.stopped, st.ref_heading, st.ref_t0))):
            ref, omega = self.reference(t)      # the stop latched or re-armed
        ref_n = ref[..., None]
        u_s = -st.theta_hat * w * w - gn.b_s * v - g
        u_r = -gn.k_d * (w - omega[..., None]) - gn.k_p * self.heading_error(th, ref_n)
        return ControlOutput(u_s=u_s, u_r=u_r, phi=phi,
                             heading_ref=ref_n, g=g, shape=th.shape)


class APBVC(PBVC):
    """Adaptive passivity-based time-varying control, Theta_hat' = gamma w^2 v."""

    scheme = 'apbvc'
    adaptive = True
