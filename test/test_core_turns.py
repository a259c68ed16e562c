"""Shaped set-points of the switching schemes (``switching.turn_time``) and the supervisor's
pose average carried forward with the twist (``Gains.pose_predict``)."""

from pathlib import Path

import numpy as np
import pytest

from pbc_formation.core.config import load_config
from pbc_formation.core.controllers import Gains, make_controller
from pbc_formation.core.formation import Formation, edges_for, laplacian, shape_offsets
from pbc_formation.core.noise import noise_allowance
from pbc_formation.core.scenario import simulate

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / 'config' / 'thesis_sim.yaml'
DT = 1.0 / 240.0


def _ring(n=4):
    return Formation(laplacian(n, edges_for('ring', n)), *shape_offsets('polygon', n, 1.0))


def _pbsc(impl, **gains):
    g = Gains(**{'min_dwell': 0.0, 'delta_m': 10.0, 'eps_v': 10.0, 'heading_tol': 10.0,
                 'rate_tol': 100.0, 'phi_stop': 1e-12, 'restart_ratio': 0.0, **gains})
    return make_controller('pbsc', g, _ring(), np.zeros(4), impl=impl,
                           inertia_hat=np.array([0.02, 0.08, 0.015, 0.04]))


@pytest.mark.parametrize('impl', ['vector', 'scalar'])
def test_transition_is_a_minimum_jerk_from_the_heading_to_the_set_point(impl):
    """The first set-point: r_o starts at each robot's measured heading with zero rate,
    reaches the set-point exactly at turn_time with zero rate, is monotone, its rate and
    acceleration are its derivatives, and the peak rate is 1.875 |delta| / T."""
    big_t = 0.25
    ctrl = _pbsc(impl, turn_time=big_t, headings=(0.3, 1.8), heading_tol=1e-9)
    th0 = np.array([-1.0, 0.3, 2.0, -2.9])       # -2.9 -> 0.3 the short way (+3.2 - 2 pi)
    x, y = _ring().ox + 0.5, _ring().oy
    refs = []
    for k in range(int(big_t / DT) + 12):
        out = ctrl.step(k * DT, x, y, th0, np.zeros(4), np.zeros(4), DT)
        refs.append(np.ravel(out.heading_ref))
    refs = np.array(refs)
    np.testing.assert_allclose(refs[0], th0, atol=0, rtol=0)
    np.testing.assert_array_equal(refs[-1], np.full(4, 0.3))      # exactly the set-point
    delta = (0.3 - th0 + np.pi) % (2 * np.pi) - np.pi
    steps = (np.diff(refs, axis=0) + np.pi) % (2 * np.pi) - np.pi
    np.testing.assert_allclose(np.sum(steps, axis=0), delta, atol=1e-12)   # the short way
    assert np.all(steps * np.sign(delta) >= -1e-15)                # monotone, no overshoot
    # rate and acceleration against central differences of the closed form
    sw = ctrl if impl == 'vector' else make_controller(
        'pbsc', ctrl.gains, _ring(), np.zeros(4), impl='vector')
    sw.state.turn_from, sw.state.turn_to, sw.state.turn_t0 = th0, np.array(0.3), np.array(0.0)
    h = 1e-6
    for t in np.linspace(0.01, big_t - 0.01, 9):
        r_m, r_p = sw.transition(t - h)[0], sw.transition(t + h)[0]
        r, rate, acc = sw.transition(t)
        np.testing.assert_allclose(rate, (r_p - r_m) / (2 * h), rtol=1e-6, atol=1e-8)
        rate_m, rate_p = sw.transition(t - h)[1], sw.transition(t + h)[1]
        np.testing.assert_allclose(acc, (rate_p - rate_m) / (2 * h), rtol=1e-5, atol=1e-5)
    peak = np.max(np.abs(sw.transition(big_t / 2)[1]))
    assert peak == pytest.approx(1.875 * np.max(np.abs(delta)) / big_t, rel=1e-12)


