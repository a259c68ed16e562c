"""Plant checks against the full Lagrangian form (5.1) (docs/theory.md: the plant)."""

import numpy as np
import pytest

from pbc_formation.core import drive
from pbc_formation.core import dynamics as dyn
from pbc_formation.core.params import Fleet

ROBOTS = [(6.7, 0.1, 0.1), (3.4, 0.4, 0.25), (3.4, 0.075, 0.12), (4.2, 0.2, 0.075)]
ANGLES = np.linspace(-np.pi, np.pi, 13)


def _s_matrix(th):
    return np.array([[np.cos(th), 0.0], [np.sin(th), 0.0], [0.0, 1.0]])


def _ds_matrix(th, w):
    return np.array([[-np.sin(th) * w, 0.0], [np.cos(th) * w, 0.0], [0.0, 0.0]])


@pytest.mark.parametrize('m,inertia,d', ROBOTS)
@pytest.mark.parametrize('th', ANGLES)
def test_full_form_properties(m, inertia, d, th):
    w = 1.7
    mm, cc, aa, dd, dm = dyn.full_matrices(th, w, m, inertia, d)
    # Mdot - 2C skew-symmetric
    skew = dm - 2 * cc
    np.testing.assert_allclose(skew + skew.T, 0.0, atol=1e-12)
    # numerical dM/dt along th' = w matches
    h = 1e-6
    mp = dyn.full_matrices(th + w * h, w, m, inertia, d)[0]
    mn = dyn.full_matrices(th - w * h, w, m, inertia, d)[0]
    np.testing.assert_allclose((mp - mn) / (2 * h), dm, atol=1e-6)
    # A D = 0 and the passive decomposition condition M_12^T D_s = 0
    np.testing.assert_allclose(aa @ dd, 0.0, atol=1e-12)
    np.testing.assert_allclose(mm[:2, 2] @ dd[:2, :1], 0.0, atol=1e-12)
    s = _s_matrix(th)
    np.testing.assert_allclose(s.T @ mm @ s, np.diag([m, inertia]), atol=1e-12)
    q = s.T @ (mm @ _ds_matrix(th, w) + cc @ s)
    np.testing.assert_allclose(q, [[0.0, -m * d * w], [m * d * w, 0.0]], atol=1e-12)


@pytest.mark.parametrize('m,inertia,d', ROBOTS)
def test_reduced_dynamics_match_constrained_full_form(m, inertia, d):
    """q'' from the full form with Lagrange multipliers equals S nu' + S' nu."""
    rng = np.random.default_rng(1)
    for _ in range(20):
        th, v, w = rng.uniform(-np.pi, np.pi), rng.normal(), rng.normal() * 2
        u_s, u_r = rng.normal() * 5, rng.normal()
        mm, cc, aa, dd, _ = dyn.full_matrices(th, w, m, inertia, d)
        s = _s_matrix(th)
        qdot = s @ [v, w]
        tau = s @ [u_s, u_r]       # S^T tau = (u_s, u_r) since S^T S = I
        da = np.array([[np.cos(th) * w, np.sin(th) * w, 0.0]])   # d/dt A
        kkt = np.block([[mm, aa.T], [aa, np.zeros((1, 1))]])
        rhs = np.concatenate([tau - cc @ qdot, -da @ qdot])
        qdd = np.linalg.solve(kkt, rhs)[:3]
        state = dyn.make_state([0.0], [0.0], [th], [v], [w])
        der = dyn.reduced_rhs(state, np.array([u_s]), np.array([u_r]), m, inertia, m * d)
        vdot, wdot = der[dyn.V, 0], der[dyn.W, 0]
        expected = s @ [vdot, wdot] + _ds_matrix(th, w) @ [v, w]
        np.testing.assert_allclose(qdd, expected, atol=1e-10)
        np.testing.assert_allclose(der[[dyn.X, dyn.Y, dyn.TH], 0], qdot, atol=1e-12)
        # the constraint holds: no side slip
        np.testing.assert_allclose(aa @ qdot, 0.0, atol=1e-12)


