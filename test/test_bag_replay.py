"""Replay: timing scaled by --rate, order and count kept, --clock, --start/--duration."""

import time

import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile
from rclpy.serialization import serialize_message
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64MultiArray

from pbc_formation.bag.errors import BagError
from pbc_formation.bag.writer import BagWriter, qos_dict
from pbc_formation.nodes.replay import Replayer

from bag_fixtures import BackgroundSpinner, spin_until, wait_matched

T0 = 1_000_000_000_000


def _bag(path, n=200, dt=0.01):
    """Two interleaved topics, n messages each over n * dt seconds; data[0] = index."""
    with BagWriter(path) as w:
        w.add_topic('/a', 'std_msgs/msg/Float64MultiArray', [qos_dict()])
        w.add_topic('/b', 'std_msgs/msg/Float64MultiArray', [qos_dict()])
        for i in range(n):
            t = T0 + int(i * dt * 1e9)
            w.write('/a', serialize_message(Float64MultiArray(data=[float(2 * i)])), t)
            w.write('/b', serialize_message(Float64MultiArray(data=[float(2 * i + 1)])),
                    t + int(dt * 1e9 / 2))
    return path


def _receive(ctx, replayer, topics, expected):
    sub_node = rclpy.create_node('replay_sink', context=ctx)
    got = []
    for name in topics:
        sub_node.create_subscription(
            Float64MultiArray if name != '/clock' else Clock, name,
            lambda m, name=name: got.append((name, time.monotonic(), m)),
            QoSProfile(depth=1000))
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(sub_node)
    try:
        assert wait_matched(replayer.publishers_by_topic.values())
        with BackgroundSpinner(ex, step=0.005):
            stats = replayer.play()
            deadline = time.monotonic() + 5
            while sum(1 for g in got if g[0] != '/clock') < expected and \
                    time.monotonic() < deadline:
                time.sleep(0.01)
        spin_until(ex, lambda: False, 0.1)
    finally:
        ex.shutdown()
        sub_node.destroy_node()
        replayer.destroy_node()
    return stats, got


def test_rate_two_halves_wall_time_keeps_order_and_count(ctx, tmp_path):
    bag = _bag(tmp_path / 'bag')               # 2.0 s of bag time, 400 messages
    rep = Replayer(bag, rate=2.0, context=ctx, log_order=True)
    stats, got = _receive(ctx, rep, ['/a', '/b'], 400)
    assert stats.counts == {'/a': 200, '/b': 200}
    assert len(got) == 400
    # published in the recorded (log-time) order across topics ...
    times = [t for _, t in stats.order]
    assert times == sorted(times) and [n for n, _ in stats.order] == ['/a', '/b'] * 200
    # ... and received in order on each topic (DDS orders per topic, not across topics)
    for name, first in (('/a', 0), ('/b', 1)):
        values = [m.data[0] for n, _, m in got if n == name]
        assert values == [float(v) for v in range(first, 400, 2)]
    span = got[-1][1] - got[0][1]
    bag_span = 1.995
    assert span == pytest.approx(bag_span / 2, abs=0.08), span
    assert stats.wall_seconds == pytest.approx(bag_span / 2, abs=0.1)


def test_topics_start_duration_and_clock(ctx, tmp_path):
    bag = _bag(tmp_path / 'bag')
    rep = Replayer(bag, rate=4.0, topics=['/a'], start=0.5, duration=1.0, clock=True,
                   context=ctx)
    stats, got = _receive(ctx, rep, ['/a', '/b', '/clock'], 100)
    data = [m.data[0] for n, _, m in got if n == '/a']
    assert data == [float(2 * i) for i in range(50, 150)]   # t in [0.5, 1.5)
    assert not [g for g in got if g[0] == '/b']
    clocks = [m.clock.sec * 10**9 + m.clock.nanosec for n, _, m in got if n == '/clock']
    assert clocks and clocks == sorted(clocks)
    assert clocks[0] >= T0 + 500_000_000 and clocks[-1] < T0 + 1_500_000_000


def test_sim_time_follows_the_recorded_clock(ctx, tmp_path):
    # a lock-step recording: 2 s of sim time (/clock) logged within 0.5 s of wall time
    with BagWriter(tmp_path / 'bag') as w:
        w.add_topic('/clock', 'rosgraph_msgs/msg/Clock', [qos_dict()])
        w.add_topic('/a', 'std_msgs/msg/Float64MultiArray', [qos_dict()])
        for i in range(200):
            log = T0 + i * 2_500_000
            clock = Clock()
            clock.clock.sec, clock.clock.nanosec = divmod(i * 10_000_000, 10**9)
            w.write('/clock', serialize_message(clock), log)
            w.write('/a', serialize_message(Float64MultiArray(data=[float(i)])), log + 1)
    rep = Replayer(tmp_path / 'bag', rate=2.0, topics=['/a'], sim_time=True, start=0.5,
                   context=ctx)
    stats, got = _receive(ctx, rep, ['/a'], 150)
    assert [m.data[0] for _, _, m in got] == [float(i) for i in range(50, 200)]
    assert stats.bag_seconds == pytest.approx(1.49)
    assert got[-1][1] - got[0][1] == pytest.approx(1.49 / 2, abs=0.08)
    with pytest.raises(BagError, match='needs a recorded /clock'):
        Replayer(_bag(tmp_path / 'noclock', n=3), sim_time=True, context=ctx)


