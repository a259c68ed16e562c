"""The Foxglove server (``run --foxglove``, ``bridge``) against Foxglove's own npm client.

One lock-step suite runs in a child process with ``--foxglove 127.0.0.1:0``, and a ``bridge``
in another process serves the same suite over DDS; the client
(test/foxglove_js/client.js: ``@foxglove/ws-protocol`` with ``ws``, offering both
subprotocols; ``@foxglove/rosmsg2-serialization`` to decode) connects to each, checks the
advertisements, decodes messages, lists parameters, sets a valid and an invalid gain. The npm
packages install once into a cache folder outside the checkout
(:mod:`benchmarks.foxglove_client`); without node/npm the tests fail.
Everything on loopback; every wait is bounded.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
import re
import signal
import socket
import subprocess
import sys
import time

import pytest

from benchmarks.foxglove_client import npm_modules, run_client

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / 'config' / 'thesis_sim.yaml'
EXE = [sys.executable, '-m', 'pbc_formation.cli']
ROBOTS = ('wmr1', 'wmr2', 'wmr3', 'wmr4')           # config/thesis_sim.yaml
# what the lock-step one-process run publishes (fleet torque and wheel-speed topics)
EXPECTED = sorted(
    ['/mocap/poses', '/clock', '/sim/energy', '/formation/wheel_torques',
     '/formation/wheel_states', '/formation/energy', '/formation/theta_hat',
     '/formation/diagnostics', '/formation/markers'] +
    [f'/{r}/{t}' for r in ROBOTS for t in ('pose', 'odom', 'wheel_cmd', 'driver_status')])
DECODE = ['/mocap/poses', '/formation/energy', '/formation/markers',
          '/formation/wheel_torques']
GAMMA = '/controller.time_varying.gamma'
LINE = re.compile(r'^foxglove: serving ws://(\S+):(\d+)$', re.M)
START_TIMEOUT_S = 60.0


def _start(args, log: Path) -> subprocess.Popen:
    with open(log, 'w') as err:
        return subprocess.Popen(EXE + args, cwd=REPO, stdin=subprocess.DEVNULL,
                                stdout=subprocess.DEVNULL, stderr=err)


def _address(proc, log: Path, timeout_s: float = START_TIMEOUT_S) -> tuple[str, int]:
    """The (host, port) of the process's one ``foxglove: serving`` line."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        match = LINE.search(log.read_text())
        if match:
            return match.group(1), int(match.group(2))
        assert proc.poll() is None, f'exited {proc.returncode}: {log.read_text()[-2000:]}'
        time.sleep(0.1)
    raise AssertionError(f'no "foxglove: serving" line within {timeout_s:g} s: '
                         f'{log.read_text()[-2000:]}')


def _stop(proc) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


@pytest.fixture(scope='module')
def servers(tmp_path_factory):
    """{'run': url, 'bridge': url}: a lock-step run serving itself, and a bridge process
    serving that run's suite over DDS."""
    npm_modules()     # install first (a failure here fails the tests, never skips them)
    import yaml
    tmp = tmp_path_factory.mktemp('foxglove')
    # the thesis scenario without the practical stop: phi keeps falling while the sessions
    # last (a lock-step run converges in a few seconds of wall time, then holds phi)
    params = yaml.safe_load(CONFIG.read_text())
    params['/**']['ros__parameters']['time_varying']['phi_stop'] = 1e-200
    config = tmp / 'no_stop.yaml'
    config.write_text(yaml.safe_dump(params))
    procs = []
    try:
        run_log = tmp / 'run.err'
        run = _start(['run', '--config', str(config), '--duration', '600',
                      '--foxglove', '127.0.0.1:0'], run_log)
        procs.append(run)
        host, port = _address(run, run_log)
        bridge_log = tmp / 'bridge.err'
        bridge = _start(['bridge', '--foxglove', '127.0.0.1:0', '--duration', '300'],
                        bridge_log)
        procs.append(bridge)
        bhost, bport = _address(bridge, bridge_log)
        yield {'run': f'ws://{host}:{port}', 'bridge': f'ws://{bhost}:{bport}'}
    finally:
        for proc in reversed(procs):
            _stop(proc)


