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
