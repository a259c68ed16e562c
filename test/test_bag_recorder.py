"""Recorder node over real DDS, in-process: own Context per test, deadline loops.

The 60 s requirement is tested with a synthetic publisher of the whole topic contract
(4 robots, every suite topic) at a frame rate of 30 Hz in sim time, published as fast as the
pacing (4,000 msg/s) allows, so 60 s of sim time (37,950 messages) take about 10 s of wall time.
"""

import time

import pytest
import rclpy
import rclpy.parameter
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, QoSProfile
from rclpy.serialization import deserialize_message
from std_msgs.msg import Bool
import yaml

from pbc_formation.bag.analysis import analyze_bag
from pbc_formation.bag.reader import BagReader
from pbc_formation.nodes.recorder import Recorder, is_suite_topic

from bag_fixtures import BackgroundSpinner, SyntheticSuite, spin_until, \
    wait_matched


def test_suite_topic_filter():
    assert is_suite_topic('/r1/pose', 'geometry_msgs/msg/PoseStamped')
    assert is_suite_topic('/ns/mocap/poses', 'geometry_msgs/msg/PoseArray')
    assert is_suite_topic('/clock', 'rosgraph_msgs/msg/Clock')
    assert not is_suite_topic('/ns/clock', 'rosgraph_msgs/msg/Clock')
    assert not is_suite_topic('/rosout', 'rcl_interfaces/msg/Log')
    assert not is_suite_topic('/r1/pose', 'geometry_msgs/msg/Pose')


def test_sixty_seconds_recorded_equals_published(ctx, tmp_path):
    pub = SyntheticSuite(context=ctx, rate_hz=30.0)
    rec = Recorder(context=ctx, output=str(tmp_path / 'bag'), run_info=pub.run_info())
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(rec)
    try:
        assert spin_until(ex, lambda: len(rec.recorded_topics) == len(pub.counts), 10.0)
        assert wait_matched(pub.publishers_by_topic.values())
        with BackgroundSpinner(ex):
            t0, n = time.monotonic(), 0
            while pub.k < 60 * 30 + 1:      # frames 0 .. 60 s
                pub.step()
                n += 21
                delay = t0 + n / 4000.0 - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            deadline = time.monotonic() + 10.0
            while rec.counts != pub.counts and time.monotonic() < deadline:
                time.sleep(0.05)
        counts = rec.close()
    finally:
        ex.shutdown()
        rec.destroy_node()
        pub.destroy_node()
    assert sum(pub.counts.values()) > 37_000
    assert counts == pub.counts, {k: (v, counts.get(k)) for k, v in pub.counts.items()
                                  if counts.get(k) != v}
    with BagReader(tmp_path / 'bag') as reader:
        assert {n: t.count for n, t in reader.topics.items()} == pub.counts
        qos = reader.topics['/r1/pose'].qos[0]
        assert qos['reliability'] == 'best_effort'     # sensor-data publisher matched
        assert reader.topics['/mocap/poses'].qos[0]['reliability'] == 'reliable'
    meta = yaml.safe_load((tmp_path / 'bag' / 'metadata.yaml').read_text())
    info = meta['rosbag2_bagfile_information']
    assert info['custom_data']['robots'] == 'r1,r2,r3,r4'
    assert {t['topic_metadata']['name']: t['message_count']
            for t in info['topics_with_message_count']} == pub.counts
    # the analysis reproduces the synthetic run
    summary = analyze_bag(tmp_path / 'bag')
    assert summary['t_conv'] == pytest.approx(pub.t_conv(), abs=1e-9)
    assert summary['duration'] == pytest.approx(60.0)
    assert summary['formation_error_m'] < 1e-6
    assert summary['topics']['/mocap/poses']['rate_hz'] == pytest.approx(30.0, rel=1e-3)


def test_topics_selection_and_transient_local(ctx, tmp_path):
    node = rclpy.create_node('latched_pub', context=ctx)
    latched = node.create_publisher(Bool, 'formation/estop', QoSProfile(
        depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL))
    other = node.create_publisher(Bool, 'other/flag', 10)
    latched.publish(Bool(data=True))        # before the recorder exists
    rec = Recorder(context=ctx, output=str(tmp_path / 'bag'), topics=['formation/estop'])
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(rec)
    ex.add_node(node)
    try:
        assert spin_until(ex, lambda: rec.counts.get('/formation/estop') == 1, 10.0)
        # taken on the recorder's take thread: the executor has no subscription of it to
        # dispatch (no callback per message)
        assert [s.topic_name for s in rec.subscriptions] == []
        other.publish(Bool(data=True))
        spin_until(ex, lambda: False, 0.3)
        counts = rec.close()
    finally:
        ex.shutdown()
        rec.destroy_node()
        node.destroy_node()
    assert counts == {'/formation/estop': 1}
    with BagReader(tmp_path / 'bag') as reader:
        assert reader.topics['/formation/estop'].qos[0]['durability'] == 'transient_local'


