"""Driver node, one per robot (node ``driver`` in namespace ``<suite ns>/<robot>``).

State: the last valid input time (node clock; sim time with ``use_sim_time``), whether the
output is zeroed by the watchdog, the e-stop latch, counters of rejected and saturated inputs.

Input: ``wheel_torques`` (sensor_msgs/JointState, effort [tau_L, tau_R] requested wheel
torques [N m]) and the e-stop ``<suite ns>/formation/estop`` (std_msgs/Bool, transient local:
``True`` latches the stop until a ``False`` arrives).

Output: ``wheel_cmd`` (JointState, effort [tau_L, tau_R] commanded wheel torques [N m]) through
the :class:`~pbc_formation.nodes.backend.MotorModel`: gear ratio G of this robot, torque
constant, current and motor-torque limits (0: none); saturation scales both wheels together,
so the ratio (the turning direction) is kept. One command per valid input, with the input's
stamp (so the simulator can match it to the mocap frame); zero while e-stopped. A message
with NaN/Inf, a wrong length or unknown wheel names is rejected and never reaches
``wheel_cmd``. Watchdog: checked every control period; once the last valid input is older
than ``driver.watchdog_periods`` periods a zero command is sent (so within three periods of
the last valid input with the default 2), and again on every later check.

Heartbeat: ``driver_status`` (diagnostic_msgs/DiagnosticArray: estopped, zeroed, rejected,
saturated, pid), every 0.1 s of the steady clock (also in lock-step:
:data:`~pbc_formation.nodes.topics.HEARTBEAT_PERIOD_S`) and on every change of the e-stop or
watchdog state; the controller declares this robot's
driver missing when it stops (``driver_timeout``).

Parameters: ``robots``, ``gear_ratio``, ``control_rate`` (read-only structure, from the
scenario), ``wheel_torque_limit`` (the scenario's wheel-shaft limit, which ``simulate``
applies too), ``driver.torque_constant``, ``driver.current_limit``, ``driver.torque_limit``,
``driver.watchdog_periods`` (live), ``robot`` (default: the last namespace token).
"""

from __future__ import annotations

import os
import sys

from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.node import Node

from diagnostic_msgs.msg import DiagnosticArray
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool

from pbc_formation.core.config import PARAMETERS
from pbc_formation.core.errors import ConfigError
from pbc_formation.core.params import as_robot_array
from pbc_formation.nodes import convert as cv
from pbc_formation.nodes import topics as tp
from pbc_formation.nodes.backend import MotorModel
from pbc_formation.nodes.parameters import (check_changes, declare_from_table, read_values,
                                            run_executable)

__all__ = ['DriverNode', 'DRIVER_PARAMETERS', 'main']

DRIVER_PARAMETERS = ('robots', 'gear_ratio', 'control_rate', 'wheel_torque_limit',
                     'driver.torque_constant', 'driver.current_limit', 'driver.torque_limit',
                     'driver.watchdog_periods')


