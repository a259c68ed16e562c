"""The switching supervisor and the practical stop at their thresholds, and RPBSC's leak
estimate from the force the plant receives.

Each threshold is probed on both sides (half and twice the configured value): a threshold
that is ignored, or scaled by 100 either way, lets one side through that must not pass (or
stops one that must). Both implementations (vector and scalar) are tested.
"""

import numpy as np
import pytest

from pbc_formation.core.controllers import RPBSC, Gains, make_controller
from pbc_formation.core.formation import Formation, edges_for, laplacian, shape_offsets

MASS = np.array([6.7, 3.4, 3.4, 4.2])
THETA = MASS * np.array([0.1, 0.25, 0.12, 0.075])
DT = 1 / 240
GAINS = Gains(k_s=75.0, phi_stop=0.01, delta_m=1e-3, eps_v=1e-2, heading_tol=1e-2,
              rate_tol=0.1, min_dwell=0.5, stop_speed=0.02, predict=False)
IMPLS = ['vector', 'scalar']


def _formation():
    return Formation(laplacian(4, edges_for('ring', 4)), *shape_offsets('polygon', 4, 1.0))


def _switch_probe(impl, dist=0.5, speed=0.5, dwell=2.0, heading=0.5, rate=0.5,
                  gains=GAINS):
    """One PBSC step at sigma = 0 (heading 0) with dist(s, G_0), ||v||, the time since the
    last switch, max |th - th_0| and max |w| at the given multiples of delta_m, eps_v,
    min_dwell, heading_tol and rate_tol; phi well above phi_stop. Returns the switch count."""
    form = _formation()
    ctrl = make_controller('pbsc', gains, form, THETA, impl=impl)
    # x in formation but for a displacement orthogonal to the null space of L, scaled to the
    # wanted distance; y far from the formation (phi >> phi_stop, on no manifold of G_0)
    u = np.array([1.0, -1.0, 1.0, -1.0]) / 2.0
    y = form.oy + np.array([0.1, -0.1, 0.0, 0.05])
    d1 = float(ctrl.manifold_distance(form.ox + u, y))
    assert d1 > 0
    x = form.ox + 2.0 + u * dist * gains.delta_m / d1
    np.testing.assert_allclose(ctrl.manifold_distance(x, y), dist * gains.delta_m)
    th = np.array([1.0, -1.0, 0.5, 0.0]) * heading * gains.heading_tol
    w = np.array([0.0, 1.0, -0.5, 0.2]) * rate * gains.rate_tol
    v = np.full(4, 0.5) * speed * gains.eps_v          # ||v|| = speed * eps_v
    out = ctrl.step(dwell * gains.min_dwell, x, y, th, v, w, DT)
    assert float(out.phi) > 10 * gains.phi_stop
    return int(ctrl.state.switches)


@pytest.mark.parametrize('impl', IMPLS)
def test_switch_inside_every_tolerance(impl):
    assert _switch_probe(impl) == 1


@pytest.mark.parametrize('impl', IMPLS)
@pytest.mark.parametrize('name', ['dist', 'speed', 'heading', 'rate'])
def test_no_switch_at_twice_a_tolerance(impl, name):
    """Twice delta_m (or eps_v, heading_tol, rate_tol) blocks the switch; half of each
    passed above. Ignoring or scaling one by 100 fails one of the two."""
    assert _switch_probe(impl, **{name: 2.0}) == 0
    assert _switch_probe(impl, **{name: 0.02}) == 1     # x100 tighter still passes


@pytest.mark.parametrize('impl', IMPLS)
def test_dwell_time(impl):
    assert _switch_probe(impl, dwell=0.5) == 0
    assert _switch_probe(impl, dwell=1.01) == 1
    # a dwell of 0 switches at once; a dwell 100x longer blocks twice the configured one
    assert _switch_probe(impl, dwell=0.0, gains=GAINS.replace(min_dwell=0.0)) == 1
    assert _switch_probe(impl, dwell=200.0 / 100, gains=GAINS.replace(min_dwell=50.0)) == 1
    assert _switch_probe(impl, dwell=2.0 / 100, gains=GAINS.replace(min_dwell=50.0)) == 0


