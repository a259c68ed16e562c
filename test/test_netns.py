"""Across machines (issue 6): the robot side (simulator + four drivers, one process) in one
network namespace, the ground station (controller) in another, joined by a veth pair with
private addresses 10.213.<k>.1/30 and .2/30. Each namespace has only ``lo`` and its veth end,
so DDS discovery and data can only cross that link; Fast DDS is limited to UDPv4
(``FASTDDS_BUILTIN_TRANSPORTS=UDPv4``: the namespaces share /dev/shm, and shared memory
would bypass the link) and discovers over the subnet (``ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET``,
SPDP multicast routed onto the veth) plus the peer as a static unicast peer
(``ROS_STATIC_PEERS``). The run is lock-step (sim time), so the formation must converge
exactly as the headless ``simulate`` does. The robot side prints its summary as JSON.

Host-only by default (issue 19): ``pbc-formation run`` with no DDS variables in one
namespace, a remote probe in the other with ``ROS_STATIC_PEERS=<the suite's veth address>``
(UDPv4 only, as a second machine would be): the probe must see no node and receive no
``mocap/poses``; when the user opts in (``ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET`` and static
peers) it must see the suite's nodes and receive the poses.

Needs root (CAP_SYS_ADMIN, CAP_NET_ADMIN); skips with the reason when ``ip netns add`` is
refused. The namespaces (names with this process id) are deleted in ``finally``.
"""

import json
import os
from pathlib import Path
import shutil
import subprocess
import sys
import textwrap

import pytest

from pbc_formation.core.config import load_config
from pbc_formation.core.scenario import simulate

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / 'config' / 'thesis_sim.yaml'
DURATION = 13.0     # APBVC converges at 12.41 s on the thesis scenario

ROBOT_SIDE = textwrap.dedent('''
    import json, sys
    import rclpy
    from rclpy.parameter import Parameter
    from pbc_formation.nodes.bringup import make_executor
    from pbc_formation.nodes.driver import DriverNode
    from pbc_formation.nodes.simulator import SimulatorNode
    config, duration = sys.argv[1], float(sys.argv[2])
    rclpy.init()
    common = [Parameter('config_file', value=config), Parameter('duration', value=duration)]
    sim = SimulatorNode(parameter_overrides=common + [Parameter('lockstep', value=True)])
    drivers = [DriverNode(namespace='/' + r, external_clock=True, parameter_overrides=common)
               for r in sim.robots]
    sim.time_listeners.extend(d.tick for d in drivers)
    executor = make_executor('events', rclpy.get_default_context())
    for node in [sim] + drivers:
        executor.add_node(node)
    executor.spin_until_future_complete(sim.done, timeout_sec=120.0)
    summary = sim.done.result() if sim.done.done() else {'error': 'timeout', 't': sim.backend.t}
    print('SUMMARY ' + json.dumps(summary), flush=True)
    executor.shutdown()
    for node in [sim] + drivers:
        node.destroy_node()
    rclpy.try_shutdown()
''')


def _ip(*args, check=True):
    return subprocess.run(['ip', *args], capture_output=True, text=True, timeout=20,
                          check=check)