def _session(url: str, gamma: float) -> dict:
    report = run_client({
        'url': url, 'expectTopics': EXPECTED, 'decode': DECODE, 'minMessages': 3,
        'timeoutMs': 30000, 'holdMs': 500,
        'set': [{'name': GAMMA, 'value': gamma}, {'name': GAMMA, 'value': -1.5}]},
        timeout_s=120)
    assert report['error'] is None and report['returncode'] == 0, report
    return report


def _check(report: dict, gamma: float) -> None:
    assert report['subprotocol'] in ('foxglove.sdk.v1', 'foxglove.websocket.v1')
    assert 'parameters' in report['serverInfo']['capabilities']
    channels = {c['topic']: c for c in report['channels']}
    assert sorted(channels) == EXPECTED
    for topic, ch in channels.items():
        assert (ch['encoding'], ch['schemaEncoding']) == ('cdr', 'ros2msg'), ch
    assert channels['/formation/markers']['schemaName'] == 'visualization_msgs/msg/MarkerArray'
    assert channels['/mocap/poses']['schemaName'] == 'geometry_msgs/msg/PoseArray'
    for topic in DECODE:
        assert report['counts'][topic] >= 3
        for entry in report['decoded'][topic]:
            assert 'error' not in entry, (topic, entry)
    # the CDR bytes as the bridge (a process of its own, also for run --foxglove) gets
    # them, undecoded: Fast DDS pads a serialized payload to a multiple of 4 bytes between
    # processes (markers: 773 -> 776); nothing else may trail
    for topic in ('/mocap/poses', '/formation/energy', '/formation/markers',
                  '/formation/wheel_torques'):
        for e in report['decoded'][topic]:
            assert e['bytes'] % 4 == 0 and e['bytes'] - e['read'] < 4, (topic, e)
            assert set(e['tail']) <= {'0'}, (topic, e)
    # fixed layouts (the nodes' CDR fast path, cut to the CDR length): no padding
    for topic in ('/mocap/poses', '/formation/energy', '/formation/wheel_torques'):
        assert not any(e['trailing'] for e in report['decoded'][topic]), topic
    poses = report['decoded']['/mocap/poses'][0]['value']
    assert len(poses['poses']) == len(ROBOTS)
    assert poses['header']['frame_id'] == 'world'
    torques = report['decoded']['/formation/wheel_torques'][0]['value']
    assert torques['name'] == [f'{r}/{s}' for r in ROBOTS for s in ('left', 'right')]
    assert len(torques['effort']) == 2 * len(ROBOTS)
    assert all(math.isfinite(v) for v in torques['effort'])
    markers = report['decoded']['/formation/markers'][0]['value']['markers']
    assert len(markers[0]['points']) == len(ROBOTS)            # the targets
    # phi (V, kappa_s, phi, dissipated) finite and falling while the session lasted
    first = report['decoded']['/formation/energy'][0]['value']
    last = report['last']['/formation/energy']['value']
    assert first['layout']['dim'][0]['label'] == 'V,kappa_s,phi,dissipated'
    assert math.isfinite(first['data'][2]) and math.isfinite(last['data'][2])
    assert last['data'][2] < first['data'][2]
    # parameters: the controller's and every driver's, with typed values
    params = {p['name']: p for p in report['parameters']}
    assert GAMMA in params and params[GAMMA]['type'] == 'float64'
    for robot in ROBOTS:
        assert f'/{robot}/driver.driver.torque_limit' in params
    old = params[GAMMA]['value']
    assert old != gamma
    valid, invalid = report['sets']
    assert [p['value'] for p in valid['readback']] == [gamma]
    assert valid['statuses'] == []
    # refused with the node's one-line reason; the value in force stays
    assert [p['value'] for p in invalid['reply']] == [gamma]
    assert [p['value'] for p in invalid['readback']] == [gamma]
    [status] = invalid['statuses']
    assert status['level'] == 2
    assert status['message'].startswith('/controller: time_varying.gamma: invalid value -1.5')
    assert '\n' not in status['message']


