"""The real-time simulator sends the outputs that only viewers read (the Foxglove bridge, a
recorder) after the frame's commands came back, off the pose-to-torque path (issue 16: the
server must not slow the control loop); a reader that may be a control node gets them with
the frame. Same bytes, nothing lost, nothing deferred in lock-step."""

from pathlib import Path
import time

from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter

from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from pbc_formation.nodes import topics as tp
from pbc_formation.nodes.simulator import SimulatorNode

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / 'config' / 'thesis_sim.yaml'
NS = '/t_deferred'


class _Spy:
    """A RawPublisher that logs (attribute, index, bytes) of each publish, then sends."""

    def __init__(self, raw, name, index, log):
        self.raw, self.name, self.index, self.log = raw, name, index, log
        self.subscription_count = raw.subscription_count

    def publish(self, data):
        self.log.append((self.name, self.index, bytes(data)))
        self.raw.publish(data)


def _spy(sim, log):
    fast = sim._fast

    def wrapped(name):
        raw = fast(name)
        if isinstance(raw, list):
            return [_Spy(r, name, i, log) for i, r in enumerate(raw)]
        return _Spy(raw, name, None, log)
    sim._fast = wrapped


def _readers(ctx, lockstep):
    """A simulator and, in the graph: a 'foxglove_bridge' reading sim/energy, wmr1's pose
    and formation/wheel_states; a 'controller' reading wmr1's odometry and the wheel
    states (a topic with a viewer and a control node: not viewer-only)."""
    sim = SimulatorNode(context=ctx, autostart=False, namespace=NS, parameter_overrides=[
        Parameter('config_file', value=str(SIM)), Parameter('lockstep', value=lockstep)])
    viewer = Node('foxglove_bridge', context=ctx, namespace=NS)
    control = Node('controller', context=ctx, namespace=NS)
    for node, cls, name, qos in (
            (viewer, Float64MultiArray, tp.SIM_ENERGY, tp.RELIABLE),
            (viewer, PoseStamped, 'wmr1/pose', tp.SENSOR),
            (viewer, JointState, tp.WHEEL_STATES, tp.RELIABLE),
            (control, Odometry, 'wmr1/odom', tp.RELIABLE),
            (control, JointState, tp.WHEEL_STATES, tp.RELIABLE)):
        node.create_subscription(cls, name, lambda msg: None, qos, raw=True)
    executor = SingleThreadedExecutor(context=ctx)
    for node in (sim, viewer, control):
        executor.add_node(node)
    want = {sim.pub_energy: 1, sim.pub_pose[0]: 1, sim.pub_odom[0]: 1,
            sim.pub_wheel_states: 2}
    deadline = time.monotonic() + 20.0
    while not all(pub.get_subscription_count() == n and
                  len(sim.get_subscriptions_info_by_topic(pub.topic_name)) == n
                  for pub, n in want.items()):
        assert time.monotonic() < deadline, 'the readers did not match'
        executor.spin_once(timeout_sec=0.05)
    return sim, executor, (sim, viewer, control)


def _sent(log):
    return [(name, index) for name, index, _ in log]


def test_viewer_outputs_follow_the_commands(ctx):
    sim, executor, nodes = _readers(ctx, lockstep=False)
    try:
        sim._publish_frame()        # the first frame: everything with it, then classified
        assert sim._pending
        sim._flush()
        only = sim._viewer_only
        assert only[sim.pub_energy] and only[sim.pub_pose[0]]
        assert not only[sim.pub_odom[0]] and not only[sim.pub_wheel_states]
        log = []
        _spy(sim, log)
        sim._publish_frame()
        fr, stamp = sim._pending_frame, sim._pending_stamp
        assert fr is not None and stamp == fr.stamp_ns
        # with the frame: the poses, and what a control node reads
        assert _sent(log) == [('pub_array', None), ('pub_wheel_states', None),
                              ('pub_odom', 0)]
        want_pose = sim._c_pose.encode(fr.x[0], fr.y[0], fr.th[0], stamp)
        want_energy = sim._c_energy.encode(sim.backend.energy)
        n = len(sim.robots)
        for i in range(n - 1):
            sim._hold(i, stamp, 0.1, -0.1)
            assert len(log) == 3, 'sent before every robot answered'
        sim._hold(n - 1, stamp - 1, 0.1, -0.1)      # an older command answers nothing
        assert len(log) == 3
        sim._hold(n - 1, stamp, 0.1, -0.1)
        assert _sent(log)[3:] == [('pub_pose', 0), ('pub_energy', None)]
        assert log[3][2] == bytes(want_pose) and log[4][2] == bytes(want_energy)
        assert not sim._pending
        # a frame nobody answered: its viewers' outputs before the next frame's poses
        del log[:]
        sim._publish_frame()
        sim._advance()
        assert _sent(log) == [
            ('pub_array', None), ('pub_wheel_states', None), ('pub_odom', 0),
            ('pub_pose', 0), ('pub_energy', None),
            ('pub_array', None), ('pub_wheel_states', None), ('pub_odom', 0)]
        # the last frame's go out with the end of the run
        sim._finish()
        assert _sent(log)[8:] == [('pub_pose', 0), ('pub_energy', None)]
    finally:
        executor.shutdown()
        for node in nodes:
            node.destroy_node()


def test_lockstep_sends_everything_with_the_frame(ctx):
    sim, executor, nodes = _readers(ctx, lockstep=True)
    try:
        log = []
        _spy(sim, log)
        for _ in range(2):
            del log[:]
            sim._publish_frame()
            assert not sim._pending
            assert _sent(log) == [('pub_array', None), ('pub_wheel_states', None),
                                  ('pub_odom', 0), ('pub_pose', 0), ('pub_energy', None)]
    finally:
        executor.shutdown()
        for node in nodes:
            node.destroy_node()


def test_feed_taps_the_publishers(ctx):
    """run --foxglove's Feed: the topics a client listens to (the bridge's ``W``), as CDR
    bytes in one batch per send, after (and with) a recorder's tap; nothing else; the
    publishers given back on close."""
    import json
    import socket

    from rclpy.serialization import serialize_message
    from visualization_msgs.msg import MarkerArray

    from pbc_formation.nodes.foxglove import _RECORD, Feed
    node = Node('feed_test', context=ctx, namespace=NS)
    energy = node.create_publisher(Float64MultiArray, '/sim/energy', tp.RELIABLE)
    markers = node.create_publisher(MarkerArray, '/formation/markers', tp.RELIABLE)
    other = node.create_publisher(Float64MultiArray, 'not_served', tp.RELIABLE)
    bag = []
    before = (bag.append, lambda: 1)     # a recorder's tap (nodes/recorder.py)
    markers.tap = before
    ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    theirs.settimeout(10.0)
    feed = Feed(ours)
    try:
        assert sorted(feed.tap([node])) == ['/formation/markers', '/sim/energy']
        kind, ids = theirs.recv(65536).split(b'{', 1)
        assert kind == b'T' and json.loads(b'{' + ids) == feed.ids
        assert 'feed' not in vars(other)
        raw_e, raw_m = tp.RawPublisher(energy), tp.RawPublisher(markers)
        assert raw_e.subscription_count() == 0 and raw_m.subscription_count() == 1
        raw_e.publish(b'\x00\x01\x00\x00unheard')
        raw_m.publish(b'\x00\x01\x00\x00bagged')
        assert feed.batch == [] and bag == [b'\x00\x01\x00\x00bagged']
        theirs.send(b'W' + json.dumps([feed.ids['/sim/energy']]).encode())
        deadline = time.monotonic() + 10.0
        while not feed.listening('/sim/energy'):
            assert time.monotonic() < deadline
            time.sleep(0.01)
        assert raw_e.subscription_count() == 1 and not feed.listening('/formation/markers')
        msg = Float64MultiArray(data=[1.0, 2.5])
        sent = [b'\x00\x01\x00\x00one', b'\x00\x01\x00\x00two', serialize_message(msg)]
        raw_e.publish(sent[0])
        raw_e.publish(sent[1])
        energy.publish(msg)
        raw_m.publish(b'\x00\x01\x00\x00bagged again')
        assert len(feed.batch) == 3 and bag[-1] == b'\x00\x01\x00\x00bagged again'
        feed.send()
        data = theirs.recv(1 << 20)
        assert data[:1] == b'D' and feed.batch == []
        got, at = [], 1
        while at < len(data):
            cid, n = _RECORD.unpack_from(data, at)
            at += _RECORD.size
            got.append((cid, data[at:at + n]))
            at += n
        assert got == [(feed.ids['/sim/energy'], d) for d in sent]
    finally:
        feed.close()
    assert 'publish' not in vars(energy) and 'tap' not in vars(energy)
    assert markers.tap is before and 'feed' not in vars(markers)
    assert theirs.recv(65536) == b''          # the feed's end is shut
    theirs.close()
    node.destroy_node()