@pytest.fixture
def link():
    """Two namespaces joined by a veth pair; yields (robot ns, ground ns, robot ip, ground ip)."""
    if shutil.which('ip') is None:
        pytest.skip('no `ip` command (iproute2)')
    pid = os.getpid()
    robot, ground = f'pbc_robot_{pid}', f'pbc_ground_{pid}'
    veth_r, veth_g = f'pbr{pid % 10**8}', f'pbg{pid % 10**8}'   # <= 15 characters
    k = pid % 250 + 1
    ip_r, ip_g = f'10.213.{k}.1', f'10.213.{k}.2'
    res = _ip('netns', 'add', robot, check=False)
    if res.returncode != 0:
        pytest.skip(f'`ip netns add` refused (needs root / CAP_SYS_ADMIN): '
                    f'{res.stderr.strip()}')
    try:
        res = _ip('netns', 'exec', robot, 'true', check=False)
        if res.returncode != 0:
            pytest.skip(f'`ip netns exec` refused: {res.stderr.strip()}')
        _ip('netns', 'add', ground)
        _ip('link', 'add', veth_r, 'type', 'veth', 'peer', 'name', veth_g)
        _ip('link', 'set', veth_r, 'netns', robot)
        _ip('link', 'set', veth_g, 'netns', ground)
        for ns, dev, addr in ((robot, veth_r, ip_r), (ground, veth_g, ip_g)):
            _ip('-n', ns, 'addr', 'add', f'{addr}/30', 'dev', dev)
            _ip('-n', ns, 'link', 'set', 'lo', 'up')
            _ip('-n', ns, 'link', 'set', dev, 'up')
            # SPDP multicast (239.255.0.1) out of the veth: there is no default route
            _ip('-n', ns, 'route', 'add', '224.0.0.0/4', 'dev', dev)
        yield robot, ground, ip_r, ip_g
    finally:
        for ns in (robot, ground):
            _ip('netns', 'del', ns, check=False)   # removes the veth pair with it


def _env(peer: str) -> dict:
    # the lab setup: the user's opt-in, without the host-only profile of the test session
    env = {k: v for k, v in os.environ.items() if k != 'FASTRTPS_DEFAULT_PROFILES_FILE'}
    env.update(ROS_AUTOMATIC_DISCOVERY_RANGE='SUBNET', ROS_STATIC_PEERS=peer,
               FASTDDS_BUILTIN_TRANSPORTS='UDPv4', RMW_IMPLEMENTATION='rmw_fastrtps_cpp',
               PYTHONPATH=os.pathsep.join([str(ROOT)] + [p for p in
                                          env.get('PYTHONPATH', '').split(os.pathsep) if p]))
    return env


def test_formation_converges_across_two_network_namespaces(link, tmp_path):
    robot, ground, ip_r, ip_g = link
    links = _ip('-n', robot, '-o', 'link', 'show').stdout
    assert 'lo' in links and 'pbr' in links and len(links.splitlines()) == 2   # lo + veth
    log = open(tmp_path / 'controller.log', 'w')
    ctrl = subprocess.Popen(['ip', 'netns', 'exec', ground, sys.executable, '-m',
                             'pbc_formation.nodes.controller', '--ros-args', '--params-file',
                             str(SIM)], env=_env(ip_r), stdout=log, stderr=subprocess.STDOUT)
    try:
        side = subprocess.run(['ip', 'netns', 'exec', robot, sys.executable, '-c', ROBOT_SIDE,
                               str(SIM), str(DURATION)], env=_env(ip_g), capture_output=True,
                              text=True, timeout=150)
    finally:
        ctrl.terminate()
        try:
            ctrl.wait(timeout=10)
        except subprocess.TimeoutExpired:
            ctrl.kill()
            ctrl.wait()
        log.close()
    lines = [ln for ln in side.stdout.splitlines() if ln.startswith('SUMMARY ')]
    assert side.returncode == 0 and lines, side.stdout[-2000:] + side.stderr[-2000:]
    summary = json.loads(lines[-1][len('SUMMARY '):])
    ref = simulate(load_config(SIM, duration=DURATION)).summaries[0]
    print(f'\nacross the veth link: t_conv {summary["t_conv"]} s (headless {ref["t_conv"]} s), '
          f'lock-step timeouts {summary["lockstep_timeouts"]}, wall {summary["wall_s"]:.1f} s')
    # reached: phi crossed phi_stop (the robot side runs no controller, so it cannot know
    # whether the controller's practical stop held: 'converged' needs that)
    assert summary['reached'], summary
    assert summary['lockstep_timeouts'] <= 1     # at most frame 0, before every match settled
    # the same loop as simulate (lock-step): the same convergence frame, give or take one
    assert abs(summary['t_conv'] - ref['t_conv']) <= 1 / 240 + 1e-9


