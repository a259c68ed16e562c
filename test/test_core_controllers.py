"""Control laws against the thesis equations and the energy identities (docs/theory.md).

The continuous-time identities are checked pointwise: at a random state, dV/dt computed
from the plant's true dynamics under each control law must equal (or bound) -b_s sum v^2.
A sign error in any law or in the adaptation breaks these tests.
"""

from pathlib import Path

import numpy as np
import pytest

from pbc_formation.core import dynamics as dyn
from pbc_formation.core.controllers import Gains, make_controller
from pbc_formation.core.formation import Formation, edges_for, laplacian, shape_offsets

MASS = np.array([6.7, 3.4, 3.4, 4.2])
INERTIA = np.array([0.1, 0.4, 0.075, 0.2])
THETA = MASS * np.array([0.1, 0.25, 0.12, 0.075])
CONFIG = Path(__file__).resolve().parents[1] / 'config'


def _formation():
    return Formation(laplacian(4, edges_for('ring', 4)), *shape_offsets('polygon', 4, 1.0))


def _dvdt(scheme, gains, theta_hat, rng):
    """Return (dV/dt, -b_s sum v^2, leak) at a random state, continuous time."""
    form = _formation()
    ctrl = make_controller(scheme, gains.replace(predict=False), form, theta_hat,
                           mass_hat=MASS * 0.5)
    x, y, th = rng.normal(size=4), rng.normal(size=4), rng.uniform(-3, 3, 4)
    v, w = rng.normal(size=4), rng.normal(size=4) * 2
    # the controller's own adaptation rate: its update over a unit step of a copy
    probe = make_controller(scheme, gains.replace(predict=False), form, theta_hat,
                            mass_hat=MASS * 0.5)
    probe.step(0.3, x, y, th, v, w, 1.0)
    theta_hat_dot = probe.state.theta_hat - theta_hat
    dt = 1e-9   # adaptation step negligible: Theta_hat is the value below
    out = ctrl.step(0.3, x, y, th, v, w, dt)
    th_hat = ctrl.state.theta_hat
    st = dyn.make_state(x, y, th, v, w)
    der = dyn.reduced_rhs(st, out.u_s, out.u_r, MASS, INERTIA, THETA)
    ex, ey = form.errors(x, y)
    dphi = gains.k_s * np.sum(ex * der[dyn.X] + ey * der[dyn.Y])
    dkappa = np.sum(MASS * v * der[dyn.V])
    dv = dkappa + dphi
    if scheme == 'apbvc':
        dv += np.sum((THETA - th_hat) * (-theta_hat_dot)) / gains.gamma
    else:
        np.testing.assert_array_equal(theta_hat_dot, 0.0)   # nominal: no adaptation
    leak = np.sum(v * (THETA - th_hat) * w * w)
    return dv, -gains.b_s * np.sum(v * v), leak


def test_apbvc_energy_identity_exact():
    rng = np.random.default_rng(0)
    g = Gains(k_s=500, b_s=300, gamma=3.0)
    for _ in range(50):
        dv, diss, _ = _dvdt('apbvc', g, THETA * 0.2, rng)
        assert dv == pytest.approx(diss, rel=1e-9, abs=1e-9)


@pytest.mark.parametrize('impl', ['vector', 'scalar'])
def test_apbvc_energy_audit_of_a_run(impl):
    """The run's own energy ledger: V(t) - V(0) + D(t) stays within 1 % of V(0) for APBVC
    (Theta_hat adapted by the controller's law), while the nominal PBVC with the same
    estimates leaks (the audit is not tautological)."""
    from pbc_formation.core.config import load_config
    from pbc_formation.core.scenario import simulate_batch
    cfg = load_config(CONFIG / 'thesis_sim.yaml', duration=4.0)
    res = {}
    for scheme in ('apbvc', 'pbvc'):
        force = 'scalar' if impl == 'scalar' else 'vector'
        s = simulate_batch(cfg, scheme, [0.8], [3], record=False, impl=force).summaries[0]
        res[scheme] = s['energy']
    assert abs(res['apbvc']['residual']) <= 0.01 * res['apbvc']['V0']
    assert res['apbvc']['max_leak'] <= 0.01 * res['apbvc']['V0']
    # measured: |residual| 0.27 J (APBVC) and 11.1 J (PBVC) of V0 = 2330 J
    assert abs(res['pbvc']['residual']) > 10 * abs(res['apbvc']['residual'])