def test_best_effort_publisher_appearing_later_is_recorded(ctx, tmp_path):
    from geometry_msgs.msg import PoseStamped
    from rclpy.qos import qos_profile_sensor_data
    node = rclpy.create_node('late_pubs', context=ctx)
    reliable = node.create_publisher(PoseStamped, 'r1/pose', 10)
    rec = Recorder(context=ctx, output=str(tmp_path / 'bag'),
                   parameter_overrides=[rclpy.parameter.Parameter('discovery_period',
                                                                  value=0.1)])
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(rec)
    ex.add_node(node)
    try:
        assert spin_until(ex, lambda: '/r1/pose' in rec.recorded_topics, 10.0)
        assert rec._sub_best_effort['/r1/pose'] is False
        late = node.create_publisher(PoseStamped, 'r1/pose', qos_profile_sensor_data)
        assert spin_until(ex, lambda: rec._sub_best_effort['/r1/pose'], 10.0)
        assert spin_until(ex, lambda: late.get_subscription_count() > 0 and
                          reliable.get_subscription_count() > 0, 10.0)
        for _ in range(5):
            late.publish(PoseStamped())
            reliable.publish(PoseStamped())
        assert spin_until(ex, lambda: rec.counts.get('/r1/pose') == 10, 10.0), rec.counts
        rec.close()
    finally:
        ex.shutdown()
        rec.destroy_node()
        node.destroy_node()
    with BagReader(tmp_path / 'bag') as reader:
        assert reader.topics['/r1/pose'].count == 10


def _stamps(path, topic):
    """header.stamp.sec of every recorded PoseStamped of ``topic``, in log order."""
    from geometry_msgs.msg import PoseStamped
    with BagReader(path) as reader:
        return [deserialize_message(bytes(m.data), PoseStamped).header.stamp.sec
                for m in reader.messages([topic])]


def test_resubscribe_while_publishing_records_each_message_once(ctx, tmp_path):
    """A reliable publisher keeps publishing while a best-effort one appears and the recorder
    subscribes again: the replaced subscription is drained once and never taken from again
    (the take thread used to go on taking from it: every message twice)."""
    from geometry_msgs.msg import PoseStamped
    from rclpy.qos import qos_profile_sensor_data
    node = rclpy.create_node('resub_pubs', context=ctx)
    reliable = node.create_publisher(PoseStamped, 'r1/pose', QoSProfile(depth=1000))
    rec = Recorder(context=ctx, output=str(tmp_path / 'bag'),
                   parameter_overrides=[rclpy.parameter.Parameter('discovery_period',
                                                                  value=0.1)])
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(rec)
    sent = []

    def send(k):
        msg = PoseStamped()
        msg.header.stamp.sec = k
        reliable.publish(msg)
        sent.append(k)
        time.sleep(0.002)

    try:
        assert spin_until(ex, lambda: reliable.get_subscription_count() > 0, 10.0)
        with BackgroundSpinner(ex):
            for k in range(100):
                send(k)
            before = len(sent)          # all of these reached the first subscription
            late = node.create_publisher(PoseStamped, 'r1/pose', qos_profile_sensor_data)
            deadline = time.monotonic() + 10.0
            k = before
            while not rec._sub_best_effort['/r1/pose'] and time.monotonic() < deadline:
                send(k)
                k += 1
            assert rec._sub_best_effort['/r1/pose']
            for _ in range(100):        # across the switch and after
                send(k)
                k += 1
            matched = k
            assert wait_matched([late, reliable])
            for _ in range(100):        # both subscriptions gone but the new one
                send(k)
                k += 1
            deadline = time.monotonic() + 10.0
            while rec.received() < len(sent) - 100 and time.monotonic() < deadline:
                time.sleep(0.05)
            time.sleep(0.3)
        rec.close()
    finally:
        ex.shutdown()
        rec.destroy_node()
        node.destroy_node()
    got = _stamps(tmp_path / 'bag', '/r1/pose')
    assert len(got) == len(set(got)), f'{len(got) - len(set(got))} messages recorded twice'
    assert set(range(before)) <= set(got)             # the old subscription drained
    assert set(range(matched + 50, len(sent))) <= set(got)     # the new one records