class DriverNode(Node):
    """See the module docstring. ``**kwargs`` go to :class:`rclpy.node.Node`."""

    def __init__(self, node_name: str = 'driver', *, external_clock: bool = False, **kwargs):
        super().__init__(node_name, **kwargs)
        self.external_clock = external_clock   # in-process lock-step: time from tick()
        self._ext_ns = 0
        declare_from_table(self, DRIVER_PARAMETERS)
        self.values = read_values(self, DRIVER_PARAMETERS)
        if 'robots' not in self.values:
            raise ConfigError('robots', None, f'required: {PARAMETERS["robots"].allowed()}')
        default_robot = self.get_namespace().rstrip('/').rsplit('/', 1)[-1]
        self.robot = self.declare_parameter(
            'robot', default_robot, ParameterDescriptor(
                description='this robot\'s name in robots (default: last namespace token)',
                read_only=True)).value
        robots = self.values['robots']
        if self.robot not in robots:
            raise ConfigError('robot', self.robot, f'one of {", ".join(robots)}')
        self.index = robots.index(self.robot)
        self._make_model()
        self.estopped = False
        self.last_valid = None       # time of the last valid input [ns]
        self.zeroed = False
        self.rejected = 0
        self.saturated = 0
        self.published = 0
        self.pub_cmd = self.create_publisher(JointState, tp.WHEEL_CMD, tp.RELIABLE, **tp.QUIET_PUB)
        self.sub_torque = self.create_subscription(JointState, tp.WHEEL_TORQUES,
                                                   self._on_torques, tp.RELIABLE,
                                                   raw=True, **tp.QUIET_SUB)
        self.estop_name = tp.estop_topic(self.get_namespace())
        self.sub_estop = self.create_subscription(Bool, self.estop_name, self._on_estop,
                                                  tp.LATCHED)
        self.period = 1.0 / self.values['control_rate']
        self._codec = cv.WheelCodec()     # CDR bytes in and out (convert's fast path)
        # checked every control period; the age test below does not rely on timer.reset()
        # (whose semantics differ between executors). With an external clock the owner
        # calls tick() once per period instead.
        self.timer = None if external_clock else self.create_timer(self.period,
                                                                   self._watchdog)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.pub_status = self.create_publisher(DiagnosticArray, tp.DRIVER_STATUS, tp.HEARTBEAT)
        # on the steady clock, also in lock-step: the heartbeat says the process lives
        self.status_timer = self.create_timer(tp.HEARTBEAT_PERIOD_S, self._publish_status,
                                              clock=Clock(clock_type=ClockType.STEADY_TIME))
        self._publish_status()

    def _publish_status(self):
        """The heartbeat topic's message (its liveliness is what the controller watches)."""
        now = self._now_ns()
        level = 2 if self.estopped else (1 if self.zeroed else 0)
        text = 'e-stop' if self.estopped else ('watchdog: zero torque' if self.zeroed else 'ok')
        self.pub_status.publish(cv.diagnostics_msg(
            f'pbc_formation/driver/{self.robot}',
            {'estopped': self.estopped, 'zeroed': self.zeroed, 'rejected': self.rejected,
             'saturated': self.saturated, 'pid': os.getpid()}, now, level, text, self.robot))

    def _timeout(self) -> float:
        return self.values['driver.watchdog_periods'] / self.values['control_rate']

    def _make_model(self):
        v = self.values
        gear = as_robot_array('gear_ratio', v['gear_ratio'] if len(v['gear_ratio']) > 1
                              else v['gear_ratio'][0], len(v['robots']), positive=True)
        self.model = MotorModel(gear[self.index], v['driver.torque_constant'],
                                v['driver.current_limit'], v['driver.torque_limit'],
                                v.get('wheel_torque_limit'))

    def _on_set_parameters(self, params):
        result, new, _ = check_changes(self.values, params, build_config=False)
        if result.successful:
            try:
                self.values = new
                self._make_model()
            except (ConfigError, ValueError) as exc:
                return SetParametersResult(successful=False, reason=str(exc))
        return result

    # -- callbacks ----------------------------------------------------------------------------
    def _on_estop(self, msg):
        was = self.estopped
        self.estopped = bool(msg.data)
        if self.estopped:
            # zero at once, not at the next input: within one control period of the e-stop
            self.get_logger().warning(f'e-stop engaged on {self.estop_name}')
            self._send(0.0, 0.0, self._now_ns())
        else:
            self.get_logger().info('e-stop released')
        if was != self.estopped:
            self._publish_status()

    def _on_torques(self, msg):
        try:
            stamp, tau_l, tau_r = self._codec.decode(msg)
        except (cv.MessageError, ValueError) as exc:
            self.rejected += 1
            self.get_logger().warning(f'wheel_torques rejected: {exc}',
                                      throttle_duration_sec=1.0)
            return
        self.last_valid = self._now_ns()
        if self.zeroed:
            self.zeroed = False
            self._publish_status()
        if self.estopped:
            self._send(0.0, 0.0, stamp)
            return
        (out_l, out_r), _, sat = self.model(tau_l, tau_r)
        self.saturated += int(sat)
        self._send(out_l, out_r, stamp)

    def _now_ns(self) -> int:
        return self._ext_ns if self.external_clock else self.get_clock().now().nanoseconds

    def tick(self, now_ns: int) -> None:
        """External clock (in-process lock-step bring-up): time is ``now_ns``; check the
        watchdog. Replaces the timer and the /clock subscription of ``use_sim_time``."""
        self._ext_ns = int(now_ns)
        self._watchdog()

    def _watchdog(self):
        """Every control period: zero once the last valid input is older than the timeout."""
        if self.last_valid is None:
            return
        age = (self._now_ns() - self.last_valid) * 1e-9
        if age <= self._timeout() + 1e-9:
            return
        if not self.zeroed:
            self.get_logger().warning(
                f'watchdog: no valid wheel_torques for {age * 1e3:.1f} ms, zero torque',
                throttle_duration_sec=1.0)
            self.zeroed = True
            self._publish_status()
        self._send(0.0, 0.0, self._now_ns())

    def _send(self, tau_l, tau_r, stamp_ns):
        self.pub_cmd.publish(self._codec.encode(tau_l, tau_r, stamp_ns))
        self.published += 1


def main(args=None) -> int:
    """``ros2 run pbc_formation driver --ros-args -r __ns:=/wmr1 --params-file FILE``."""
    return run_executable('driver', 'driver --ros-args -r __ns:=/<robot> --params-file FILE',
                          __doc__, DriverNode, args)


if __name__ == '__main__':
    sys.exit(main())
