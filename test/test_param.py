"""``pbc-formation param`` against our controller and against a plain rclpy node, spun in
this process on a private context (the command talks to them over DDS like to any node)."""

from __future__ import annotations

import threading
import time

import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
import yaml

from pbc_formation.cli import main
from pbc_formation.nodes.controller import ControllerNode
from pbc_formation.nodes.param import (dump_yaml, ParameterClient, ParamError, parse_value,
                                       value_text)

CONFIG = 'config/thesis_sim.yaml'


@pytest.fixture(scope='module')
def nodes():
    ctx = Context()
    rclpy.init(context=ctx, args=[])
    ctrl = ControllerNode(context=ctx,
                          parameter_overrides=[Parameter('config_file', value=CONFIG)])
    plain = rclpy.create_node('plain_thing', context=ctx)
    plain.declare_parameter('speed', 1.5)
    plain.declare_parameter('label', 'left')
    plain.declare_parameter('ids', [1, 2])
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(ctrl)
    executor.add_node(plain)
    stop = threading.Event()
    deadline = time.monotonic() + 300.0

    def spin():
        while not stop.is_set() and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
    thread = threading.Thread(target=spin, daemon=True)
    thread.start()
    try:
        yield ctrl, plain
    finally:
        stop.set()
        thread.join(timeout=10)
        executor.shutdown()
        ctrl.destroy_node()
        plain.destroy_node()
        rclpy.try_shutdown(context=ctx)


def param(capsys, *args):
    """(status, stdout, stderr) of ``pbc-formation param ARGS`` in this process."""
    try:
        status = main(['param', *map(str, args)])
    except SystemExit as exc:
        status = exc.code
    out = capsys.readouterr()
    return status, out.out, out.err


def refused(capsys, *args, match):
    status, out, err = param(capsys, *args)
    assert status == 2, (out, err)
    assert err.count('\n') == 1 and 'Traceback' not in err, err
    assert match in err, err
    return err


def test_set_gamma_the_controller_uses_it(nodes, capsys):
    ctrl, _ = nodes
    status, out, err = param(capsys, 'set', '/controller', 'time_varying.gamma', '75')
    assert status == 0, err
    assert out == 'set time_varying.gamma = 75.0\n'
    assert ctrl.backend.ctrl.gains.gamma == 75.0       # what the next step computes with
    assert ctrl.get_parameter('time_varying.gamma').value == 75.0


def test_invalid_value_is_refused_with_the_node_reason(nodes, capsys):
    ctrl, _ = nodes
    before = ctrl.backend.ctrl.gains.gamma
    refused(capsys, 'set', '/controller', 'time_varying.gamma', '-1.5',
            match='pbc-formation: error: /controller refused: time_varying.gamma: invalid '
                  'value -1.5')
    assert ctrl.backend.ctrl.gains.gamma == before
    assert ctrl.get_parameter('time_varying.gamma').value == before


def test_load_is_all_or_nothing(nodes, capsys, tmp_path):
    ctrl, _ = nodes
    gamma, b_s = ctrl.backend.ctrl.gains.gamma, ctrl.backend.ctrl.gains.b_s
    bad = tmp_path / 'bad.yaml'
    bad.write_text('/controller:\n  ros__parameters:\n    time_varying:\n      gamma: 11.0\n'
                   '      b_s: -5.0\n')
    refused(capsys, 'load', '/controller', bad, match='/controller refused: time_varying.b_s')
    assert (ctrl.backend.ctrl.gains.gamma, ctrl.backend.ctrl.gains.b_s) == (gamma, b_s)
    good = tmp_path / 'good.yaml'
    good.write_text('/**:\n  ros__parameters:\n    time_varying.gamma: 12.0\n'
                    '    not_a_controller_key: 1\n'
                    '/controller:\n  ros__parameters:\n    time_varying:\n      b_s: 40\n')
    status, out, err = param(capsys, 'load', '/controller', good)
    assert status == 0, err
    assert out.startswith(f'loaded 2 parameters from {good} into /controller'), out
    assert (ctrl.backend.ctrl.gains.gamma, ctrl.backend.ctrl.gains.b_s) == (12.0, 40.0)