def test_run_foxglove_serves_the_suite(servers):
    _check(_session(servers['run'], 75.0), 75.0)


def test_bridge_serves_a_suite_in_another_process(servers):
    _check(_session(servers['bridge'], 62.5), 62.5)


def _listen_addresses(port: int) -> list[str]:
    """Local addresses of the LISTEN sockets on ``port`` (/proc/net/tcp, tcp6)."""
    out = []
    for table in ('/proc/net/tcp', '/proc/net/tcp6'):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            local, state = line.split()[1], line.split()[3]
            addr, _, hexport = local.partition(':')
            if state == '0A' and int(hexport, 16) == port:
                if len(addr) == 8:
                    out.append(socket.inet_ntoa(bytes.fromhex(addr)[::-1]))
                else:
                    out.append(addr)
    return out


def test_server_binds_loopback_by_default(tmp_path):
    log = tmp_path / 'bridge.err'
    proc = _start(['bridge', '--foxglove', '0', '--duration', '60', '--topics', '/none'], log)
    try:
        host, port = _address(proc, log)
        assert host == '127.0.0.1'
        assert _listen_addresses(port) == ['127.0.0.1']
        with socket.create_connection(('127.0.0.1', port), timeout=5):
            pass
        # another local address (the whole of 127/8 is this host) is refused
        with pytest.raises(OSError):
            with socket.create_connection(('127.0.0.2', port), timeout=5):
                pass
    finally:
        _stop(proc)


@pytest.mark.parametrize('args', [
    ['run', '--config', str(CONFIG), '--foxglove', '70000'],
    ['run', '--config', str(CONFIG), '--foxglove', 'not-a-host:8765'],
    ['bridge', '--foxglove', '127.0.0.1:http'],
    ['bridge', '--foxglove', ':'],
    ['bridge', '--foxglove', '192.0.2.1:0', '--duration', '1'],     # not an address here
])
def test_bad_foxglove_argument_is_one_line_exit_2(args, capsys):
    from pbc_formation.cli import main
    try:
        status = main(args)
    except SystemExit as exc:       # argparse
        status = exc.code
    err = capsys.readouterr().err
    assert status == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and '--foxglove' in lines[0], err
    assert 'Traceback' not in err


