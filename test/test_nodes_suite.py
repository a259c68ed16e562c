"""The node suite over real DDS, in process (acceptance 1 and 2 of issue 3).

Each test has its own rclpy Context; the nodes and the executor are bound to it; waiting is
done with spin_once in deadline loops. ROS_DOMAIN_ID and the localhost discovery range come
from conftest.py / make test.
"""

from pathlib import Path
import time

import numpy as np
import pytest
import rclpy
from rcl_interfaces.srv import GetParameters, SetParameters
from rclpy.parameter import Parameter

from pbc_formation.core.config import load_config
from pbc_formation.core.scenario import simulate
from pbc_formation.nodes.bringup import Suite, run_suite

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / 'config' / 'thesis_sim.yaml'
EXP = ROOT / 'config' / 'thesis_experiment.yaml'   # mocap noise, differentiation, saturation


def _reference(scheme, duration, seed=0, config=SIM):
    return simulate(load_config(config, scheme=scheme, seed=seed, duration=duration))


@pytest.mark.parametrize('config,scheme,duration', [(SIM, 'apbvc', 13.0), (SIM, 'rpbsc', 13.5),
                                                    (EXP, 'rpbsc', 25.0)],
                         ids=['thesis_sim-apbvc', 'thesis_sim-rpbsc', 'thesis_experiment-rpbsc'])
def test_scheme_converges_through_the_nodes_and_agrees_with_simulate(ctx, config, scheme,
                                                                     duration):
    summary, (t, phi) = run_suite(config, context=ctx, scheme=scheme, duration=duration)
    ref = _reference(scheme, duration, config=config)
    r = ref.summaries[0]
    assert r['converged'], 'the headless reference must converge for this seed/duration'
    assert summary['converged'], summary
    assert abs(summary['t_conv'] - r['t_conv']) <= 0.02 * r['t_conv']
    assert summary['lockstep_timeouts'] == 0
    assert summary['rejected_inputs'] == 0 and summary['stale_inputs'] == 0
    # one control step per frame (the last frame may still be in flight at the end)
    assert len(phi) - 1 <= summary['controller_steps'] <= len(phi)
    ref_phi = ref.series['phi'][:, 0]
    assert phi.shape == ref_phi.shape
    # the same loop as simulate(): the phi series agree closely until convergence
    k = int(np.argmax(ref_phi <= r['phi_stop']))
    np.testing.assert_allclose(phi[:k], ref_phi[:k], rtol=1e-3, atol=1e-6)
    assert summary['switches'] == r['switches']
    assert summary['energy']['V0'] == pytest.approx(r['energy']['V0'], rel=1e-9)


def test_lockstep_is_deterministic(ctx):
    # the second run on the classic single-threaded executor: same result
    first, (_, phi1) = run_suite(SIM, context=ctx, scheme='rpbsc', seed=3, duration=2.0)
    second, (_, phi2) = run_suite(SIM, context=ctx, scheme='rpbsc', seed=3, duration=2.0,
                                  executor='single')
    assert phi1.shape == phi2.shape == (481,)
    assert np.array_equal(phi1, phi2)
    assert first['theta_hat_final'] == second['theta_hat_final']


def _call(suite, client_node, srv_type, name, request, timeout=10.0):
    client = client_node.create_client(srv_type, name)
    deadline = time.monotonic() + timeout
    while not client.service_is_ready():
        assert time.monotonic() < deadline, f'{name} not available'
        suite.executor.spin_once(timeout_sec=0.05)
    future = client.call_async(request)
    while not future.done():
        assert time.monotonic() < deadline, f'{name}: no response'
        suite.executor.spin_once(timeout_sec=0.05)
    return future.result()


def _set(suite, client_node, name, value, node='/controller'):
    req = SetParameters.Request()
    req.parameters = [Parameter(name, value=value).to_parameter_msg()]
    res = _call(suite, client_node, SetParameters, f'{node}/set_parameters', req)
    return res.results[0]


def test_gain_change_through_the_parameter_service(ctx):
    duration = 2.0
    suite = Suite(SIM, ctx, overrides={'scheme': 'apbvc', 'duration': duration})
    client_node = rclpy.create_node('param_client', context=ctx)
    suite.executor.add_node(client_node)
    try:
        sim, ctrl = suite.simulator, suite.controller
        # out of range: rejected with a reason, nothing changes
        before = ctrl.backend.ctrl.gains
        bad = _set(suite, client_node, 'time_varying.k_s', -5.0)
        assert not bad.successful
        assert 'time_varying.k_s' in bad.reason and '-5.0' in bad.reason
        bad_type = _set(suite, client_node, 'time_varying.b_s', 'fast')
        assert not bad_type.successful
        ro = _set(suite, client_node, 'robots', ['a', 'b'])
        assert not ro.successful and 'read-only' in ro.reason.lower()
        assert ctrl.backend.ctrl.gains == before
        # the simulator applies its live parameters and refuses start-only ones
        assert not _set(suite, client_node, 'seed', 7, node='/simulator').successful
        assert _set(suite, client_node, 'cmd_timeout', 0.1, node='/simulator').successful
        assert sim.values['cmd_timeout'] == 0.1
        suite.start()
        deadline = time.monotonic() + 30.0
        while sim.backend.k < 120:
            assert time.monotonic() < deadline
            suite.executor.spin_once(timeout_sec=0.05)
        ok = _set(suite, client_node, 'time_varying.b_s', 100.0)
        assert ok.successful, ok.reason
        k_change = sim.backend.k
        assert ctrl.backend.ctrl.gains.b_s == 100.0
        get = GetParameters.Request(names=['time_varying.b_s'])
        got = _call(suite, client_node, GetParameters, '/controller/get_parameters', get)
        assert got.values[0].double_value == 100.0
        while not sim.done.done():
            assert time.monotonic() < deadline
            suite.executor.spin_once(timeout_sec=0.05)
        _, phi = suite.phi_series()
    finally:
        suite.executor.remove_node(client_node)
        client_node.destroy_node()
        suite.close()
    ref = _reference('apbvc', duration)
    ref_phi = ref.series['phi'][:, 0]
    # identical to the unchanged run before the change, different after it
    np.testing.assert_allclose(phi[:120], ref_phi[:120], rtol=1e-6)
    assert k_change < len(phi) - 100                       # the change came mid-run
    assert abs(phi[-1] - ref_phi[-1]) > 1e-3 * ref_phi[-1]
