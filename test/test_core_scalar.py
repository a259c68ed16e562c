"""The scalar control step (controllers/scalar.py) against the vector one.

Tolerance: outputs (u_s, u_r, g, heading_ref, phi) and the state (theta_hat, RPBSC leak)
agree to 1e-12 relative with an absolute floor of 1e-12 (units of each quantity) at every
step; the discrete state (sigma, switches, stopped, t_stop, ref_heading, ref_t0,
t_last_switch) is identical. Over whole simulated runs t_conv and switches are identical.
"""

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pbc_formation.core.config import load_config
from pbc_formation.core.controllers import Gains, make_controller
from pbc_formation.core.controllers.scalar import SCALAR_SCHEMES
from pbc_formation.core.formation import Formation, edges_for, laplacian, shape_offsets
from pbc_formation.core.scenario import simulate_batch

REL = 1e-12
ABS = 1e-12
DISCRETE = ('sigma', 'switches', 'stopped', 't_stop', 'ref_heading', 'ref_t0',
            't_last_switch', 'pose_f_t', 'turn_to', 'turn_t0')


def _close(a, b, what):
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    assert a.shape == b.shape, what
    np.testing.assert_allclose(b, a, rtol=REL, atol=ABS, err_msg=what)


def _formation(n, graph):
    shape = 'polygon' if n > 2 else 'line'
    return Formation(laplacian(n, edges_for(graph, n)), *shape_offsets(shape, n, 1.0))


def _pair(scheme, gains, form, theta_hat, mass_hat, batch, inertia_hat=None):
    vec = make_controller(scheme, gains, form, theta_hat, batch, mass_hat=mass_hat,
                          impl='vector', inertia_hat=inertia_hat)
    sca = make_controller(scheme, gains, form, theta_hat, batch, mass_hat=mass_hat,
                          inertia_hat=inertia_hat)
    assert type(sca) is SCALAR_SCHEMES[scheme]
    assert isinstance(sca, type(vec)) and sca.scheme == vec.scheme
    return vec, sca


def _compare_states(vec, sca):
    a, b = vec.state, sca.state
    _close(a.theta_hat, b.theta_hat, 'theta_hat')
    for name in DISCRETE:
        x, y = getattr(a, name), getattr(b, name)
        assert np.shape(x) == np.shape(y), name
        np.testing.assert_array_equal(x, y, err_msg=name)
    _close(a.pose_f, np.reshape(b.pose_f, np.shape(a.pose_f)), 'pose_f')
    _close(a.turn_from, np.reshape(b.turn_from, np.shape(a.turn_from)), 'turn_from')
    if 'leak' in a.extra:
        _close(a.extra['leak'], np.reshape(b.extra['leak'], np.shape(a.extra['leak'])),
               'leak')


gains_st = st.fixed_dictionaries({
    'k_s': st.floats(1.0, 800.0), 'b_s': st.floats(1.0, 300.0), 'k_p': st.floats(0.1, 60.0),
    'k_d': st.floats(0.1, 10.0), 'gamma': st.floats(0.1, 50.0),
    'omega_o': st.floats(-3.0, 3.0), 'heading0': st.floats(-3.0, 3.0),
    'eta': st.floats(0.0, 20.0), 'rho': st.floats(0.0, 5.0),
    'eps_r': st.floats(1e-6, 1e-1), 'eps_s': st.floats(1e-6, 1e-1),
    'rate_tol': st.floats(1e-3, 0.5), 'heading_tol': st.floats(1e-3, 0.5),
    'delta_m': st.floats(1e-3, 1.0), 'eps_v': st.floats(1e-3, 1.0),
    'min_dwell': st.sampled_from([0.0, 0.01, 0.5]),
    'restart_ratio': st.sampled_from([0.0, 2.0, 100.0]),
    'final_heading': st.sampled_from([float('nan'), 0.3]),
    'sliding': st.sampled_from(['equivalent', 'implicit', 'sgn']),
    'leak_norm': st.sampled_from(['robot', 'stacked']),
    'predict': st.booleans(),
    'headings': st.sampled_from([(0.0, np.pi / 2), (0.0, np.pi / 4, -1.0)]),
    # the supervisor on averaged poses (declared mocap noise, core/noise.py)
    'pose_filter': st.sampled_from([1.0, 0.0165, 0.3]),
    'phi_bias': st.sampled_from([0.0, 1e-6, -1e-6]),
    # carried forward with the twist between steps (velocities not from the poses)
    'pose_predict': st.booleans(),
    # shaped set-points: transitions shorter and longer than the sequence (0.17 s)
    'turn_time': st.sampled_from([0.0, 0.02, 0.1, 0.6]),
})