def test_latched_topic_resubscribed_records_its_history_once(ctx, tmp_path):
    """A transient local topic whose subscription is replaced (a best-effort transient local
    publisher appears): the new subscription receives the publishers' history again; each
    latched message is in the bag once."""
    from rclpy.qos import ReliabilityPolicy
    node = rclpy.create_node('latched_pubs', context=ctx)
    latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    first = node.create_publisher(Bool, 'formation/estop', latched)
    first.publish(Bool(data=True))
    rec = Recorder(context=ctx, output=str(tmp_path / 'bag'), topics=['formation/estop'],
                   parameter_overrides=[rclpy.parameter.Parameter('discovery_period',
                                                                  value=0.1)])
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(rec)
    try:
        assert spin_until(ex, lambda: rec.counts.get('/formation/estop') == 1, 10.0)
        second = node.create_publisher(Bool, 'formation/estop', QoSProfile(
            depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL,
            reliability=ReliabilityPolicy.BEST_EFFORT))
        second.publish(Bool(data=False))    # before the recorder's new subscription
        assert spin_until(ex, lambda: rec._sub_best_effort['/formation/estop'], 10.0)
        spin_until(ex, lambda: False, 1.0)  # the history reaches the new subscription
        first.publish(Bool(data=True))      # one more from each, after the switch
        second.publish(Bool(data=False))
        assert spin_until(ex, lambda: rec.counts.get('/formation/estop', 0) >= 3, 10.0)
        spin_until(ex, lambda: False, 0.5)
        counts = rec.close()
    finally:
        ex.shutdown()
        rec.destroy_node()
        node.destroy_node()
    # the first publisher's latched message once and its message after the switch; the
    # second's after the switch, and its history if the DDS delivers history to a
    # best-effort reader (Fast DDS does not)
    with BagReader(tmp_path / 'bag') as reader:
        values = [deserialize_message(bytes(m.data), Bool).data
                  for m in reader.messages(['/formation/estop'])]
    assert values.count(True) == 2 and 1 <= values.count(False) <= 2, values
    assert counts['/formation/estop'] == len(values)


def test_take_thread_replacement_skips_the_history_delivered_again(ctx, tmp_path):
    """The take thread's replacement of a transient local subscription by another (reliable:
    the history is delivered to it again) records each latched message once, and drains the
    old subscription once."""
    from std_msgs.msg import Int32
    node = rclpy.create_node('latched_ints', context=ctx)
    pub = node.create_publisher(Int32, 'latched/ints', QoSProfile(
        depth=3, durability=DurabilityPolicy.TRANSIENT_LOCAL))
    for k in range(3):
        pub.publish(Int32(data=k))          # the history: 0, 1, 2
    rec = Recorder(context=ctx, output=str(tmp_path / 'bag'), topics=['latched/ints'])
    try:
        assert poll_until(lambda: rec.counts.get('/latched/ints') == 3, 10.0)
        old = rec._subs['/latched/ints']
        qos = QoSProfile(depth=10, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        cid = rec.writer.add_topic('/latched/ints', 'std_msgs/msg/Int32')
        pub.publish(Int32(data=3))          # may still be in the old one: drained
        rec._subs['/latched/ints'] = rec._taker.add(Int32, '/latched/ints', qos, cid,
                                                    replaces=old)
        assert poll_until(lambda: rec._subs['/latched/ints'].get_publisher_count(), 10.0)
        time.sleep(0.5)                     # the history (1, 2, 3) reaches the new one
        pub.publish(Int32(data=4))
        assert poll_until(lambda: rec.counts.get('/latched/ints') == 5, 10.0)
        time.sleep(0.3)
        counts = rec.close()
    finally:
        rec.destroy_node()
        node.destroy_node()
    assert counts == {'/latched/ints': 5}
    with BagReader(tmp_path / 'bag') as reader:
        assert [deserialize_message(bytes(m.data), Int32).data
                for m in reader.messages(['/latched/ints'])] == [0, 1, 2, 3, 4]


def test_context_shut_down_under_the_take_thread_ends_it_quietly(tmp_path, monkeypatch):
    """Ctrl-C in ``run --record`` shuts the context down before the recorder closes: the
    take thread ends without a traceback or an error, and the bag is finished."""
    import threading
    from std_msgs.msg import Int32
    failures = []
    monkeypatch.setattr(threading, 'excepthook', failures.append)
    context = rclpy.context.Context()
    rclpy.init(context=context, args=[])
    node = rclpy.create_node('shutdown_pub', context=context)
    pub = node.create_publisher(Int32, 'shutdown/ints', 10)
    rec = Recorder(context=context, output=str(tmp_path / 'bag'), topics=['shutdown/ints'])
    try:
        assert poll_until(lambda: pub.get_subscription_count() > 0, 10.0)
        pub.publish(Int32(data=1))
        assert poll_until(lambda: rec.counts.get('/shutdown/ints') == 1, 10.0)
    finally:
        rclpy.try_shutdown(context=context)
    rec._taker._thread.join(timeout=5.0)
    assert not rec._taker._thread.is_alive()
    assert rec._taker.error is None and failures == []
    assert rec.close() == {'/shutdown/ints': 1}
    with BagReader(tmp_path / 'bag') as reader:
        assert reader.topics['/shutdown/ints'].count == 1


def poll_until(predicate, timeout: float) -> bool:
    """Poll ``predicate`` (nothing to spin: the take thread takes) until true or timeout."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return bool(predicate())
