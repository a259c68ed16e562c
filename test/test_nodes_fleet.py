"""Fleet-level wheel torques (``formation/wheel_torques``): codec, driver input, bring-up.

* the codec's bytes are the message rclpy serializes, and a driver reads its own pair from
  our bytes, from rclpy's (uninitialised CDR padding) and from another robot order;
* drivers on the fleet topic send the same wheel commands as drivers on per-robot topics
  (same requests, over DDS), and reject (count, never pass on) a fleet message without their
  robot, with names and efforts of different lengths or with NaN for their robot;
* a lock-step run with fleet torques gives the identical phi series (hence t_conv) as with
  per-robot torques.
"""

import math
from pathlib import Path
import time

import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.serialization import serialize_message

from sensor_msgs.msg import JointState

from pbc_formation.nodes.msgs import cdr
from pbc_formation.nodes.msgs.limits import MessageError
from pbc_formation.nodes.msgs.wheels import (FleetWheelCodec, fleet_wheel_msg, wheel_efforts,
                                             wheel_msg)
from pbc_formation.nodes import topics as tp
from pbc_formation.nodes.bringup import run_suite
from pbc_formation.nodes.driver import DriverNode

SIM = Path(__file__).resolve().parents[1] / 'config' / 'thesis_sim.yaml'
ROBOTS = ['wmr1', 'wmr2', 'wmr3']


def _decode_all(codec, raw):
    """(stamp_ns, tau_L (N,), tau_R (N,)) of every robot of ``codec``, by ``decode_robot``."""
    pairs = [codec.decode_robot(raw, robot) for robot in codec.robots]
    assert len({p[0] for p in pairs}) == 1
    return pairs[0][0], np.array([p[1] for p in pairs]), np.array([p[2] for p in pairs])


def test_fleet_codec_matches_rclpy_and_reads_foreign_layouts():
    rng = np.random.default_rng(1)
    for n in (3, 40):
        robots = [f'r{i}' for i in range(n)]
        codec = FleetWheelCodec(robots)
        tl, tr = rng.normal(size=n), rng.normal(size=n)
        stamp = 1_234_567_890_123
        ours = codec.encode(tl, tr, stamp)
        theirs = serialize_message(fleet_wheel_msg(robots, tl, tr, stamp))
        assert len(ours) <= len(theirs)     # the CDR length (test_interop.py)
        for raw in (ours, theirs):
            s, got_l, got_r = _decode_all(codec, raw)
            assert s == stamp
            assert got_l.tolist() == tl.tolist() and got_r.tolist() == tr.tolist()
        # another controller's robot order: looked up by name
        other = FleetWheelCodec(robots[::-1])
        assert other.decode_robot(ours, 'r1') == (stamp, tl[1], tr[1])
        with pytest.raises(MessageError, match='no zz/left'):
            codec.decode_robot(ours, 'zz')
    # a robot's joint listed twice is ambiguous: rejected; invalid stamps too
    msg = fleet_wheel_msg(['a', 'b', 'a'], [0.1] * 3, [0.2] * 3, 5)
    with pytest.raises(MessageError, match='twice'):
        FleetWheelCodec(['a', 'b']).decode_robot(serialize_message(msg), 'a')
    assert FleetWheelCodec(['a', 'b']).decode_robot(serialize_message(msg), 'b')[1] == 0.1
    msg = fleet_wheel_msg(['a', 'b'], [0.1] * 2, [0.2] * 2, 5)
    msg.header.stamp.sec = -1
    with pytest.raises(MessageError, match='stamp'):
        FleetWheelCodec(['a', 'b']).decode_robot(serialize_message(msg), 'a')