def test_sim_time_with_a_bad_recorded_clock_is_a_bag_error(ctx, tmp_path):
    with BagWriter(tmp_path / 'bag') as w:
        w.add_topic('/clock', 'rosgraph_msgs/msg/Clock', [qos_dict()])
        w.write('/clock', b'\x00\x01', T0)
    with pytest.raises(BagError, match='rosgraph_msgs/msg/Clock message on /clock does not '
                                       'deserialize'):
        Replayer(tmp_path / 'bag', sim_time=True, context=ctx)


def test_bad_arguments(ctx, tmp_path):
    bag = _bag(tmp_path / 'bag', n=3)
    with pytest.raises(BagError, match='--rate'):
        Replayer(bag, rate=0.0, context=ctx)
    with pytest.raises(BagError, match='no topic /nope'):
        Replayer(bag, topics=['/nope'], context=ctx)


def _command_bag(path, n=20):
    """Observations (a pose, /fleet/formation/energy) and commands (per-robot and fleet
    torques, wheel commands, the e-stop), n messages each, 10 ms apart."""
    from geometry_msgs.msg import PoseStamped
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Bool
    topics = {'/fleet/wmr1/pose': ('geometry_msgs/msg/PoseStamped', PoseStamped()),
              '/fleet/formation/energy': ('std_msgs/msg/Float64MultiArray',
                                          Float64MultiArray(data=[1.0])),
              '/fleet/wmr1/wheel_torques': ('sensor_msgs/msg/JointState',
                                            JointState(name=['l', 'r'], effort=[1.0, 1.0])),
              '/fleet/wmr1/wheel_cmd': ('sensor_msgs/msg/JointState',
                                        JointState(name=['l', 'r'], effort=[1.0, 1.0])),
              '/fleet/formation/wheel_torques': ('sensor_msgs/msg/JointState',
                                                 JointState(name=['l', 'r'], effort=[2.0, 2.0])),
              '/fleet/formation/estop': ('std_msgs/msg/Bool', Bool(data=False))}
    with BagWriter(path) as w:
        for name, (typ, _) in topics.items():
            w.add_topic(name, typ, [qos_dict()])
        for i in range(n):
            for k, (name, (_, msg)) in enumerate(topics.items()):
                w.write(name, serialize_message(msg), T0 + i * 10_000_000 + k)
    return path, {name: type(msg) for name, (_, msg) in topics.items()}


def _listen(ctx, types, replayer):
    """Subscribe to every topic of ``types``, play, and collect for up to 3 s (until every
    replayed topic has all its messages): {topic: count}."""
    node = rclpy.create_node('command_sink', context=ctx)
    got = {name: 0 for name in types}
    subs = []
    for name, cls in types.items():
        def count(_, name=name):
            got[name] += 1
        subs.append(node.create_subscription(cls, name, count, QoSProfile(depth=1000)))
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    try:
        assert wait_matched(replayer.publishers_by_topic.values())
        # the graph has a publisher exactly on the topics the replayer publishes
        assert {n for n in types if node.count_publishers(n)} == set(
            replayer.publishers_by_topic)
        with BackgroundSpinner(ex, step=0.005):
            stats = replayer.play()
            deadline = time.monotonic() + 3
            while time.monotonic() < deadline and any(
                    got[t] < c for t, c in stats.counts.items()):
                time.sleep(0.01)
            time.sleep(0.2)                 # anything late would arrive now
    finally:
        ex.shutdown()
        node.destroy_node()
        replayer.destroy_node()
    return got, stats


def test_replay_publishes_no_command_by_default(ctx, tmp_path):
    bag, types = _command_bag(tmp_path / 'bag')
    rep = Replayer(bag, rate=4.0, context=ctx)
    assert sorted(rep.publishers_by_topic) == ['/fleet/formation/energy', '/fleet/wmr1/pose']
    assert rep.commands == []
    got, stats = _listen(ctx, types, rep)
    assert got == {'/fleet/wmr1/pose': 20, '/fleet/formation/energy': 20,
                   '/fleet/wmr1/wheel_torques': 0, '/fleet/wmr1/wheel_cmd': 0,
                   '/fleet/formation/wheel_torques': 0, '/fleet/formation/estop': 0}
    # naming a command topic without the flag is refused
    with pytest.raises(BagError, match='--include-commands'):
        Replayer(bag, topics=['/fleet/wmr1/pose', '/fleet/formation/estop'], context=ctx)


def test_replay_include_commands_publishes_them(ctx, tmp_path):
    bag, types = _command_bag(tmp_path / 'bag')
    rep = Replayer(bag, rate=4.0, include_commands=True, context=ctx)
    assert sorted(rep.commands) == ['/fleet/formation/estop', '/fleet/formation/wheel_torques',
                                    '/fleet/wmr1/wheel_cmd', '/fleet/wmr1/wheel_torques']
    got, _ = _listen(ctx, types, rep)
    assert got == {name: 20 for name in types}


def test_replay_cli_warns_once_with_include_commands(tmp_path, capsys):
    from pbc_formation.cli import main
    bag, _ = _command_bag(tmp_path / 'bag', n=3)
    assert main(['replay', str(bag)]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith('replayed 6 messages of 2 topics'), err
    assert main(['replay', str(bag), '--include-commands']) == 0
    err = capsys.readouterr().err.strip().splitlines()
    warnings = [line for line in err if 'warning' in line]
    assert len(warnings) == 1 and warnings[0].startswith(
        'replay: warning: publishing 4 command topic(s) (') and 'estop' in warnings[0]
    assert any(line.startswith('replayed 18 messages of 6 topics') for line in err)
    assert main(['replay', str(bag), '--topics', '/fleet/wmr1/wheel_cmd']) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and '--include-commands' in err[0]


@pytest.mark.parametrize('torque_input', ['per_robot', 'fleet'])
def test_every_topic_a_driver_subscribes_to_is_a_command_topic(ctx, torque_input):
    from rclpy.parameter import Parameter

    from pbc_formation.nodes.driver import DriverNode
    from pbc_formation.nodes.topics import is_command_topic
    driver = DriverNode(context=ctx, namespace='/fleet/wmr2', parameter_overrides=[
        Parameter('robots', value=['wmr1', 'wmr2']), Parameter('torque_input',
                                                               value=torque_input)])
    try:
        names = {s.topic_name for s in driver.subscriptions} - {'/clock', '/parameter_events'}
        assert names and all(is_command_topic(n) for n in names), names
        assert '/fleet/formation/estop' in names
    finally:
        driver.destroy_node()
    assert not any(is_command_topic(t) for t in (
        '/fleet/mocap/poses', '/fleet/wmr1/pose', '/fleet/wmr1/odom', '/clock',
        '/fleet/sim/energy', '/fleet/formation/energy', '/fleet/formation/diagnostics',
        '/fleet/formation/markers', '/fleet/formation/theta_hat'))


class _FakeClock:
    """A clock that moves only when slept on (or pushed by a slow publish)."""

    def __init__(self):
        self.now = 100.0

    def __call__(self):
        return self.now

    def sleep(self, seconds):
        assert seconds > 0
        self.now += seconds


def test_schedule_is_absolute_a_slow_publish_shifts_no_later_deadline():
    from pbc_formation.nodes.replay import LAG_WARNING, play_schedule
    clock = _FakeClock()
    offsets = [0.0, 0.01, 0.02, 0.03, 0.04, 0.2, 0.21]
    published, late = [], []

    def publish(k):
        published.append((k, clock.now))
        if k == 2:                  # this publish takes 0.1 s: 3 and 4 are found late
            clock.now += 0.1

    lags = play_schedule(offsets, publish, clock=clock, sleep=clock.sleep,
                         late=lambda k, lag: late.append((k, lag)))
    w0 = 100.0
    got = dict(published)
    assert [k for k, _ in published] == list(range(7))
    for k in (0, 1, 2, 5, 6):       # on time, at their own deadlines (5, 6: not shifted)
        assert got[k] == pytest.approx(w0 + offsets[k], abs=1e-9), k
    assert got[3] == got[4] == pytest.approx(w0 + 0.12)     # at once, not 0.1 s later each
    assert [k for k, _ in late] == [3, 4]
    assert late[0][1] == pytest.approx(0.09) and late[1][1] == pytest.approx(0.08)
    assert late[0][1] > LAG_WARNING
    assert lags.count == 7 and lags.max == pytest.approx(0.09)
    assert lags.quantile(0.5) <= 1e-4 and lags.quantile(1.0) == pytest.approx(0.09)
    # a schedule of sleeps between messages would have published 5 at 100.3, not 100.2


def test_schedule_stops_and_keeps_clock_ticking_while_it_waits():
    import threading

    from pbc_formation.nodes.replay import play_schedule
    clock = _FakeClock()
    ticks, stop = [], threading.Event()

    def idle(elapsed):
        ticks.append(elapsed)
        return 0.01

    def publish(k):
        if k == 1:
            stop.set()
    play_schedule([0.0, 0.1, 0.2], publish, clock=clock, sleep=clock.sleep, idle=idle,
                  stop=stop)
    assert len(ticks) == 10 and ticks == sorted(ticks)      # every 10 ms up to 0.1 s
    assert clock.now == pytest.approx(100.1)                # stopped: 0.2 never waited for