def test_dump_loads_back_and_as_params_file(nodes, capsys, tmp_path):
    status, out, err = param(capsys, 'dump', '/controller')
    assert status == 0, err
    doc = yaml.safe_load(out)
    tree = doc['/controller']['ros__parameters']
    assert isinstance(tree['time_varying']['gamma'], float)
    assert tree['config_file'] == CONFIG
    path = tmp_path / 'dump.yaml'
    path.write_text(out)
    status, out2, err = param(capsys, 'load', '/controller', path)
    assert status == 0, err      # read-only structure unchanged: left out, the rest set
    # the file rcl's parser reads for --ros-args --params-file
    ctx = Context()
    rclpy.init(context=ctx, args=['--ros-args', '--params-file', str(path)])
    try:
        probe = rclpy.create_node('controller', context=ctx, start_parameter_services=False,
                                  automatically_declare_parameters_from_overrides=True)
        assert probe.get_parameter('time_varying.gamma').value == \
            tree['time_varying']['gamma']
        probe.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


def test_a_node_that_is_not_ours(nodes, capsys):
    _, plain = nodes
    status, out, err = param(capsys, 'set', 'plain_thing', 'speed', '2')   # int -> double
    assert status == 0, err
    assert out == 'set speed = 2.0\n' and plain.get_parameter('speed').value == 2.0
    refused(capsys, 'get', '/plain_thing', 'sped',
            match="/plain_thing has no parameter 'sped' (did you mean 'speed'?)")
    # the library behind the command: one connection for the rest
    with ParameterClient('/plain_thing', timeout_s=10.0) as client:
        assert {'speed', 'label', 'ids', 'use_sim_time'} <= set(client.names())
        assert client.set({'ids': parse_value('[3, 4, 5]')}) == ['ids']
        assert list(plain.get_parameter('ids').value) == [3, 4, 5]
        assert value_text(client.get('ids')) == '[3, 4, 5]'
        with pytest.raises(ParamError, match='/plain_thing refused:'):
            client.set({'label': parse_value('3.5')})
        assert plain.get_parameter('label').value == 'left'
        doc = yaml.safe_load(dump_yaml(client.node_name, client.get_all()))
    dumped = doc['/plain_thing']['ros__parameters']
    assert {k: dumped[k] for k in ('ids', 'label', 'speed', 'use_sim_time')} == {
        'ids': [3, 4, 5], 'label': 'left', 'speed': 2.0, 'use_sim_time': False}


def test_bad_input_is_one_line_exit_2(nodes, capsys, tmp_path):
    t0 = time.monotonic()
    refused(capsys, 'list', '/no_such_node', '--timeout', '1',
            match='/no_such_node: no such node answering within 1 s')
    assert time.monotonic() - t0 < 10
    refused(capsys, 'set', '/plain_thing', 'speed', '[1, 2', match='VALUE: invalid value')
    refused(capsys, 'get', '/plain_thing', 'x', '--timeout', 'nan',
            match="argument --timeout: --timeout: invalid value 'nan'")
    refused(capsys, 'list', 'bad name!', match='NODE: invalid value')
    broken = tmp_path / 'broken.yaml'
    broken.write_text('/plain_thing: [unclosed\n')
    refused(capsys, 'load', '/plain_thing', broken, match=f'{broken}: invalid YAML')
    refused(capsys, 'load', '/plain_thing', tmp_path / 'missing.yaml', match='cannot read')
    other = tmp_path / 'other.yaml'
    other.write_text('/controller:\n  ros__parameters:\n    x: 1\n')
    refused(capsys, 'load', '/plain_thing', other, match='no section for /plain_thing')
    speed = nodes[1].get_parameter('speed').value
    own = tmp_path / 'own.yaml'
    own.write_text('/plain_thing:\n  ros__parameters:\n    speed: 3.0\n    sped: 1.0\n')
    refused(capsys, 'load', '/plain_thing', own, match="no parameter 'sped'")
    assert nodes[1].get_parameter('speed').value == speed