@pytest.mark.parametrize('scheme', ['pbsc', 'rpbsc'])
def test_turn_time_zero_is_the_thesis_step_law(scheme):
    """turn_time 0: u_r = (v w)(Theta_hat [+ du_r]) - k_d w - k_p wrap(th - th_sigma), (4.1) /
    (4.9), whatever the inertia estimate; the transition state is never set."""
    rng = np.random.default_rng(5)
    for impl in ('vector', 'scalar'):
        g = Gains(k_p=50.0, k_d=8.0, eta=10.0, rho=0.0, predict=False)
        ctrl = make_controller(scheme, g, _ring(), np.full(4, 0.2), impl=impl,
                               mass_hat=np.full(4, 1.0), inertia_hat=np.full(4, 0.05))
        for k in range(30):
            x, y = rng.normal(size=4), rng.normal(size=4)
            th, v, w = rng.uniform(-3, 3, 4), rng.normal(size=4), rng.normal(size=4)
            out = ctrl.step(k * DT, x, y, th, v, w, DT)
            hd = np.ravel(out.heading_ref)
            assert np.all(hd == g.headings[int(ctrl.state.sigma)]) or bool(ctrl.state.stopped)
            want = (v * w) * 0.2 - 8.0 * w - 50.0 * ((th - hd + np.pi) % (2 * np.pi) - np.pi)
            np.testing.assert_allclose(np.ravel(out.u_r), want, rtol=1e-12, atol=1e-12)
        assert np.all(np.isnan(ctrl.state.turn_to)) and np.all(np.isnan(ctrl.state.turn_t0))


@pytest.mark.parametrize('impl', ['vector', 'scalar'])
def test_no_switch_during_a_transition_and_each_switch_starts_one(impl):
    """With every other switching condition always true, the switches come exactly one
    turn_time apart; each starts a transition from the reference of that instant; u_r has
    the rate and the inertia feedforward of (3.5)."""
    big_t = 0.1
    ctrl = _pbsc(impl, turn_time=big_t)
    x, y = 1.5 * _ring().ox, _ring().oy      # off the formation: phi > 0
    th = np.zeros(4)
    t_sw = []
    for k in range(200):
        before = int(ctrl.state.switches)
        out = ctrl.step(k * DT, x, y, th, np.zeros(4), np.zeros(4), DT)
        if int(ctrl.state.switches) > before:
            t_sw.append(k * DT)
            assert float(ctrl.state.turn_t0) == k * DT
            # the new transition starts where the reference was
            np.testing.assert_allclose(np.ravel(out.heading_ref), np.ravel(ctrl.state.turn_from),
                                       atol=1e-15)
    gaps = np.diff(t_sw)       # (the first may come at t = 0, before any set-point)
    assert len(t_sw) >= 5
    assert np.all(gaps >= big_t - 1e-12) and np.all(gaps <= big_t + DT + 1e-12)
    # mid-transition: the rate and the inertia feedforward of (3.5)
    vec = _pbsc('vector', turn_time=big_t)
    vec.step(0.0, x, y, th, np.zeros(4), np.zeros(4), DT)     # first set-point: 0 from 0
    vec.state.sigma = np.array(1)
    vec.state.turn_from, vec.state.turn_to = np.zeros(4), np.array(np.pi / 2)
    vec.state.turn_t0 = np.array(0.0)
    t = 0.03
    r, rate, acc = vec.transition(t)
    out = vec.step(t, x, y, th, np.zeros(4), np.zeros(4), DT)
    np.testing.assert_array_equal(out.heading_ref, r)
    g = vec.gains
    want = g.k_d * rate - g.k_p * (th - r) + vec.inertia_hat * acc
    np.testing.assert_allclose(out.u_r, want, rtol=1e-12)
    assert np.all(rate > 0) and np.all(acc != 0)


@pytest.mark.parametrize('impl', ['vector', 'scalar'])
def test_a_stop_during_a_transition_keeps_it(impl):
    """The practical stop holds the current set-point (r_d default): the transition
    towards it goes on unchanged instead of becoming a step."""
    big_t = 0.2
    ctrl = _pbsc(impl, turn_time=big_t, phi_stop=1.0, stop_speed=1.0, heading_tol=1e-12)
    shaped = _pbsc(impl, turn_time=big_t, phi_stop=-1.0, heading_tol=1e-12)   # no switch
    x, y = _ring().ox, _ring().oy           # in formation: phi = 0, stop at once
    th0 = np.array([0.5, -0.5, 1.0, -1.0])
    for k in range(30):
        a = ctrl.step(k * DT, x, y, th0, np.zeros(4), np.zeros(4), DT)
        b = shaped.step(k * DT, x, y, th0, np.zeros(4), np.zeros(4), DT)
        np.testing.assert_array_equal(np.ravel(a.heading_ref), np.ravel(b.heading_ref))
    assert bool(ctrl.state.stopped) and not bool(shaped.state.stopped)


