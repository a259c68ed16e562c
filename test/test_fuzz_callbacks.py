"""Hypothesis fuzzing of every message callback of the nodes (issue 6, bad input).

Real node objects in a test Context; serialized messages (rclpy.serialization, as the
raw=True subscriptions receive them) go straight into the callbacks, 1000 examples per entry
point, derandomized (CI is reproducible). The publishers are replaced by recorders, whose
messages are decoded. For each example an oracle applies the documented semantics
(docs/nodes.md, "Input validation"; :class:`pbc_formation.nodes.msgs.limits.
InputLimits`) and the test asserts: no exception escapes a callback; a message is rejected
exactly when the oracle says so, and then counted (total and by reason) and nothing is
published for it; every published torque is finite (and, from the driver, within its motor
model's limits); the counts appear in the node's ``formation/diagnostics`` status.
"""

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rclpy.parameter import Parameter
from rclpy.serialization import deserialize_message, serialize_message

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Pose, PoseArray, PoseStamped
from nav_msgs.msg import Odometry
from sensor_msgs.msg import JointState

from pbc_formation.nodes.msgs.limits import REJECT_REASONS
from pbc_formation.nodes.msgs.poses import PoseArrayCodec
from pbc_formation.nodes.msgs.wheels import WHEEL_NAMES, wheel_msg
from pbc_formation.nodes.controller import ControllerNode
from pbc_formation.nodes.driver import DriverNode
from pbc_formation.nodes.simulator import SimulatorNode

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / 'config' / 'thesis_sim.yaml'
N = 4
PERIOD = int(round(1e9 / 240.0))
NS = 1_000_000_000
FUZZ = settings(max_examples=1000, deadline=None, derandomize=True, database=None,
                suppress_health_check=list(HealthCheck))
nan, inf = math.nan, math.inf

# -- strategies -----------------------------------------------------------------------------
WILD = st.sampled_from([nan, inf, -inf, 1e300, -1e300, 1000.5, -2e3, 5e-324, -0.0, 999.0])
ANY_FLOAT = st.floats(allow_nan=True, allow_infinity=True)


def _mostly(ok, bad, p_bad=0.1):
    """``ok`` most of the time, else ``bad`` (one_of picks a branch uniformly; flatmap would
    build a strategy per draw, several times slower)."""
    return st.one_of(*([ok] * max(1, round((1 - p_bad) / p_bad))), bad)


COORD = st.one_of(st.floats(-5.0, 5.0), WILD, ANY_FLOAT)
Z = st.one_of(st.just(0.0), st.floats(-1.0, 1.0), st.sampled_from([nan, inf]))
SCALE = st.sampled_from([1.0, 1.005, 0.995, 1.02, 0.9, 0.5, 2.0, 0.0, nan, inf, 1e300])


def _yaw_q(th, s=1.0):
    return 0.0, 0.0, s * math.sin(th / 2), s * math.cos(th / 2)


def _tilted_q(v, s):
    v = np.asarray(v) + [0.0, 0.0, 0.0, 1e-3]
    return tuple(float(q) for q in v / np.linalg.norm(v) * s)


ANGLE = st.floats(-math.pi, math.pi)
QUATERNION = st.one_of(
    st.builds(_yaw_q, ANGLE, SCALE),                                   # scaled, zero
    st.builds(_tilted_q, st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4), SCALE),
    st.tuples(ANY_FLOAT, ANY_FLOAT, ANY_FLOAT, ANY_FLOAT))             # anything
# valid planar poses most of the time, else any mix of wild coordinates and quaternions
VALID_POSE = st.builds(lambda x, y, th, s: (x, y, 0.0, _yaw_q(th, s)), st.floats(-5.0, 5.0),
                       st.floats(-5.0, 5.0), ANGLE, st.sampled_from([1.0] * 6 + [1.005]))