def test_run_with_a_foreign_address_is_one_line_exit_2():
    """The run's bridge process cannot listen: one line, exit 2, before any node starts."""
    proc = subprocess.run(EXE + ['run', '--config', str(CONFIG), '--foxglove', '192.0.2.1:0'],
                          cwd=REPO, stdin=subprocess.DEVNULL, capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and '192.0.2.1:0: cannot listen' in lines[0], proc.stderr


def test_port_in_use_is_one_line_exit_2(capsys):
    from pbc_formation.cli import main
    with socket.socket() as busy:
        busy.bind(('127.0.0.1', 0))
        busy.listen(1)
        port = busy.getsockname()[1]
        status = main(['bridge', '--foxglove', f'127.0.0.1:{port}'])
    err = capsys.readouterr().err
    assert status == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and f'127.0.0.1:{port}' in lines[0], err


def test_parse_address():
    import argparse

    from pbc_formation.nodes.foxglove import parse_address
    assert parse_address('8765') == ('127.0.0.1', 8765)
    assert parse_address('localhost:0') == ('127.0.0.1', 0)
    assert parse_address('0.0.0.0:9000') == ('0.0.0.0', 9000)
    assert parse_address('[::1]:9001') == ('::1', 9001)
    for bad in ('', '-1', '65536', 'host:1', '1.2.3.4:', '1.2.3.4.5:80', '::1:80'):
        with pytest.raises(argparse.ArgumentTypeError):
            parse_address(bad)


def test_layout_names_served_topics():
    import json

    from pbc_formation.nodes.foxglove import served_topics
    from pbc_formation.nodes.recorder import is_suite_topic
    layout = json.loads((REPO / 'config' / 'foxglove_layout.json').read_text())
    configs = layout['configById']
    kinds = {key.split('!')[0] for key in configs}
    assert {'3D', 'Plot', 'Parameters'} <= kinds
    text = json.dumps(configs)
    topics = set(re.findall(r'"(/[\w/]+)"', text)) | set(re.findall(r'(/[\w/]+)\.', text))
    served = {t for t in topics if any(is_suite_topic(t, typ, served_topics())
                                       for _, typ in served_topics())}
    for wanted in ('/formation/markers', '/mocap/poses', '/formation/energy',
                   '/formation/theta_hat', '/formation/wheel_torques'):
        assert wanted in served, wanted
    assert os.path.getsize(REPO / 'config' / 'foxglove_layout.json') < 100_000


def test_status_once_json(servers):
    """``pbc-formation status --once --json`` against the fixture's running suite."""
    import json

    import yaml
    proc = subprocess.run(EXE + ['status', '--once', '--json', '--timeout', '30'], cwd=REPO,
                          stdin=subprocess.DEVNULL, capture_output=True, text=True,
                          timeout=90)
    assert proc.returncode == 0, proc.stderr
    snap = json.loads(proc.stdout)
    rows = snap['robots']
    assert [r['name'] for r in rows] == list(ROBOTS)
    for r in rows:
        assert all(math.isfinite(r[k]) for k in ('x', 'y', 'yaw', 'speed', 'tau_l', 'tau_r'))
        assert r['driver']['armed'] is True and r['driver']['estop'] is False
        assert r['driver']['heartbeat_age_s'] < 1.0
    f = snap['formation']
    assert math.isfinite(f['phi']) and f['phi'] >= 0 and math.isfinite(f['V'])
    assert f['scheme'] == 'apbvc' and f['switches'] == 0
    assert f['rejected_frames'] == 0
    assert len(f['theta_hat']) == len(ROBOTS)
    # Theta = m d of the controller's parameters (the file's masses and offsets)
    fleet = yaml.safe_load(CONFIG.read_text())['/**']['ros__parameters']
    expected = [m * d for m, d in zip(fleet['mass'], fleet['com_offset'])]
    assert f['theta_true'] == pytest.approx(expected)
    assert 0 <= f['formation_error_m'] < 5


def test_status_without_a_suite_is_one_line_exit_2():
    env = dict(os.environ, ROS_DOMAIN_ID='231')      # a domain no test uses
    proc = subprocess.run(EXE + ['status', '--once', '--timeout', '1'], cwd=REPO, env=env,
                          stdin=subprocess.DEVNULL, capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and 'no suite seen' in lines[0], proc.stderr


def test_bridge_ends_with_a_killed_run(tmp_path):
    """``run --foxglove`` serves through a child bridge process: SIGKILL of the run (no
    clean-up in it) still ends the bridge, within a few polls."""
    log = tmp_path / 'run.err'
    run = _start(['run', '--config', str(CONFIG), '--duration', '600', '--foxglove', '0'],
                 log)
    bridges = []
    try:
        _address(run, log)
        children = Path(f'/proc/{run.pid}/task/{run.pid}/children').read_text().split()
        bridges += [int(c) for c in children
                    if b'bridge' in Path(f'/proc/{c}/cmdline').read_bytes()]
        assert len(bridges) == 1, children
        run.kill()
        run.wait(timeout=10)
        deadline = time.monotonic() + 15
        while Path(f'/proc/{bridges[0]}').exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not Path(f'/proc/{bridges[0]}').exists() or \
            ') Z' in Path(f'/proc/{bridges[0]}/stat').read_text()
    finally:
        _stop(run)
        for pid in bridges:         # a bridge left behind by a failure: end it
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass
