"""The malformed-configuration corpus (test/bad_input_cases.py) through the CLI process and
through the parameter services of running nodes (issue 6, bad input).

The file loader and the in-process CLI take the corpus in test/test_core_config.py. Here:
the ``pbc-formation`` process itself (exit status 2, one line, no traceback) and every
corpus change that a ROS parameter can express, set over DDS from a second node with
rclpy's AsyncParameterClient (what ``ros2 param set`` does) on the controller, the
simulator and a driver: each is refused with the parameter's name, its value and what is
allowed (or read-only, or not a parameter of that node); the node keeps its values (read
back through the service) and its behaviour state (gains in the controller backend, the
simulator's noise and timeouts, the driver's motor model).
"""

import math
import subprocess
import sys
import time
from pathlib import Path

import pytest
import rclpy
import yaml
from rclpy.parameter import Parameter, parameter_value_to_python
from rclpy.parameter_client import AsyncParameterClient

from pbc_formation.cli import main
from pbc_formation.nodes.bringup import Suite

from bad_input_cases import BAD_FILES, RUNTIME_CASES, apply_change

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / 'config' / 'thesis_sim.yaml'


def _bad_file(tmp_path, change):
    params = apply_change(yaml.safe_load(SIM.read_text())['/**']['ros__parameters'], change)
    path = tmp_path / 'bad.yaml'
    path.write_text(yaml.safe_dump({'/**': {'ros__parameters': params}}))
    return path


def test_corpus_size():
    assert len(BAD_FILES) >= 30 and len(RUNTIME_CASES) >= 30