POSE = _mostly(VALID_POSE, st.tuples(COORD, COORD, Z, QUATERNION), 0.05)
FRAME = st.sampled_from(['world'] * 40 + ['', 'map', 'World', 'world ', 'wmr1/base_link'])
STAMP_KIND = st.sampled_from(['next'] * 40 + ['same', 'older', 'future', 'max_sec',
                                              'bad_nsec', 'negative', 'skip'])


def _pose(p, out):
    x, y, z, (qx, qy, qz, qw) = p
    out.position.x, out.position.y, out.position.z = x, y, z
    o = out.orientation
    o.x, o.y, o.z, o.w = qx, qy, qz, qw
    return out


def _pose_ok(p, lim) -> bool:
    x, y, z, q = p
    if not all(math.isfinite(v) for v in (x, y, z, *q)):
        return False
    norm = math.sqrt(sum(v * v for v in q))
    return abs(x) <= lim.max_position and abs(y) <= lim.max_position and \
        abs(norm - 1.0) <= lim.quaternion_tolerance


class Clock:
    """Stamps for the examples: a frame counter, and the node's last frame and clock."""

    def __init__(self, node):
        self.node = node
        self.base = node.get_clock().now().nanoseconds - 3600 * NS
        self.k = 0

    def next_frame(self, step: int) -> int:
        self.k += step
        return self.base + self.k * PERIOD

    def stamp(self, kind: str, step: int):
        """(sec, nanosec) of a stamp of ``kind``."""
        last = self.node.assembler.last_ns
        ref = self.base + self.k * PERIOD if last is None else last
        ns = {'next': lambda: self.next_frame(step), 'same': lambda: ref,
              'older': lambda: ref - step * PERIOD,
              'future': lambda: self.node.get_clock().now().nanoseconds + (10 + step) * NS,
              'skip': lambda: self.next_frame(1000 * step)}.get(kind)
        if ns is not None:
            v = ns()
            return v // NS, v % NS
        if kind == 'max_sec':
            return 2**31 - 1, 0
        if kind == 'bad_nsec':
            return (self.base + self.k * PERIOD) // NS, NS + step
        return -step, 0                                    # negative

    def stamp_ok(self, sec: int, nsec: int) -> bool:
        if sec < 0 or not 0 <= nsec < NS:
            return False
        ns = sec * NS + nsec
        last = self.node.assembler.last_ns
        if last is not None and ns <= last:
            return False
        return ns <= self.node.get_clock().now().nanoseconds + self.node.limits.max_future_ns


class Recorder:
    """Stands in for a publisher: keeps what is published."""

    def __init__(self):
        self.sent = []

    def publish(self, msg):
        self.sent.append(msg)

    def get_subscription_count(self):
        return 1


def _decode(msg, msg_type):
    return deserialize_message(msg, msg_type) if isinstance(msg, bytes) else msg


def _torques(recorders):
    out = []
    for rec in recorders:
        for raw in rec.sent:
            js = _decode(raw, JointState)
            out.append(list(js.effort))
        rec.sent.clear()
    return out


def _status(recorder, name):
    msg = _decode(recorder.sent[-1], DiagnosticArray)
    st_, = [s for s in msg.status if s.name == name]
    return {kv.key: kv.value for kv in st_.values}


def _check_counts(node, expected_rejected):
    assert node.rejected == expected_rejected
    assert sum(node.rejected_by.values()) - node.rejected_by.get('non_finite_output', 0) == \
        node.rejected
    assert set(node.rejected_by) >= set(REJECT_REASONS)


def _controller(ctx, **overrides):
    params = [Parameter('config_file', value=str(SIM))] + [
        Parameter(k, value=v) for k, v in overrides.items()]
    node = ControllerNode(context=ctx, parameter_overrides=params)
    node.pub_torque = [Recorder() for _ in node.pub_torque]
    node.pub_theta, node.pub_energy = Recorder(), Recorder()
    node.pub_diag, node.pub_markers = Recorder(), Recorder()
    return node