def test_layout_ignores_stale_bytes_in_padding_and_tail(monkeypatch):
    """rclpy's serializer leaves CDR padding and the buffer past the data uninitialised:
    they may hold bytes of an earlier message (a template's tail once held a sentinel number
    of an earlier template, in 1 of 3 runs of the 40-robot codec in one process). The layout
    locates its numbers by its walk of the data bytes, zeroes the padding and drops the
    tail (the padding: test_interop.py, where rclpy leaves it uninitialised)."""
    real = cdr.serialize_message
    stale = FleetWheelCodec(['a']).encode([1.0], [2.0], 3)     # an earlier message

    def dirty(msg):
        return real(msg) + stale      # a tail past the data with stale numbers
    robots = [f'r{i}' for i in range(40)]
    clean = FleetWheelCodec(robots)
    monkeypatch.setattr(cdr, 'serialize_message', dirty)
    codec = FleetWheelCodec(robots)
    monkeypatch.setattr(cdr, 'serialize_message', real)
    assert codec.size == clean.size      # the tail past the CDR data is not kept
    tl, tr = np.arange(40.0), -np.arange(40.0)
    enc = codec.encode(tl, tr, 7)
    assert enc == clean.encode(tl, tr, 7)
    assert _decode_all(codec, enc)[1].tolist() == tl.tolist()


class FleetBench:
    """Drivers for ROBOTS on the fleet topic and on per-robot topics, and a probe node."""

    def __init__(self, ctx):
        common = [Parameter('robots', value=ROBOTS), Parameter('gear_ratio', value=[10.0]),
                  Parameter('control_rate', value=240.0),
                  Parameter('driver.torque_constant', value=0.05),
                  Parameter('driver.current_limit', value=1.0)]
        # external clock, never ticked: no watchdog zeros between the test's messages
        self.fleet = [DriverNode(context=ctx, namespace=f'/a/{r}', external_clock=True,
                                 parameter_overrides=common + [
                                     Parameter('torque_input', value='fleet')])
                      for r in ROBOTS]
        self.single = [DriverNode(context=ctx, namespace=f'/b/{r}', external_clock=True,
                                  parameter_overrides=common + [
                                      Parameter('torque_input', value='per_robot')])
                       for r in ROBOTS]
        self.node = rclpy.create_node('fleet_probe', context=ctx)
        self.cmds = {}
        for ns in ('a', 'b'):
            for r in ROBOTS:
                self.cmds[ns, r] = []
                self.node.create_subscription(
                    JointState, f'/{ns}/{r}/wheel_cmd',
                    lambda m, k=(ns, r): self.cmds[k].append(wheel_efforts(m)), tp.RELIABLE)
        self.pub_fleet = self.node.create_publisher(JointState, '/a/formation/wheel_torques',
                                                    tp.RELIABLE)
        self.pub_robot = [self.node.create_publisher(JointState, f'/b/{r}/wheel_torques',
                                                     tp.RELIABLE) for r in ROBOTS]
        self.codec = FleetWheelCodec(ROBOTS)
        self.executor = SingleThreadedExecutor(context=ctx)
        for nd in self.fleet + self.single + [self.node]:
            self.executor.add_node(nd)
        self.wait(lambda: self.pub_fleet.get_subscription_count() == len(ROBOTS) and
                  all(p.get_subscription_count() > 0 for p in self.pub_robot) and
                  all(d.pub_cmd.get_subscription_count() > 0
                      for d in self.fleet + self.single))

    def wait(self, predicate, timeout=10.0):
        deadline = time.monotonic() + timeout
        while not predicate():
            assert time.monotonic() < deadline, 'timed out'
            self.executor.spin_once(timeout_sec=0.02)

    def count(self, ns):
        return sum(len(self.cmds[ns, r]) for r in ROBOTS)

    def close(self):
        self.executor.shutdown()
        for nd in self.fleet + self.single + [self.node]:
            nd.destroy_node()


@pytest.fixture
def fleet(ctx):
    b = FleetBench(ctx)
    try:
        yield b
    finally:
        b.close()


def test_fleet_input_gives_the_same_wheel_commands_as_per_robot(fleet):
    rng = np.random.default_rng(5)
    for k in range(6):
        stamp = 1_000_000_000 + k * 4_166_667
        tl, tr = rng.normal(scale=0.6, size=3), rng.normal(scale=0.6, size=3)   # some saturate
        n_a, n_b = fleet.count('a'), fleet.count('b')
        # our CDR bytes and an rclpy-serialized message object, alternately
        fleet.pub_fleet.publish(fleet_wheel_msg(ROBOTS, tl, tr, stamp) if k % 2 else
                                fleet.codec.encode(tl, tr, stamp))
        for i, pub in enumerate(fleet.pub_robot):
            pub.publish(wheel_msg(tl[i], tr[i], stamp))
        fleet.wait(lambda: fleet.count('a') == n_a + 3 and fleet.count('b') == n_b + 3)
    for r in ROBOTS:
        assert fleet.cmds['a', r] == fleet.cmds['b', r]     # bit for bit, stamps included
    assert sum(d.saturated for d in fleet.fleet) > 0
    assert sum(d.saturated for d in fleet.fleet) == sum(d.saturated for d in fleet.single)


def test_bad_fleet_messages_are_rejected_and_never_reach_the_wheel(fleet):
    d1, d2, d3 = fleet.fleet
    bad = []
    # without wmr3
    bad.append(fleet_wheel_msg(ROBOTS[:2], [0.1, 0.1], [0.1, 0.1], 1))
    # names and efforts of different lengths
    msg = fleet_wheel_msg(ROBOTS, [0.1] * 3, [0.1] * 3, 2)
    msg.effort = msg.effort[:5]
    bad.append(msg)
    # NaN for wmr2 (our own byte layout: the fast path)
    bad_raw = fleet.codec.encode([0.1, math.nan, 0.1], [0.1, 0.1, 0.1], 3)
    before = [d.rejected for d in fleet.fleet]
    for msg in bad:
        fleet.pub_fleet.publish(msg)
    fleet.pub_fleet.publish(bad_raw)
    # wmr1: lengths; wmr2: lengths + its NaN; wmr3: not in the first + lengths
    want = [1, 2, 2]
    fleet.wait(lambda: [d.rejected - b for d, b in zip(fleet.fleet, before)] == want)
    # accepted: wmr1 and wmr2 the first message, wmr1 and wmr3 the third
    fleet.wait(lambda: [len(fleet.cmds['a', r]) for r in ROBOTS] == [2, 1, 1])
    fleet.executor.spin_once(timeout_sec=0.1)
    assert [len(fleet.cmds['a', r]) for r in ROBOTS] == [2, 1, 1]
    for r in ROBOTS:
        assert all(math.isfinite(a) and math.isfinite(b) for _, a, b in fleet.cmds['a', r])
    assert [s for s, _, _ in fleet.cmds['a', 'wmr2']] == [1]


def test_lockstep_with_fleet_torques_is_identical_to_per_robot(ctx):
    per, (t1, phi1) = run_suite(SIM, context=ctx, duration=2.0, torques='per_robot')
    fl, (t2, phi2), suite = run_suite(SIM, context=ctx, duration=2.0, torques='fleet',
                                      keep_suite=True)
    try:
        assert suite.controller.pub_torque == [] and suite.controller.pub_fleet is not None
        assert all(d.fleet_input for d in suite.drivers)
    finally:
        suite.close()
    assert per['lockstep_timeouts'] == fl['lockstep_timeouts'] == 0
    assert fl['rejected_inputs'] == 0
    assert np.array_equal(t1, t2) and np.array_equal(phi1, phi2)
    assert per['t_conv'] == fl['t_conv'] and per['phi_final'] == fl['phi_final']


def test_auto_mode_switches_at_the_documented_fleet_size():
    assert tp.torque_mode('auto', tp.PER_ROBOT_TORQUES_MAX) == (True, False)
    assert tp.torque_mode('auto', tp.PER_ROBOT_TORQUES_MAX + 1) == (False, True)
    assert tp.torque_mode('both', 4) == (True, True)
    assert tp.torque_mode('fleet', 4) == (False, True)
