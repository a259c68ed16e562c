"""Fleet-level wheel states (``formation/wheel_states``, ``velocity.topic: fleet``).

* the codec's bytes are the message rclpy serializes; its wheel speeds are those of
  ``core.drive.wheel_speeds`` and decode back to (v, w) to rounding; a message in another
  robot order is read by name; missing or duplicate robots, lengths that differ, non-finite
  or out-of-range speeds are rejected;
* a controller on the wheel-state topic commands the torques of a controller on per-robot
  odometry for the same frame, and counts a bad wheel-state message without acting on it;
* a lock-step run on either velocity topic gives the same phi series (to rounding) and the
  same t_conv.
"""

from pathlib import Path
import time

import numpy as np
import pytest
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.serialization import serialize_message

from geometry_msgs.msg import PoseArray
from nav_msgs.msg import Odometry
from sensor_msgs.msg import JointState

from pbc_formation.core.drive import wheel_speeds
from pbc_formation.nodes.msgs.limits import MessageError
from pbc_formation.nodes.msgs.odometry import odometry_msg
from pbc_formation.nodes.msgs.poses import pose_array_msg
from pbc_formation.nodes.msgs.wheels import FleetWheelStateCodec, fleet_wheel_msg
from pbc_formation.nodes import topics as tp
from pbc_formation.nodes.bringup import run_suite

SIM = Path(__file__).resolve().parents[1] / 'config' / 'thesis_sim.yaml'


def test_codec_matches_rclpy_and_the_drive_geometry():
    rng = np.random.default_rng(3)
    for n in (3, 40):
        robots = [f'r{i}' for i in range(n)]
        r_w, c = rng.uniform(0.02, 0.05, n), rng.uniform(0.08, 0.15, n)
        codec = FleetWheelStateCodec(robots, r_w, c)
        v, w = rng.normal(size=n), rng.normal(size=n)
        stamp = 1_234_567_890_123
        ours = codec.encode(v.tolist(), w.tolist(), stamp)
        om_l, om_r = wheel_speeds(v, w, r_w, c)
        theirs = serialize_message(fleet_wheel_msg(robots, om_l, om_r, stamp, 'velocity'))
        assert len(ours) <= len(theirs)     # the CDR length (test_interop.py)
        for raw in (ours, theirs):
            s, got_v, got_w = codec.decode(raw)
            assert s == stamp
            np.testing.assert_allclose(got_v, v, rtol=1e-12, atol=1e-15)
            np.testing.assert_allclose(got_w, w, rtol=1e-12, atol=1e-15)
        # another robot order: read by name
        other = FleetWheelStateCodec(robots[::-1], r_w[::-1], c[::-1])
        s, got_v, _ = other.decode(ours)
        np.testing.assert_allclose(got_v, v[::-1], rtol=1e-12, atol=1e-15)


def test_codec_rejects_what_it_cannot_read():
    codec = FleetWheelStateCodec(['a', 'b'], [0.03], [0.1])

    def reason(msg):
        with pytest.raises(MessageError) as err:
            codec.decode(serialize_message(msg))
        return err.value.reason
    assert reason(fleet_wheel_msg(['a'], [1.0], [1.0], 5, 'velocity')) == 'malformed'
    assert reason(fleet_wheel_msg(['a', 'b', 'a'], [1.0] * 3, [1.0] * 3, 5, 'velocity')) == \
        'malformed'
    msg = fleet_wheel_msg(['a', 'b'], [1.0] * 2, [1.0] * 2, 5, 'velocity')
    msg.velocity = msg.velocity[:3]
    assert reason(msg) == 'malformed'
    assert reason(fleet_wheel_msg(['a', 'b'], [1.0, float('nan')], [1.0] * 2,
                                  5, 'velocity')) == 'non_finite'
    assert reason(fleet_wheel_msg(['a', 'b'], [1e6, 0.0], [1e6, 0.0], 5, 'velocity')) == \
        'out_of_range'
    msg = fleet_wheel_msg(['a', 'b'], [1.0] * 2, [1.0] * 2, 5, 'velocity')
    msg.header.stamp.sec = -1
    assert reason(msg) == 'malformed'


def _spin_until(ex, predicate, timeout=10.0):
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, 'timed out'
        ex.spin_once(timeout_sec=0.02)