def _controller_diagnostics(node, expected):
    _check_counts(node, expected)
    assert node.rejected_by['non_finite_output'] == 0
    node.publish_diagnostics(0, np.zeros(N), np.zeros(N))
    d = _status(node.pub_diag, 'pbc_formation/controller')
    assert int(d['rejected_inputs']) == expected
    for reason in REJECT_REASONS:
        assert int(d[f'rejected.{reason}']) == node.rejected_by[reason]


# -- controller -----------------------------------------------------------------------------
def test_fuzz_controller_pose_array(ctx):
    node = _controller(ctx, **{'velocity.source': 'differentiate'})
    clock = Clock(node)
    tally = {'rejected': 0, 'frames': 0}

    @FUZZ
    @given(count=st.sampled_from([N] * 40 + [0, 1, N - 1, N + 1, 3 * N]),
           poses=st.lists(POSE, min_size=N, max_size=N), frame=FRAME,
           kind=STAMP_KIND, step=st.integers(1, 3))
    def example(count, poses, frame, kind, step):
        msg = PoseArray()
        msg.header.frame_id = frame
        sec, nsec = clock.stamp(kind, step)
        msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nsec
        poses = (poses * 3)[:count]
        msg.poses = [_pose(p, Pose()) for p in poses]
        ok = count == N and frame == 'world' and clock.stamp_ok(sec, nsec) and \
            all(_pose_ok(p, node.limits) for p in poses)
        node._on_pose_array(serialize_message(msg))
        tally['rejected'] += not ok
        sent = _torques(node.pub_torque)
        assert len(sent) == (N if ok else 0)
        assert all(len(e) == 2 and all(math.isfinite(t) for t in e) for e in sent)
        tally['frames'] += ok

    example()
    assert node.backend.steps == tally['frames'] > 100
    _controller_diagnostics(node, tally['rejected'])
    node.destroy_node()