@pytest.mark.parametrize('scheme', ['pbvc', 'pbsc'])
def test_nominal_leak_identity(scheme):
    rng = np.random.default_rng(2)
    g = Gains(k_s=200, b_s=60)
    for _ in range(50):
        dv, diss, leak = _dvdt(scheme, g, THETA * 0.2, rng)
        assert dv == pytest.approx(diss + leak, rel=1e-9, abs=1e-9)
        # with exact parameters there is no leak
        dv, diss, leak = _dvdt(scheme, g, THETA, rng)
        assert leak == pytest.approx(0, abs=1e-12)
        assert dv == pytest.approx(diss, rel=1e-9, abs=1e-9)


def test_rpbsc_sliding_absorbs_leak():
    """With eta >= |Theta_tilde| |w| the s-side energy decreases at least as fast as b_s v^2."""
    rng = np.random.default_rng(3)
    theta_hat = THETA * 1.8   # U = -0.8
    eta = np.max(np.abs(THETA - theta_hat)) * 6.0   # |w| <= 6 below
    g = Gains(k_s=200, b_s=60, eta=eta, rate_tol=1e-2)
    worst = -np.inf
    for _ in range(200):
        dv, diss, leak = _dvdt('rpbsc', g, theta_hat, rng)
        worst = max(worst, dv - diss)
    assert worst <= 1e-9
    # and without the sliding term (eta = 0) the same states leak energy
    g0 = g.replace(eta=0.0)
    leaks = [(_dvdt('rpbsc', g0, theta_hat, rng)) for _ in range(50)]
    assert max(dv - diss for dv, diss, _ in leaks) > 1e-3


def test_rpbsc_r_side_sliding_sign():
    """du_r = -rho y/||y||: the r-side leak y . (Theta_hat - Theta + du_r) <= 0 (4.10)."""
    rng = np.random.default_rng(4)
    form = _formation()
    theta_hat = THETA * 0.2
    rho = np.linalg.norm(THETA - theta_hat) * 1.01
    ctrl = make_controller('rpbsc', Gains(rho=rho, eps_r=1e-9, predict=False), form,
                           theta_hat)
    for _ in range(50):
        v, w = rng.normal(size=4), rng.normal(size=4)
        du = ctrl._sliding_r(v, w)
        y = v * w * w
        assert np.dot(y, theta_hat - THETA + du) <= 1e-12
        np.testing.assert_allclose(du, -rho * y / np.linalg.norm(y))


def test_pbvc_law_matches_thesis_equations():
    """u_s = -Theta_hat w^2 - b_s v - g and u_r = -k_d (w - omega_o) - k_p (th - th_o(t))."""
    form = _formation()
    g = Gains(k_s=500, b_s=300, k_p=5, k_d=3, omega_o=3.0, heading0=0.2, predict=False)
    theta_hat = THETA * 0.5
    ctrl = make_controller('pbvc', g, form, theta_hat)
    x, y = np.array([0.1, 0.9, 1.2, -0.3]), np.array([0.0, 0.2, 1.1, 0.8])
    th, v, w = np.array([0.3, 0.5, 0.6, 0.9]), np.array([0.1, -0.2, 0.3, 0.0]), \
        np.array([2.9, 3.1, 3.0, 2.5])
    t = 0.1
    out = ctrl.step(t, x, y, th, v, w, 1 / 240)
    ex, ey = form.errors(x, y)
    gi = 500 * (np.cos(th) * ex + np.sin(th) * ey)
    np.testing.assert_allclose(out.u_s, -theta_hat * w ** 2 - 300 * v - gi)
    np.testing.assert_allclose(out.u_r, -3 * (w - 3.0) - 5 * (th - (0.2 + 3.0 * t)))
    np.testing.assert_allclose(ctrl.state.theta_hat, theta_hat)   # nominal: no adaptation


def test_apbvc_adaptation_step():
    form = _formation()
    g = Gains(gamma=3.0, predict=False)
    ctrl = make_controller('apbvc', g, form, THETA * 0.2)
    v, w = np.array([0.1, -0.2, 0.3, 0.0]), np.array([1.0, 2.0, -1.0, 3.0])
    ctrl.step(0.0, np.zeros(4), np.zeros(4), np.zeros(4), v, w, 0.01)
    np.testing.assert_allclose(ctrl.state.theta_hat, THETA * 0.2 + 3.0 * 0.01 * w * w * v)