# A second machine on the lab network: lists the nodes it discovers and counts mocap/poses
# for at most WINDOW seconds (stops early once it has seen `want` nodes and messages).
PROBE = textwrap.dedent('''
    import json, sys, time
    import rclpy
    from geometry_msgs.msg import PoseArray
    from rclpy.qos import qos_profile_sensor_data
    window, want = float(sys.argv[1]), int(sys.argv[2])
    rclpy.init()
    node = rclpy.create_node('remote_probe')
    got = []
    node.create_subscription(PoseArray, '/mocap/poses', lambda m: got.append(1),
                             qos_profile_sensor_data)
    seen = set()
    end = time.monotonic() + window
    while time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.1)
        seen.update(ns.rstrip('/') + '/' + n for n, ns in node.get_node_names_and_namespaces()
                    if n != 'remote_probe')
        if want and len(seen) >= want and len(got) >= want:
            break
    print('PROBE ' + json.dumps({'nodes': sorted(seen), 'messages': len(got)}), flush=True)
    node.destroy_node()
    rclpy.try_shutdown()
''')
SUITE_NODES = ['/controller', '/simulator', '/wmr1/driver', '/wmr2/driver', '/wmr3/driver',
               '/wmr4/driver']
WINDOW = 6.0            # s the probe listens (the suite runs longer, in real time)
DDS_VARS = ('ROS_AUTOMATIC_DISCOVERY_RANGE', 'ROS_STATIC_PEERS', 'FASTRTPS_DEFAULT_PROFILES_FILE',
            'FASTDDS_BUILTIN_TRANSPORTS')


def _suite_and_probe(link, suite_env: dict, want: int):
    """``pbc-formation run --realtime`` in the robot namespace, the probe in the other one
    (static peer: the suite's veth address); returns (probe report, suite process)."""
    robot, ground, ip_r, ip_g = link
    env = {k: v for k, v in _env(ip_r).items() if k not in DDS_VARS}
    probe_env = dict(env, ROS_AUTOMATIC_DISCOVERY_RANGE='SUBNET', ROS_STATIC_PEERS=ip_r,
                     FASTDDS_BUILTIN_TRANSPORTS='UDPv4')
    suite = subprocess.Popen(
        ['ip', 'netns', 'exec', robot, sys.executable, '-m', 'pbc_formation.cli', 'run',
         '--config', str(SIM), '--realtime', '--duration', str(WINDOW + 4.0), '--json'],
        env=dict(env, **suite_env), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        probe = subprocess.run(['ip', 'netns', 'exec', ground, sys.executable, '-c', PROBE,
                                str(WINDOW), str(want)], env=probe_env, capture_output=True,
                               text=True, timeout=WINDOW + 30)
        out, err = suite.communicate(timeout=WINDOW + 60)
    finally:
        if suite.poll() is None:
            suite.kill()
            suite.communicate()
    lines = [ln for ln in probe.stdout.splitlines() if ln.startswith('PROBE ')]
    assert probe.returncode == 0 and lines, probe.stdout[-2000:] + probe.stderr[-2000:]
    assert suite.returncode == 0, err[-2000:]
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary['mode'] == 'realtime' and summary['controller_steps'] > 0, summary
    return json.loads(lines[-1][len('PROBE '):]), summary


def test_default_suite_is_invisible_to_a_remote_peer(link):
    """No DDS variable set: the probe, though it names the suite's host as its static
    peer, discovers no node and receives no pose; the suite runs normally meanwhile."""
    report, summary = _suite_and_probe(link, {}, want=0)
    print(f'\nhost-only default: remote probe saw {report}, suite ran '
          f'{summary["controller_steps"]} control steps')
    assert report == {'nodes': [], 'messages': 0}


def test_opted_in_suite_is_seen_by_the_remote_peer(link):
    """ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET + ROS_STATIC_PEERS (the lab network): the probe
    discovers every node of the suite and receives mocap/poses."""
    robot, ground, ip_r, ip_g = link
    report, _ = _suite_and_probe(link, {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SUBNET',
                                        'ROS_STATIC_PEERS': ip_g}, want=len(SUITE_NODES))
    print(f'\nopted in: remote probe saw {len(report["nodes"])} nodes, '
          f'{report["messages"]} pose messages')
    assert set(SUITE_NODES) <= set(report['nodes']), report
    assert report['messages'] >= len(SUITE_NODES)