def test_controller_on_wheel_states_commands_what_odometry_gives(ctx):
    from pbc_formation.nodes.controller import ControllerNode
    common = [Parameter('config_file', value=str(SIM))]
    odom = ControllerNode('ctrl_odom', context=ctx, namespace='/o', parameter_overrides=common + [
        Parameter('velocity.topic', value='per_robot'), Parameter('torque_output', value='fleet')])
    fleet = ControllerNode('ctrl_fleet', context=ctx, namespace='/f',
                           parameter_overrides=common + [
                               Parameter('velocity.topic', value='fleet'),
                               Parameter('torque_output', value='fleet')])
    nodes = [odom, fleet]
    try:
        assert odom.sub_wheel_states is None and len(odom.sub_odom) == 4
        assert fleet.sub_odom == [] and fleet.sub_wheel_states is not None
        probe = Node('probe', context=ctx)
        nodes.append(probe)
        got = {'o': [], 'f': []}
        for ns in got:
            probe.create_subscription(JointState, f'/{ns}/{tp.FLEET_TORQUES}',
                                      lambda m, ns=ns: got[ns].append(m), tp.RELIABLE)
        robots = odom.robots
        pose = {ns: probe.create_publisher(PoseArray, f'/{ns}/{tp.POSE_ARRAY}', tp.RELIABLE)
                for ns in got}
        pub_odom = [probe.create_publisher(Odometry, f'/o/{r}/odom', tp.RELIABLE)
                    for r in robots]
        pub_states = probe.create_publisher(JointState, f'/f/{tp.WHEEL_STATES}', tp.RELIABLE)
        ex = SingleThreadedExecutor(context=ctx)
        for node in nodes:
            ex.add_node(node)
        _spin_until(ex, lambda: all(p.get_subscription_count() for p in pub_odom) and
                    pub_states.get_subscription_count() and
                    all(p.get_subscription_count() for p in pose.values()) and
                    odom.pub_fleet.get_subscription_count() and
                    fleet.pub_fleet.get_subscription_count())
        fl = fleet.cfg.fleet
        x, y, th = [0.3, 1.4, 1.1, -0.2], [-0.1, 0.2, 1.3, 0.9], [0.1, -0.4, 2.0, -2.5]
        v, w = [0.2, -0.1, 0.05, 0.3], [0.5, -0.2, 1.0, 0.0]
        stamp = time.time_ns()
        # a bad message first: counted, no step
        pub_states.publish(fleet_wheel_msg(robots[:3], [0.0] * 3, [0.0] * 3, stamp, 'velocity'))
        for k in range(3):
            s = stamp + k * 4_166_667
            for ns in got:
                pose[ns].publish(pose_array_msg(x, y, th, s))
            for i, r in enumerate(robots):
                pub_odom[i].publish(odometry_msg(r, x[i], y[i], th[i], v[i], w[i], s))
            om_l, om_r = wheel_speeds(np.array(v), np.array(w), fl.wheel_radius, fl.half_track)
            pub_states.publish(fleet_wheel_msg(robots, om_l, om_r, s, 'velocity'))
        _spin_until(ex, lambda: len(got['o']) == 3 and len(got['f']) == 3)
        assert fleet.rejected_by['malformed'] == 1
        assert odom.backend.steps == fleet.backend.steps == 3
        for a, b in zip(got['o'], got['f']):
            np.testing.assert_allclose(a.effort, b.effort, rtol=1e-9, atol=1e-12)
            assert a.header.stamp == b.header.stamp
    finally:
        for node in nodes:
            node.destroy_node()


def test_lockstep_on_either_velocity_topic_gives_the_same_run(ctx):
    per, (t1, phi1) = run_suite(SIM, context=ctx, duration=13.0, velocities='per_robot')
    fl, (t2, phi2), suite = run_suite(SIM, context=ctx, duration=13.0, velocities='fleet',
                                      keep_suite=True)
    try:
        assert suite.controller.sub_odom == [] and suite.controller.sub_wheel_states
    finally:
        suite.close()
    assert per['lockstep_timeouts'] == fl['lockstep_timeouts'] == 0
    assert fl['rejected_inputs'] == fl['stale_inputs'] == 0
    assert np.array_equal(t1, t2)
    # the wheel-speed round trip rounds (v, w) at 1e-16; near convergence phi is ~1e-4 of
    # its start and the difference grows to ~1e-8 relative (the suite vs simulate: 1.7e-7)
    np.testing.assert_allclose(phi2, phi1, rtol=1e-6, atol=0)
    assert per['t_conv'] == fl['t_conv'] == pytest.approx(12.4125)


def test_auto_velocity_topic_follows_the_torque_rule():
    assert tp.torque_mode('auto', tp.PER_ROBOT_TORQUES_MAX) == (True, False)
    assert tp.torque_mode('auto', tp.PER_ROBOT_TORQUES_MAX + 1) == (False, True)


def test_one_process_lockstep_run_defaults_to_the_fleet_messages(ctx):
    _, _, suite = run_suite(SIM, context=ctx, duration=0.1, keep_suite=True)
    try:
        ctrl = suite.controller
        assert ctrl.sub_odom == [] and ctrl.sub_wheel_states is not None
        assert ctrl.pub_torque == [] and ctrl.pub_fleet is not None
        assert all(d.fleet_input for d in suite.drivers)
    finally:
        suite.close()