def test_fuzz_controller_per_robot_poses(ctx):
    node = _controller(ctx, pose_input='per_robot', **{'velocity.source': 'differentiate'})
    clock = Clock(node)
    tally = {'rejected': 0, 'frames': 0}

    @FUZZ
    @given(poses=st.lists(POSE, min_size=N, max_size=N),
           frames=st.lists(FRAME, min_size=N, max_size=N),
           kinds=st.lists(st.sampled_from(['frame'] * 60 + ['same', 'older', 'future',
                                                            'bad_nsec', 'negative', 'half']),
                          min_size=N, max_size=N),
           order=st.permutations(range(N)), step=st.integers(1, 3))
    def example(poses, frames, kinds, order, step):
        s = clock.next_frame(step)
        all_ok = True
        for i in order:
            kind = kinds[i]
            if kind == 'frame':
                sec, nsec = s // NS, s % NS
            elif kind == 'half':
                sec, nsec = (s + PERIOD // 2) // NS, (s + PERIOD // 2) % NS
            else:
                sec, nsec = clock.stamp(kind, step)
            msg = PoseStamped()
            msg.header.frame_id = frames[i]
            msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nsec
            _pose(poses[i], msg.pose)
            ok = frames[i] == 'world' and clock.stamp_ok(sec, nsec) and \
                _pose_ok(poses[i], node.limits)
            before = node.rejected
            node._on_pose(i, serialize_message(msg))
            assert node.rejected - before == (not ok)
            tally['rejected'] += not ok
            all_ok &= ok and kind == 'frame'
        sent = _torques(node.pub_torque)
        assert len(sent) == (N if all_ok else 0)
        assert all(math.isfinite(t) for e in sent for t in e)
        tally['frames'] += all_ok

    example()
    assert node.backend.steps == tally['frames'] > 50
    _controller_diagnostics(node, tally['rejected'])
    node.destroy_node()


TWIST = _mostly(st.tuples(st.floats(-2.0, 2.0), st.floats(-5.0, 5.0)),
                st.tuples(st.one_of(WILD, ANY_FLOAT, st.floats(-60, 60)),
                          st.one_of(WILD, ANY_FLOAT, st.floats(-120, 120))), 0.08)


def test_fuzz_controller_odometry(ctx):
    node = _controller(ctx)                          # velocity.source: plant (the file's)
    assert node.assembler.need_twist
    clock = Clock(node)
    lim = node.limits
    tally = {'rejected': 0, 'frames': 0}
    codec = PoseArrayCodec(N)

    @FUZZ
    @given(twists=st.lists(TWIST, min_size=N, max_size=N),
           kinds=st.lists(st.sampled_from(['frame'] * 60 + ['same', 'older', 'future',
                                                            'bad_nsec', 'half']),
                          min_size=N, max_size=N),
           child=st.sampled_from(['wmr1/base_link', 'base_link', '', 'wmr9/base_link']),
           order=st.permutations(range(N)), step=st.integers(1, 3))
    def example(twists, kinds, child, order, step):
        s = clock.next_frame(step)
        node._on_pose_array(codec.encode(np.linspace(0, 1, N), np.zeros(N), np.zeros(N), s))
        all_ok = True
        for i in order:
            kind = kinds[i]
            if kind == 'frame':
                stamp = s
            elif kind == 'half':
                stamp = s + PERIOD // 2
            else:
                sec, nsec = clock.stamp(kind, step)
                stamp = None
            msg = Odometry()
            msg.header.frame_id = 'world'
            msg.child_frame_id = child
            if stamp is not None:
                sec, nsec = stamp // NS, stamp % NS
            msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nsec
            v, w = twists[i]
            msg.twist.twist.linear.x, msg.twist.twist.angular.z = v, w
            ok = math.isfinite(v) and math.isfinite(w) and abs(v) <= lim.max_speed and \
                abs(w) <= lim.max_yaw_rate and clock.stamp_ok(sec, nsec)
            before = node.rejected
            node._on_odom(i, serialize_message(msg))
            assert node.rejected - before == (not ok)
            tally['rejected'] += not ok
            all_ok &= ok and kind == 'frame'
        sent = _torques(node.pub_torque)
        assert len(sent) == (N if all_ok else 0)
        assert all(math.isfinite(t) for e in sent for t in e)
        tally['frames'] += all_ok

    example()
    assert node.backend.steps == tally['frames'] > 100
    _controller_diagnostics(node, tally['rejected'])
    node.destroy_node()


# -- driver and simulator: JointState inputs -----------------------------------------------
NAMES = st.sampled_from([
    ['left_wheel', 'right_wheel']] * 10 + [['right_wheel', 'left_wheel'],
                                           ['left_wheel', 'right_wheel', 'caster'],
                                           ['left_wheel'], [], ['left', 'right'],
                                           ['left_wheel', 'left_wheel'],
                                           ['left_wheel', 'right_wheel', 'right_wheel'],
                                           ['Left_wheel', 'right_wheel']])
EFFORT = _mostly(st.floats(-3.0, 3.0),
                 st.one_of(WILD, ANY_FLOAT, st.floats(-1e6, 1e6)), 0.3)


@st.composite
def joint_states(draw):
    names = draw(NAMES)
    n_eff = draw(st.sampled_from([len(names)] * 8 + [0, 1, 2, 3]))
    msg = JointState()
    msg.name = names
    msg.effort = [draw(EFFORT) for _ in range(n_eff)]
    msg.position = [draw(ANY_FLOAT) for _ in range(draw(st.integers(0, 3)))]
    sec = draw(st.sampled_from([5] * 10 + [-1, 2**31 - 1]))
    nsec = draw(st.sampled_from([0, 123, NS - 1, NS, 2**32 - 1]))
    msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nsec
    return msg


def _joint_ok(msg):
    names, eff = list(msg.name), list(msg.effort)
    st_ = msg.header.stamp
    if len(names) != len(eff) or any(names.count(w) != 1 for w in WHEEL_NAMES):
        return None
    tl, tr = eff[names.index('left_wheel')], eff[names.index('right_wheel')]
    if not (math.isfinite(tl) and math.isfinite(tr)) or st_.sec < 0 or st_.nanosec >= NS:
        return None
    return tl, tr


GEAR, KT, I_MAX, WHEEL_LIMIT = 51.0, 0.02, 2.0, 1.5     # binding: 1.5 N m at the wheel


def test_fuzz_driver_wheel_torques(ctx):
    node = DriverNode(context=ctx, namespace='/fleet/wmr2', external_clock=True,
                      parameter_overrides=[
                          Parameter('robots', value=['wmr1', 'wmr2']),
                          Parameter('gear_ratio', value=[18.0, GEAR]),
                          Parameter('driver.torque_constant', value=KT),
                          Parameter('driver.current_limit', value=I_MAX),
                          Parameter('wheel_torque_limit', value=WHEEL_LIMIT)])
    node.pub_cmd, node.pub_diag = Recorder(), Recorder()
    assert node.diag_name == '/fleet/formation/diagnostics'
    tally = {'rejected': 0, 'sat': 0}

    @FUZZ
    @given(msg=joint_states())
    def example(msg):
        want = _joint_ok(msg)
        node._on_torques(serialize_message(msg))
        sent = _torques([node.pub_cmd])
        if want is None:
            tally['rejected'] += 1
            assert sent == []
            return
        (tl, tr), = sent
        assert math.isfinite(tl) and math.isfinite(tr)
        assert max(abs(tl), abs(tr)) <= WHEEL_LIMIT * (1 + 1e-12)
        peak = max(abs(want[0]), abs(want[1]))
        if peak <= WHEEL_LIMIT:
            assert (tl, tr) == want                        # unsaturated: unchanged
        else:
            tally['sat'] += 1
            # both wheels scaled by one factor (the ratio, the turning direction, is kept)
            assert tl == pytest.approx(want[0] / peak * WHEEL_LIMIT, rel=1e-9, abs=1e-300)
            assert tr == pytest.approx(want[1] / peak * WHEEL_LIMIT, rel=1e-9, abs=1e-300)

    example()
    _check_counts(node, tally['rejected'])
    assert node.saturated == tally['sat'] > 10 and tally['rejected'] > 100
    node._diag_wall = None                             # the 1 s throttle, in test time
    node.tick(10 * NS)
    d = _status(node.pub_diag, 'pbc_formation/driver/wmr2')
    assert int(d['rejected_inputs']) == tally['rejected']
    for reason in REJECT_REASONS:
        assert int(d[f'rejected.{reason}']) == node.rejected_by[reason]
    node.destroy_node()


def test_fuzz_simulator_wheel_cmd(ctx):
    node = SimulatorNode(context=ctx, autostart=False, parameter_overrides=[
        Parameter('config_file', value=str(SIM))])
    node.pub_diag = Recorder()
    tally = {'rejected': 0}
    held = {}

    @FUZZ
    @given(i=st.integers(0, N - 1), msg=joint_states())
    def example(i, msg):
        want = _joint_ok(msg)
        before = (node.cmd_l.copy(), node.cmd_r.copy())
        node._on_wheel_cmd(i, serialize_message(msg))
        if want is None:
            tally['rejected'] += 1
            assert np.array_equal(node.cmd_l, before[0]) and \
                np.array_equal(node.cmd_r, before[1])
        else:
            stamp = msg.header.stamp.sec * NS + msg.header.stamp.nanosec
            if stamp >= held.get(i, -1):
                held[i] = stamp
                assert (node.cmd_l[i], node.cmd_r[i]) == want
        tau_l, tau_r, _ = node._held_torques()     # (tau_L, tau_R, brake mask)
        assert np.all(np.isfinite(tau_l)) and np.all(np.isfinite(tau_r))

    example()
    _check_counts(node, tally['rejected'])
    node._diag_wall = None
    node._report_rejections()
    d = _status(node.pub_diag, 'pbc_formation/simulator')
    assert int(d['rejected_inputs']) == tally['rejected'] > 100
    for reason in REJECT_REASONS:
        assert int(d[f'rejected.{reason}']) == node.rejected_by[reason]
    node.destroy_node()


# -- the driver against a rogue publisher, over DDS ---------------------------------------
def test_driver_enforces_its_limits_whatever_publishes_to_it(ctx):
    import time

    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from pbc_formation.nodes import topics as tp
    # external clock (as in the in-process bring-up): no watchdog zeros in between; the
    # test ticks it like the simulator does
    params = [Parameter('robots', value=['wmr1', 'wmr2']),
              Parameter('gear_ratio', value=[18.0, GEAR]),
              Parameter('driver.torque_constant', value=KT),
              Parameter('driver.current_limit', value=I_MAX)]   # binding: 2.04 N m at the wheel
    drv = DriverNode(context=ctx, namespace='/fleet/wmr2', external_clock=True,
                     parameter_overrides=params)
    limit = GEAR * KT * I_MAX
    rogue = rclpy.create_node('rogue', context=ctx)
    cmds, status = [], []
    rogue.create_subscription(JointState, '/fleet/wmr2/wheel_cmd', cmds.append, tp.RELIABLE)
    rogue.create_subscription(
        DiagnosticArray, '/fleet/formation/diagnostics',
        lambda m: status.extend(s for s in m.status if s.name == 'pbc_formation/driver/wmr2'),
        tp.RELIABLE)
    pub = rogue.create_publisher(JointState, '/fleet/wmr2/wheel_torques', tp.RELIABLE)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(drv)
    executor.add_node(rogue)

    def spin_until(predicate, timeout=15.0):
        deadline = time.monotonic() + timeout
        while not predicate():
            assert time.monotonic() < deadline, 'timed out'
            executor.spin_once(timeout_sec=0.01)

    try:
        spin_until(lambda: pub.get_subscription_count() > 0 and
                   drv.pub_cmd.get_subscription_count() > 0 and
                   drv.pub_diag.get_subscription_count() > 0)
        rng = np.random.default_rng(6)
        valid = 0
        for k in range(300):                                   # bounded: 300 messages
            msg = wheel_msg(0.0, 0.0, 1_000_000 + k)
            kind = k % 5
            if kind == 0:
                msg.effort = [float(v) for v in rng.choice([1e6, -1e9, 1e300, 3.0], 2)]
            elif kind == 1:
                msg.effort = [nan, float(rng.normal())]
            elif kind == 2:
                msg.effort = [inf, -inf]
            elif kind == 3:
                msg.name = ['left', 'right']
            else:
                msg.effort = [float(v) for v in rng.normal(0.0, 50.0, 2)]
            valid += kind in (0, 4)
            pub.publish(msg)
            spin_until(lambda: len(cmds) + drv.rejected == k + 1)   # one answer or refusal
        assert len(cmds) == valid and drv.rejected == 300 - valid
        answers = list(cmds)

        def reported():
            drv.tick(drv._ext_ns + PERIOD)                     # one control period
            return status and {kv.key: kv.value for kv in status[-1].values}[
                'rejected_inputs'] == str(300 - valid)
        # the last count reaches formation/diagnostics within the 1 s report period, and the
        # watchdog's zeros (no valid input for its periods) reach the subscriber
        spin_until(lambda: reported() and len(cmds) > valid)
    finally:
        executor.shutdown()
        drv.destroy_node()
        rogue.destroy_node()
    assert len(answers) == valid and len(cmds) > valid         # then the watchdog's zeros
    efforts = np.array([list(m.effort) for m in cmds])
    assert np.all(np.isfinite(efforts)) and np.max(np.abs(efforts)) <= limit * (1 + 1e-12)
    assert drv.saturated >= valid // 2
