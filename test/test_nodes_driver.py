"""Driver node over DDS: gear mapping, ratio-keeping saturation, NaN rejection, watchdog on
the sim clock (zero within three control periods) and the latched e-stop (acceptance 3)."""

import math
import time

import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter

from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool

from pbc_formation.nodes.msgs.fields import clock_msg
from pbc_formation.nodes.msgs.wheels import WheelCodec, wheel_efforts, wheel_msg
from pbc_formation.nodes import topics as tp
from pbc_formation.nodes.driver import DriverNode

RATE = 240.0
PERIOD_NS = int(round(1e9 / RATE))
GEAR = 51.0
KT = 0.02
I_MAX = 2.0


class Bench:
    """A driver for robot ``wmr2`` in ``/fleet/wmr2`` and a test node around it."""

    def __init__(self, ctx):
        self.driver = DriverNode(context=ctx, namespace='/fleet/wmr2', parameter_overrides=[
            Parameter('robots', value=['wmr1', 'wmr2']),
            Parameter('gear_ratio', value=[18.0, GEAR]),
            Parameter('control_rate', value=RATE),
            Parameter('driver.torque_constant', value=KT),
            Parameter('driver.current_limit', value=I_MAX),
            Parameter('use_sim_time', value=True)])
        self.node = rclpy.create_node('driver_test', context=ctx)
        self.cmds = []
        self.node.create_subscription(JointState, '/fleet/wmr2/wheel_cmd',
                                      lambda m: self.cmds.append(wheel_efforts(m)),
                                      tp.RELIABLE)
        self.pub = self.node.create_publisher(JointState, '/fleet/wmr2/wheel_torques',
                                              tp.RELIABLE)
        self.clock = self.node.create_publisher(Clock, '/clock', tp.RELIABLE)
        self.estop = self.node.create_publisher(Bool, '/fleet/formation/estop', tp.LATCHED)
        self.executor = SingleThreadedExecutor(context=ctx)
        self.executor.add_node(self.driver)
        self.executor.add_node(self.node)
        self.now = 1_000_000_000
        self.wait(lambda: self.pub.get_subscription_count() > 0 and
                  self.clock.get_subscription_count() > 0 and
                  self.driver.pub_cmd.get_subscription_count() > 0)
        self.tick(0)

    def wait(self, predicate, timeout=10.0):
        deadline = time.monotonic() + timeout
        while not predicate():
            assert time.monotonic() < deadline, 'timed out'
            self.executor.spin_once(timeout_sec=0.02)

    def spin_for(self, seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.01)

    def tick(self, periods):
        self.now += periods * PERIOD_NS
        self.clock.publish(clock_msg(self.now))
        self.wait(lambda: self.driver.get_clock().now().nanoseconds == self.now)

    def send(self, tau_l, tau_r):
        n = len(self.cmds)
        self.pub.publish(wheel_msg(tau_l, tau_r, self.now))
        self.wait(lambda: len(self.cmds) > n)
        return self.cmds[-1]

    def close(self):
        self.executor.shutdown()
        self.driver.destroy_node()
        self.node.destroy_node()


@pytest.fixture
def bench():
    ctx = Context()
    rclpy.init(context=ctx, args=[])
    b = None
    try:
        b = Bench(ctx)
        yield b
    finally:
        if b is not None:
            b.close()
        rclpy.try_shutdown(context=ctx)


def test_gear_mapping_and_ratio_keeping_saturation(bench):
    assert bench.driver.model.gear_ratio == GEAR           # this robot's entry of gear_ratio
    stamp, tl, tr = bench.send(0.5, -0.25)                 # 0.49 A: passes unchanged
    assert stamp == bench.now and (tl, tr) == pytest.approx((0.5, -0.25))
    _, tl, tr = bench.send(4.08, 2.04)                     # 4 A requested, limit 2 A
    assert tl == pytest.approx(GEAR * KT * I_MAX)          # 2.04 N m at the wheel
    assert tl / tr == pytest.approx(2.0)                   # ratio kept
    assert bench.driver.saturated == 1


def test_non_finite_input_never_reaches_wheel_cmd(bench):
    bench.send(0.1, 0.1)
    n = len(bench.cmds)
    for bad in ([math.nan, 0.0], [0.0, math.inf]):
        msg = wheel_msg(0.0, 0.0, bench.now)
        msg.effort = bad
        bench.pub.publish(msg)
    wrong = wheel_msg(1.0, 1.0, bench.now)
    wrong.name = ['left', 'right']
    bench.pub.publish(wrong)
    bench.wait(lambda: bench.driver.rejected == 3)
    bench.spin_for(0.1)
    assert len(bench.cmds) == n
    assert all(math.isfinite(tl) and math.isfinite(tr) for _, tl, tr in bench.cmds)


def test_watchdog_zeroes_within_three_periods(bench):
    bench.send(0.3, 0.3)
    last_input = bench.now
    n = len(bench.cmds)
    bench.tick(1)
    bench.spin_for(0.05)
    assert len(bench.cmds) == n                            # one period: still holding
    bench.tick(1)
    bench.tick(1)                                          # three periods after the input
    bench.wait(lambda: len(bench.cmds) > n)
    stamp, tl, tr = bench.cmds[n]
    assert (tl, tr) == (0.0, 0.0)
    assert stamp - last_input <= 3 * PERIOD_NS
    assert bench.driver.zeroed
    _, tl, _ = bench.send(0.2, 0.2)                        # a valid input re-arms it
    assert tl == pytest.approx(0.2) and not bench.driver.zeroed


def test_estop_latches_until_released(bench):
    bench.send(0.3, 0.3)
    n = len(bench.cmds)
    bench.estop.publish(Bool(data=True))
    bench.wait(lambda: bench.driver.estopped and len(bench.cmds) > n)
    assert bench.cmds[-1][1:] == (0.0, 0.0)
    for _ in range(3):                                     # latched: inputs give zero
        assert bench.send(1.0, -1.0)[1:] == (0.0, 0.0)
    bench.estop.publish(Bool(data=False))
    bench.wait(lambda: not bench.driver.estopped)
    assert bench.send(1.0, -1.0)[1:] == pytest.approx((1.0, -1.0))


def test_external_clock_watchdog_of_the_in_process_bring_up():
    ctx = Context()
    rclpy.init(context=ctx, args=[])
    try:
        drv = DriverNode(context=ctx, namespace='/wmr1', external_clock=True,
                         parameter_overrides=[Parameter('robots', value=['wmr1', 'wmr2']),
                                              Parameter('control_rate', value=RATE)])
        sent = []
        drv._send = lambda left, right, stamp: sent.append((stamp, left, right))
        assert drv.timer is None                   # no timer, no /clock subscription
        t0 = 5 * PERIOD_NS
        drv.tick(t0)
        drv._on_torques(WheelCodec().encode(0.4, 0.2, t0))
        assert sent == [(t0, pytest.approx(0.4), pytest.approx(0.2))]
        drv.tick(t0 + 2 * PERIOD_NS)               # two periods: still within the timeout
        assert len(sent) == 1
        drv.tick(t0 + 3 * PERIOD_NS)               # three periods: zero
        assert sent[-1] == (t0 + 3 * PERIOD_NS, 0.0, 0.0) and drv.zeroed
        drv.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


@pytest.mark.parametrize('module', ['simulator', 'controller', 'driver'])
def test_executables_print_usage(module):
    import subprocess
    import sys
    proc = subprocess.run([sys.executable, '-m', f'pbc_formation.nodes.{module}', '--help'],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith(f'usage: {module}')