def _run_sequence(scheme, g, n, graph, batch, with_mass, seed, steps=40):
    """Vector and scalar controllers fed the same random sequence, compared every step.

    The sequence alternates near-formation-at-rest phases (the practical stop latches) and
    jumps away (restart); position, speed and rate scales are log-uniform over many
    decades, so phi, ||v|| and |w| land on both sides of every threshold (stop, restart,
    supervisor, signum boundary, sliding clip)."""
    rng = np.random.default_rng(seed)
    form = _formation(n, graph)
    theta_hat = rng.uniform(-1.0, 2.0, batch + (n,))
    mass_hat = rng.uniform(0.5, 7.0, batch + (n,)) if with_mass else None
    inertia_hat = rng.uniform(0.01, 0.5, batch + (n,)) if with_mass else None
    vec, sca = _pair(scheme, g, form, theta_hat, mass_hat, batch, inertia_hat)
    dt = 1.0 / 240.0
    for k in range(steps):
        phase = (k // 10) % 3
        scale = (1e-4, 0.5, 1e-3)[phase] if k % 3 == 0 else 10.0 ** rng.uniform(-5, 0)
        x = form.ox + scale * rng.normal(size=batch + (n,))
        y = form.oy + scale * rng.normal(size=batch + (n,))
        th = rng.uniform(-4.0, 4.0, batch + (n,)) * (phase == 1)
        v = rng.normal(size=batch + (n,)) * 10.0 ** rng.uniform(-5, 0)
        w = rng.normal(size=batch + (n,)) * 10.0 ** rng.uniform(-4, 0.5)
        t = k * dt
        a = vec.step(t, x, y, th, v, w, dt)
        b = sca.step(t, x, y, th, v, w, dt)
        for name in ('u_s', 'u_r', 'g', 'heading_ref', 'phi'):
            _close(getattr(a, name), getattr(b, name), f'{name} at step {k}')
        _compare_states(vec, sca)


@settings(max_examples=60, deadline=None)
@given(scheme=st.sampled_from(sorted(SCALAR_SCHEMES)), gains=gains_st,
       n=st.integers(2, 7), graph=st.sampled_from(['ring', 'complete', 'path']),
       batch=st.sampled_from([(), (1,)]), with_mass=st.booleans(),
       seed=st.integers(0, 2**32 - 1))
def test_scalar_step_equals_vector_step(scheme, gains, n, graph, batch, with_mass, seed):
    """Random gains, fleets and state sequences."""
    g = Gains(**gains).replace(phi_stop=1e-3, stop_speed=0.05)
    _run_sequence(scheme, g, n, graph, batch, with_mass, seed)


@pytest.mark.parametrize('scheme', sorted(SCALAR_SCHEMES))
@pytest.mark.parametrize('sliding', ['equivalent', 'implicit', 'sgn'])
@pytest.mark.parametrize('leak_norm', ['robot', 'stacked'])
def test_every_mode_on_thesis_like_gains(scheme, sliding, leak_norm):
    """Every scheme x sliding mode x leak norm, with and without ZOH prediction."""
    for predict, turn_time in ((True, 0.0), (False, 0.0), (True, 0.05)):
        g = Gains(sliding=sliding, leak_norm=leak_norm, predict=predict, eta=10.0,
                  min_dwell=0.0, delta_m=0.5, eps_v=0.5, heading_tol=4.0, rate_tol=0.05,
                  restart_ratio=3.0, phi_stop=1e-3, stop_speed=0.05, turn_time=turn_time)
        for seed in range(2):
            _run_sequence(scheme, g, 4, 'ring', (), True, seed, steps=60)


def test_sequences_reach_stops_restarts_and_switches():
    """The sequences of the property test do exercise the discrete logic."""
    seen = {'stop': 0, 'restart': 0, 'switch': 0}
    form = _formation(4, 'ring')
    for scheme in ('apbvc', 'pbsc'):
        g = Gains(min_dwell=0.0, delta_m=1.0, eps_v=1.0, heading_tol=10.0, rate_tol=10.0,
                  restart_ratio=2.0, phi_stop=1e-3, stop_speed=0.05)
        vec, sca = _pair(scheme, g, form, np.ones(4), None, ())
        rng = np.random.default_rng(3)
        for k in range(60):
            scale = (1e-4, 0.5, 1e-3)[(k // 10) % 3]
            args = [form.ox + scale * rng.normal(size=4), form.oy + scale * rng.normal(
                size=4), np.zeros(4), scale * rng.normal(size=4), scale * rng.normal(size=4)]
            before = (bool(sca.state.stopped), int(sca.state.switches))
            vec.step(k / 240, *args, 1 / 240)
            sca.step(k / 240, *args, 1 / 240)
            _compare_states(vec, sca)
            seen['stop'] += (not before[0]) and bool(sca.state.stopped)
            seen['restart'] += before[0] and not bool(sca.state.stopped)
            seen['switch'] += int(sca.state.switches) - before[1]
    assert all(v > 0 for v in seen.values()), seen


def test_state_set_between_steps_is_used():
    """The scalar step reads the state each time (nodes and tests may set it)."""
    form = _formation(4, 'ring')
    vec, sca = _pair('apbvc', Gains(), form, np.ones(4), None, ())
    for c in (vec, sca):
        c.state.theta_hat = np.full(4, 0.3)
        c.state.ref_heading = np.array(1.0)
    args = [np.arange(4.0), np.ones(4), np.zeros(4), np.full(4, 0.2), np.full(4, 0.1)]
    _close(vec.step(0.1, *args, 0.01).u_s, sca.step(0.1, *args, 0.01).u_s, 'u_s')
    _compare_states(vec, sca)


def test_auto_selection():
    form = _formation(4, 'ring')
    assert make_controller('rpbsc', Gains(), form, np.ones(4)).impl == 'scalar'
    assert make_controller('rpbsc', Gains(), form, np.ones((1, 4)), (1,)).impl == 'scalar'
    assert make_controller('rpbsc', Gains(), form, np.ones((2, 4)), (2,)).impl == 'vector'
    assert make_controller('rpbsc', Gains(), form, np.ones(4), impl='vector').impl == 'vector'
    big = _formation(40, 'ring')
    assert make_controller('pbvc', Gains(), big, np.ones(40)).impl == 'vector'
    from pbc_formation.core.errors import ConfigError
    with pytest.raises(ConfigError):
        make_controller('pbvc', Gains(), form, np.ones((2, 4)), (2,), impl='scalar')
    with pytest.raises(ConfigError):
        make_controller('pbvc', Gains(), form, np.ones(4), impl='fast')


SIM = Path(__file__).resolve().parents[1] / 'config'


@pytest.mark.parametrize('scheme, duration', [('apbvc', 12.5), ('rpbsc', 14.5), ('pbvc', 3.0),
                                              ('pbsc', 6.0)])
def test_whole_runs_float_loop_equals_array_loop(scheme, duration):
    """simulate() of one scenario takes the scalar controller and the loop's float audit;
    the vector controller and the array audit (impl='vector') give the same run: t_conv,
    t_stop, switches identical, the phi, V, residual, theta_hat, u_s, x and error series to
    1e-9 relative (atol 1e-12), sigma and stopped series identical. APBVC and RPBSC
    converge and stop within the run, PBSC and RPBSC switch."""
    cfg = load_config(SIM / 'thesis_sim.yaml', initial_box=0.3)
    a = simulate_batch(cfg, scheme, [0.8], [3], duration)
    b = simulate_batch(cfg, scheme, [0.8], [3], duration, impl='vector')
    sa, sb = a.summaries[0], b.summaries[0]
    for key in ('t_conv', 't_stop', 'switches', 'stopped', 'converged', 'diverged'):
        assert sa[key] == sb[key], key
    for key in ('phi', 'V', 'residual', 'theta_hat', 'u_s', 'x', 'error'):
        np.testing.assert_allclose(a.series[key], b.series[key], rtol=1e-9, atol=1e-12,
                                   err_msg=key)
    np.testing.assert_array_equal(a.series['sigma'], b.series['sigma'])
    np.testing.assert_array_equal(a.series['stopped'], b.series['stopped'])
    if scheme in ('apbvc', 'rpbsc'):
        assert sa['converged'] and sa['stopped']
    if scheme in ('pbsc', 'rpbsc'):
        assert sa['switches'] > 0


@pytest.mark.parametrize('name', ['thesis_experiment.yaml', 'thesis_experiment_velocity.yaml'])
def test_whole_run_with_noise_and_differentiation(name):
    """Mocap noise and velocity differentiation (the experiment config; the plain pose
    average) or measured velocities (the velocity-base config: the average carried forward
    with the twist) go through the same random draws in both loops."""
    cfg = load_config(SIM / name)
    assert cfg.values['mocap.position_noise'] > 0
    a = simulate_batch(cfg, 'rpbsc', [0.8], [1], 4.0)
    b = simulate_batch(cfg, 'rpbsc', [0.8], [1], 4.0, impl='vector')
    np.testing.assert_allclose(a.series['phi'], b.series['phi'], rtol=1e-9, atol=1e-12)
    assert a.summaries[0]['switches'] == b.summaries[0]['switches']