def test_shaping_halves_the_turn_rate_and_the_leak_on_the_thesis_config():
    """RPBSC on thesis_sim (U = 0.8, seed 0): with the thesis's step the turns reach
    8.8 rad/s; shaped over 0.6 s at most 5.3 rad/s (1.875 (pi/2) / 0.6 = 4.9 plus the
    tracking error), the largest energy leak the sliding term let through (max of
    V(t) - V(0) + D(t), docs/theory.md) falls, and the run converges at least as fast."""
    res = {}
    for big_t in (0.0, 0.6):
        cfg = load_config(SIM, **{'switching.turn_time': big_t})
        r = simulate(cfg, 'rpbsc', uncertainty=0.8, seed=0, duration=20.0)
        s = r.summaries[0]
        late = r.t > 3.0            # after the first set-point
        res[big_t] = (np.max(np.abs(r.series['w'][late, 0])), s['energy']['max_leak'],
                      s['t_conv'])
        assert s['converged'] and s['stopped']
    for big_t, (w_max, leak, t_conv) in res.items():
        print(f'\nturn_time {big_t:g} s: max |w| after 3 s {w_max:.2f} rad/s, max leak '
              f'{leak:.2f} J, t_conv {t_conv:.2f} s', end='')
    assert res[0.0][0] > 8.0 and res[0.6][0] < 5.5
    assert res[0.6][1] < 0.7 * res[0.0][1]
    assert res[0.6][2] <= res[0.0][2]


# -- the supervisor's pose average, carried forward ------------------------------------------
def _filter_run(predict, noise, seed=0, steps=2400):
    """Four robots on one arc at constant (v, w), measured with independent noise; the
    supervisor's average minus the true pose, after its first second."""
    form = _ring()
    a = noise_allowance(form.lap, 1.0, 1e-3, 1.0, 1.0, DT).pose_filter
    g = Gains(pose_filter=a, pose_predict=predict)
    ctrl = make_controller('apbvc', g, form, np.zeros(4), impl='vector')
    rng = np.random.default_rng(seed)
    v, w = np.full(4, 0.4), np.full(4, 0.5)
    err = []
    for k in range(steps):
        t = k * DT
        th = w * t
        x, y = v / w * np.sin(th), v / w * (1.0 - np.cos(th))
        n = noise * rng.normal(size=(3, 4))
        ctrl._supervised(t, x + n[0], y + n[1], th + n[2], v, w, None, None, None)
        f = ctrl.state.pose_f
        err.append([f[0] - x, f[1] - y, f[2] - th])
    return np.array(err)[240:], a


def test_carried_forward_average_does_not_lag_and_keeps_the_noise_allowance():
    """A robot turning at 0.4 m/s, 0.5 rad/s: the plain 0.25 s average lags its pose by
    about v tau = 0.1 m; carried forward with the twist it is within 1e-5 m of it (Euler
    steps of the arc). With noise sigma its error has the std the allowance assumes,
    sigma sqrt(a / (2 - a)), within 10 % (Monte Carlo, 4 robots x 2160 frames x 2 seeds)."""
    lag, a = _filter_run(False, 0.0)
    fwd, _ = _filter_run(True, 0.0)
    assert np.max(np.hypot(lag[:, 0], lag[:, 1])) > 0.05
    assert np.max(np.hypot(fwd[:, 0], fwd[:, 1])) < 1e-5
    assert np.max(np.abs(fwd[:, 2])) < 1e-12
    want = 1e-3 * np.sqrt(a / (2 - a))
    noisy = np.concatenate([_filter_run(True, 1e-3, seed=s)[0] for s in (1, 2)])
    stds = np.std(noisy, axis=(0, 2))
    print(f'\naverage error std {stds} (allowance assumes {want:.3g}); plain-average lag '
          f'{np.max(np.hypot(lag[:, 0], lag[:, 1])):.3f} m')
    np.testing.assert_allclose(stds, want, rtol=0.1)