def test_switching_supervisor_and_stop():
    """A switch happens only on the manifold, at rest, headings settled; stop at phi_stop."""
    form = _formation()
    g = Gains(k_s=200, phi_stop=2e-5, delta_m=1e-4, eps_v=1e-3, min_dwell=0.0,
              predict=False)
    ctrl = make_controller('pbsc', g, form, THETA)
    ox, oy = form.ox, form.oy
    zero = np.zeros(4)
    # on G_0 (x in formation), y off: should switch to sigma = 1
    y = oy + np.array([0.1, -0.1, 0.0, 0.05])
    ctrl.step(1.0, ox + 2.0, y, zero, zero, zero, 1 / 240)
    assert ctrl.state.sigma == 1 and ctrl.state.switches == 1
    # moving: no switch
    ctrl.step(2.0, ox + 2.0, y, np.full(4, np.pi / 2), np.full(4, 0.1), zero, 1 / 240)
    assert ctrl.state.sigma == 1
    # off G_1: no switch
    ctrl.step(3.0, ox + 2.0, y, np.full(4, np.pi / 2), zero, zero, 1 / 240)
    assert ctrl.state.sigma == 1
    # converged: practical stop, heading held at th_sigma
    out = ctrl.step(4.0, ox, oy, np.full(4, np.pi / 2), zero, zero, 1 / 240)
    assert ctrl.state.stopped and ctrl.state.t_stop == 4.0
    np.testing.assert_allclose(out.heading_ref, np.pi / 2)


def test_batch_matches_single():
    form = _formation()
    rng = np.random.default_rng(9)
    theta_hat = np.stack([THETA * 0.2, THETA * 1.8, THETA])
    for scheme in ('pbvc', 'apbvc', 'pbsc', 'rpbsc'):
        batch = make_controller(scheme, Gains(), form, theta_hat, (3,), mass_hat=MASS)
        singles = [make_controller(scheme, Gains(), form, theta_hat[i], mass_hat=MASS)
                   for i in range(3)]
        for k in range(5):
            args = [rng.normal(size=(3, 4)) for _ in range(5)]
            out = batch.step(k / 240, *args, 1 / 240)
            for i, c in enumerate(singles):
                o = c.step(k / 240, *[a[i] for a in args], 1 / 240)
                np.testing.assert_allclose(out.u_s[i], o.u_s, atol=1e-12)
                np.testing.assert_allclose(out.u_r[i], o.u_r, atol=1e-12)


def test_equivalent_sliding_loop_is_stable_over_mass_uncertainty():
    """Linearised loop of RPBSC's equivalent-control sliding (state v, a_{k-1}, d_hat):
    stable for m_hat / m in [0.1, 2.2], i.e. for U in [-1.2, 0.9]."""
    from pbc_formation.core.controllers import RPBSC
    beta, kappa = RPBSC.LEAK_GAIN, RPBSC.DEADBEAT
    for r in np.linspace(0.1, 2.2, 43):
        dh = np.array([0.0, beta * (r - 1.0), 1.0 - beta])
        a = -dh - np.array([kappa * r, 0.0, 0.0])
        v = np.array([1.0, 0.0, 0.0]) + a
        radius = max(abs(np.linalg.eigvals(np.vstack([v, a, dh]))))
        assert radius < 1.0, r


@pytest.mark.parametrize('ratio', [0.2, 1.0, 1.8])
def test_equivalent_sliding_cancels_leak_at_240hz(ratio):
    """A robot turning at w = 5 rad/s with Theta_tilde = 0.5 kg m: the leak force 12.5 N.
    Sampled at 240 Hz, the equivalent-control sliding holds v near zero (mean drift far
    below the explicit signum's) for m_hat / m = ratio."""
    form = Formation(laplacian(2, [(0, 1)]), np.zeros(2), np.zeros(2))
    m, dt, w, leak = 3.4, 1 / 240, 5.0, 0.5 * 25.0
    drift = {}
    for mode in ('equivalent', 'sgn'):
        ctrl = make_controller('rpbsc', Gains(eta=10.0, b_s=100.0, sliding=mode, predict=False),
                               form, np.zeros(2), mass_hat=np.full(2, m * ratio))
        v = np.zeros(2)
        path = 0.0
        for k in range(480):
            f = ctrl._sliding_s(v, np.full(2, w), dt)
            u = -100.0 * v - f
            ctrl._remember(v, np.full(2, w), u)
            v_next = v + dt * (u + leak) / m
            path += 0.5 * dt * (v[0] + v_next[0])
            v = v_next
        drift[mode] = abs(path)
    assert drift['equivalent'] < 0.2 * drift['sgn']
    assert drift['equivalent'] < 2e-3