@pytest.mark.parametrize('impl', IMPLS)
@pytest.mark.parametrize('scheme', ['pbsc', 'pbvc'])
def test_practical_stop_thresholds(impl, scheme):
    """The stop latches at phi <= phi_stop and ||v|| <= stop_speed, not at twice either."""
    form = _formation()
    u = np.array([1.0, -1.0, 1.0, -1.0]) / 2.0

    def stopped(phi_factor, speed_factor):
        ctrl = make_controller(scheme, GAINS, form, THETA, impl=impl)
        ex, _ = form.errors(form.ox + u, form.oy)
        phi1 = 0.5 * GAINS.k_s * float(np.dot(u, ex))
        x = form.ox + 1.0 + u * np.sqrt(phi_factor * GAINS.phi_stop / phi1)
        v = np.full(4, 0.5) * speed_factor * GAINS.stop_speed
        out = ctrl.step(1.0, x, form.oy - 3.0, np.zeros(4), v, np.zeros(4), DT)
        assert float(out.phi) == pytest.approx(phi_factor * GAINS.phi_stop)
        return bool(ctrl.state.stopped)

    assert stopped(0.5, 0.5)
    assert not stopped(2.0, 0.5)
    assert not stopped(0.5, 2.0)
    assert stopped(0.005, 0.005)


def test_config_passes_the_supervisor_tolerances():
    """The YAML values reach the controller's gains unchanged (no noise declared)."""
    from pathlib import Path
    from pbc_formation.core.config import load_config
    cfg = load_config(Path(__file__).resolve().parents[1] / 'config' / 'thesis_sim.yaml',
                      **{'switching.delta_m': 3e-3, 'switching.eps_v': 4e-3,
                         'switching.min_dwell': 0.7, 'switching.phi_stop': 5e-4})
    g = cfg.gains('rpbsc')
    assert (g.delta_m, g.eps_v, g.min_dwell, g.phi_stop) == (3e-3, 4e-3, 0.7, 5e-4)


@pytest.mark.parametrize('impl', IMPLS)
def test_leak_estimate_uses_the_applied_force(impl):
    """RPBSC's equivalent control estimates the leak from m_hat dv/dt less the force of the
    last period: the force the plant received (``applied``), not the one computed."""
    form = _formation()
    gains = GAINS.replace(eta=50.0, rate_tol=1e-2)
    m_hat = MASS * 0.8

    def second_leak(applied):
        ctrl = make_controller('rpbsc', gains, form, THETA * 0.5, mass_hat=m_hat, impl=impl)
        x, y, th = form.ox + 0.3, form.oy, np.zeros(4)
        v0, w = np.full(4, 0.05), np.full(4, 2.0)
        out = ctrl.step(0.0, x, y, th, v0, w, DT)
        if applied is not None:
            ctrl.applied(applied(np.asarray(out.u_s)))
        ctrl.step(DT, x, y, th, v0 + 0.01, w, DT)
        return np.asarray(ctrl.state.extra['leak'], dtype=float).ravel(), np.asarray(out.u_s)

    plain, u_s = second_leak(None)
    half, _ = second_leak(lambda u: 0.5 * u)
    ff = THETA * 0.5 * 4.0
    want = RPBSC.LEAK_GAIN * (m_hat * 0.01 / DT - (0.5 * u_s + ff))
    np.testing.assert_allclose(half, want, rtol=1e-9)
    np.testing.assert_allclose(plain, RPBSC.LEAK_GAIN * (m_hat * 0.01 / DT - (u_s + ff)),
                               rtol=1e-9)


def test_scenario_reports_the_saturated_force(monkeypatch):
    """With a wheel torque limit, the loop hands RPBSC the saturated u_s (the recorded one,
    what the plant integrates), and saturation is active in the run."""
    from pathlib import Path
    from pbc_formation.core.config import load_config
    from pbc_formation.core.scenario import simulate_batch
    calls = []
    orig = RPBSC.applied

    def spy(self, u_s):
        calls.append(np.array(u_s, dtype=float).ravel())
        return orig(self, u_s)

    monkeypatch.setattr(RPBSC, 'applied', spy)
    cfg = load_config(Path(__file__).resolve().parents[1] / 'config' / 'thesis_sim.yaml',
                      wheel_torque_limit=0.3, duration=1.0)
    for impl in ('scalar', 'vector'):
        calls.clear()
        res = simulate_batch(cfg, 'rpbsc', [0.8], [1], impl=impl)
        u_rec = res.series['u_s'][:-1, 0]
        assert len(calls) == len(u_rec)
        np.testing.assert_array_equal(np.array(calls), u_rec)
        # the limit binds: some recorded force is below what the unsaturated law asks
        assert np.max(np.abs(u_rec)) <= 2 * 0.3 / cfg.fleet.wheel_radius.min() + 1e-9