def test_energy_conserved_with_zero_input():
    fleet = Fleet(names=('a', 'b', 'c', 'd'), mass=[r[0] for r in ROBOTS],
                  inertia=[r[1] for r in ROBOTS], com_offset=[r[2] for r in ROBOTS],
                  wheel_radius=0.0325, half_track=0.135, gear_ratio=1.0)
    state = dyn.make_state(np.zeros(4), np.zeros(4), np.array([0.1, 1.0, -2.0, 3.0]),
                           np.array([0.5, -1.0, 0.2, 1.5]), np.array([2.0, -1.0, 3.0, 0.5]))
    k0 = sum(dyn.kinetic_energy(state, fleet.mass, fleet.inertia))
    zero = np.zeros(4)
    for _ in range(10):
        state = dyn.integrate_hold(state, zero, zero, 1.0, 1000, fleet.mass, fleet.inertia,
                                   fleet.theta)
    k1 = sum(dyn.kinetic_energy(state, fleet.mass, fleet.inertia))
    assert abs(k1 - k0) / k0 < 1e-9
    # and the energy is really exchanged between v and w (the test is not trivial)
    assert not np.allclose(state[dyn.V], [0.5, -1.0, 0.2, 1.5], atol=1e-2)


def test_power_balance_with_input():
    """d kappa / dt = u_s v + u_r w along a trajectory (Prop. 1, item 4)."""
    m, inertia, theta = np.array([6.7]), np.array([0.1]), np.array([0.67])
    state = dyn.make_state([0.0], [0.0], [0.3], [0.4], [1.2])
    u_s, u_r = np.array([2.0]), np.array([-0.3])
    work = 0.0
    k0 = sum(dyn.kinetic_energy(state, m, inertia))
    h = 1e-4
    for _ in range(10000):
        v0, w0 = state[dyn.V, 0], state[dyn.W, 0]
        state = dyn.rk4_step(state, u_s, u_r, h, m, inertia, theta)
        work += h * 0.5 * (u_s[0] * (v0 + state[dyn.V, 0]) + u_r[0] * (w0 + state[dyn.W, 0]))
    k1 = sum(dyn.kinetic_energy(state, m, inertia))
    assert k1 - k0 == pytest.approx(work, rel=1e-6)


def test_batch_axis():
    """A leading batch axis gives the same result as one scenario at a time."""
    rng = np.random.default_rng(3)
    st = dyn.make_state(rng.normal(size=(5, 4)), rng.normal(size=(5, 4)),
                        rng.normal(size=(5, 4)), rng.normal(size=(5, 4)),
                        rng.normal(size=(5, 4)))
    u_s, u_r = rng.normal(size=(5, 4)), rng.normal(size=(5, 4))
    m, inertia, theta = np.array([6.7, 3.4, 3.4, 4.2]), np.array([.1, .4, .075, .2]), \
        np.array([.67, .85, .408, .315])
    batch = dyn.integrate_hold(st, u_s, u_r, 1 / 240, 5, m, inertia, theta)
    for b in range(5):
        one = dyn.integrate_hold(st[b], u_s[b], u_r[b], 1 / 240, 5, m, inertia, theta)
        np.testing.assert_allclose(batch[b], one, rtol=0, atol=1e-14)


def test_wheel_map_round_trip():
    rng = np.random.default_rng(0)
    u_s, u_r = rng.normal(size=100) * 10, rng.normal(size=100)
    rw, c = 0.0325, np.full(100, 0.135)
    tl, tr = drive.wheel_torques(u_s, u_r, rw, c)
    np.testing.assert_allclose(drive.body_wrench(tl, tr, rw, c), (u_s, u_r), atol=1e-12)
    # definition of docs/theory.md (the plant)
    np.testing.assert_allclose((tr + tl) / rw, u_s, atol=1e-12)
    np.testing.assert_allclose(c * (tr - tl) / rw, u_r, atol=1e-12)
    # the float version (controller node's per-frame path): the same bits
    fl, fr = drive.wheel_torques_floats(u_s.tolist(), u_r.tolist(), [rw] * 100, c.tolist())
    np.testing.assert_array_equal(fl, tl)
    np.testing.assert_array_equal(fr, tr)
    ml, mr = drive.motor_torques(tl, tr, 51.0)
    np.testing.assert_allclose(ml * 51.0, tl)
    wl, wr = drive.wheel_speeds(0.3, 0.5, rw, 0.135)
    np.testing.assert_allclose(drive.body_velocity(wl, wr, rw, 0.135), (0.3, 0.5))


def test_saturation_keeps_ratio():
    a, b, sat = drive.saturate_pair(np.array([3.0, 0.5]), np.array([-1.5, 0.2]), 1.0)
    np.testing.assert_allclose(a, [1.0, 0.5])
    np.testing.assert_allclose(b, [-0.5, 0.2])
    assert sat.tolist() == [True, False]