@pytest.mark.parametrize('command', ['simulate', 'run'])
def test_console_process_one_line_exit_2(tmp_path, command):
    path = _bad_file(tmp_path, {'time_varying': {'k_s': -500.0}})
    proc = subprocess.run([sys.executable, '-m', 'pbc_formation.cli', command, '--config',
                           str(path)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr == ('pbc-formation: error: time_varying.k_s: invalid value -500.0; '
                           'allowed: a number in (0, inf] [N/m]\n')


@pytest.mark.parametrize('flags', [['--scheme', 'lqr'], ['--uncertainty', 'nan'],
                                   ['--seed', '-3'], ['--duration', 'inf'],
                                   ['--executor', 'fast'], ['--bogus']])
def test_run_flags_rejected(flags, capsys):
    with pytest.raises(SystemExit) as info:
        main(['run', '--config', str(SIM), *flags])
    assert info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and 'Traceback' not in err
    assert err.startswith('pbc-formation') and ': error: ' in err and flags[-1] in err


def _value_text(value) -> str:
    """How the value appears in a ConfigError reason (repr of the plain value)."""
    return repr(value)


class Services:
    """The suite's nodes in ``ctx`` (not started) and a second node with parameter clients."""

    def __init__(self, ctx):
        self.suite = Suite(SIM, ctx)
        self.client_node = rclpy.create_node('param_client', context=ctx)
        self.suite.executor.add_node(self.client_node)
        self.nodes = {'controller': self.suite.controller, 'simulator': self.suite.simulator,
                      'driver': self.suite.drivers[0]}
        self.clients = {k: AsyncParameterClient(self.client_node, n.get_fully_qualified_name())
                        for k, n in self.nodes.items()}
        deadline = time.monotonic() + 20.0
        while not all(c.services_are_ready() for c in self.clients.values()):
            assert time.monotonic() < deadline, 'parameter services not available'
            self.suite.executor.spin_once(timeout_sec=0.05)

    def wait(self, future, timeout=10.0):
        deadline = time.monotonic() + timeout
        while not future.done():
            assert time.monotonic() < deadline, 'no response from the parameter service'
            self.suite.executor.spin_once(timeout_sec=0.01)
        return future.result()

    def set(self, node, name, value):
        prm = Parameter(name, value=value)
        return self.wait(self.clients[node].set_parameters([prm])).results[0]

    def get(self, node, names):
        values = self.wait(self.clients[node].get_parameters(list(names))).values
        return [parameter_value_to_python(v) for v in values]

    def close(self):
        self.suite.executor.remove_node(self.client_node)
        self.client_node.destroy_node()
        self.suite.close()


def _plain(value):
    return list(value) if hasattr(value, '__len__') and not isinstance(value, str) else value


def _state(node):
    """What the node does with its parameters (compared before and after a refusal)."""
    kind = type(node).__name__
    if kind == 'ControllerNode':
        be = node.backend
        return (dict(node.values), be.ctrl.gains, be.scheme, be.differentiate, node.cfg,
                node.limits.__dict__.copy(), node.assembler.tolerance_ns)
    if kind == 'SimulatorNode':
        return dict(node.values), node.backend.sensor.noise_std, node.cfg
    m = node.model
    return (dict(node.values), m.gear_ratio, m.torque_constant, m.current_limit,
            m.torque_limit, m.wheel_limit)


def _same(a, b) -> bool:
    # NaN-free states: plain equality; dicts of lists compare element-wise
    return a == b


def test_parameter_services_reject_the_corpus(ctx):
    svc = Services(ctx)
    try:
        names = {k: n.list_parameters([], 0).names for k, n in svc.nodes.items()}
        before = {k: svc.get(k, names[k]) for k in svc.nodes}
        states = {k: _state(n) for k, n in svc.nodes.items()}
        refused = 0
        for name, value in RUNTIME_CASES:
            for node in svc.nodes:
                res = svc.set(node, name, value)
                assert not res.successful, (node, name, value)
                reason = res.reason
                assert reason.startswith(f'{name}: invalid value '), (node, reason)
                assert _value_text(value) in reason, (node, reason)
                assert '; allowed: ' in reason, (node, reason)
                if name in names[node] and svc.nodes[node].describe_parameter(name).read_only:
                    assert 'read-only' in reason, (node, reason)
                if name not in names[node]:
                    assert 'a parameter of node' in reason, (node, reason)
                assert 'np.' not in reason and 'e+09' not in reason, reason
                refused += 1
        assert refused == 3 * len(RUNTIME_CASES)
        # nothing changed: the values read back through the service, the behaviour state
        for k in svc.nodes:
            after = svc.get(k, names[k])
            for n, a, b in zip(names[k], before[k], after):
                a, b = _plain(a), _plain(b)
                assert a == b or (isinstance(a, float) and math.isnan(a) and math.isnan(b)), \
                    (k, n, a, b)
            assert _same(_state(svc.nodes[k]), states[k]), k
        res = svc.set('driver', 'robot', 'wmr3')           # node-specific structure too
        assert not res.successful and res.reason.startswith("robot: invalid value 'wmr3'; ")
        assert "read-only" in res.reason and "current value 'wmr1'" in res.reason
        # the refusals are not blanket: a valid change is applied (an integer for a float
        # parameter is converted, as in files), and visible through the service
        ctrl = svc.nodes['controller']
        ok = svc.set('controller', 'time_varying.b_s', 120)
        assert ok.successful, ok.reason
        assert ctrl.backend.ctrl.gains.b_s == 120.0
        assert svc.get('controller', ['time_varying.b_s']) == [120.0]
        ok = svc.set('controller', 'input.frame_id', 'map')
        assert ok.successful and ctrl.limits.frame_id == ctrl._c_array.limits.frame_id == 'map'
        ok = svc.set('driver', 'driver.current_limit', 2.0)
        assert ok.successful and svc.nodes['driver'].model.current_limit == 2.0
        ok = svc.set('simulator', 'cmd_timeout', 0.2)
        assert ok.successful and svc.nodes['simulator'].values['cmd_timeout'] == 0.2
        # a cross-parameter rule names what was set, then the rule
        res = svc.set('controller', 'switching.headings', [1.0, 1.0])
        assert not res.successful
        assert res.reason.startswith('switching.headings: invalid value [1.0, 1.0]')
        res = svc.set('controller', 'estimated_mass', [1.0, 2.0])
        assert not res.successful and res.reason.startswith('estimated_mass: invalid value')
    finally:
        svc.close()
