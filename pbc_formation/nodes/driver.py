"""Driver node, one per robot (node ``driver`` in namespace ``<suite ns>/<robot>``).

State: the last valid input time (node clock; sim time with ``use_sim_time``), whether the
output is zeroed by the watchdog, the e-stop latch, counters of rejected and saturated inputs.

Input: ``wheel_torques`` (JointState, effort [tau_L, tau_R] [N m]), or with ``torque_input:
fleet`` this robot's entries of ``<suite ns>/formation/wheel_torques``, and the e-stop
``<suite ns>/formation/estop`` (Bool, transient local: ``True`` latches the stop until
``False``).

Output: ``wheel_cmd`` (JointState, effort [tau_L, tau_R] [N m]) through the
:class:`~pbc_formation.core.drive.MotorModel` (gear, torque constant, current and torque
limits; both wheels scaled together), one per valid input with its stamp; zero while
e-stopped, or once the last valid input is older than ``driver.watchdog_periods`` periods.
With ``driver.output: velocity``, ``cmd_vel`` (TwistStamped) instead, integrated over one
period with the nominal model
(:class:`~pbc_formation.core.velocity_base.NominalIntegrator`, limits ``driver.max_*``).
Heartbeat: ``driver_status`` every 0.1 s of the steady clock and on every change.

Parameters: ``robots``, ``gear_ratio``, ``control_rate``, ``wheel_torque_limit``,
``driver.*``, ``torque_input``, ``robot`` (default: the last namespace token); velocity
mode also the nominal model's (``mass``, ``inertia``, ``com_offset``, ``wheel_radius``,
``half_track``, ``uncertainty``, ``uncertainty_scope``, ``estimated_*``). Topics,
parameters and the motor model in full: docs/nodes.md.
"""

from __future__ import annotations

import os
import sys

from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.node import Node

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import TwistStamped
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool

from pbc_formation.core.config import estimates_from_values, fleet_from_values
from pbc_formation.core.drive import MotorModel
from pbc_formation.core.errors import ConfigError
from pbc_formation.core.params import as_robot_array
from pbc_formation.core.velocity_base import NominalIntegrator, limits_from_config
from pbc_formation.nodes.msgs.display import diagnostics_cdr
from pbc_formation.nodes.msgs.odometry import twist_stamped_msg
from pbc_formation.nodes.msgs.wheels import FleetWheelCodec, WheelCodec
from pbc_formation.nodes import topics as tp
from pbc_formation.nodes.rejections import InputRejections
from pbc_formation.nodes.parameters import (CheckedParameters, check_changes,
                                            declare_from_table, run_executable)
from pbc_formation.nodes.schema import DRIVER_PARAMETERS, FILE_PARAMETERS

__all__ = ['DriverNode', 'DRIVER_PARAMETERS', 'main']


class DriverNode(CheckedParameters, InputRejections, Node):
    """See the module docstring. ``**kwargs`` go to :class:`rclpy.node.Node`."""

    def __init__(self, node_name: str = 'driver', *, external_clock: bool = False, **kwargs):
        super().__init__(node_name, **kwargs)
        self.external_clock = external_clock   # in-process lock-step: time from tick()
        self._ext_ns = 0
        self.values = declare_from_table(self, DRIVER_PARAMETERS, own=('robot',))
        if 'robots' not in self.values:
            raise ConfigError('robots', None,
                              f'required: {FILE_PARAMETERS["robots"].allowed()}')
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
        self.rejection_status = f'pbc_formation/driver/{self.robot}'
        self._init_rejections()
        self.saturated = 0
        self.published = 0
        self.pub_cmd = tp.quiet_publisher(self, JointState, tp.WHEEL_CMD)
        self.pub_vel = None if self.integrator is None else self.create_publisher(
            TwistStamped, tp.CMD_VEL, tp.RELIABLE)
        self._fast = tp.FastPublishers(self)     # the per-frame publish path
        self._codec = WheelCodec()     # CDR bytes in and out (nodes.msgs' fast path)
        self._subscribe_torques()
        self.estop_name = tp.suite_topic(self.get_namespace(), tp.ESTOP)
        # rejections are reported on the suite's formation/diagnostics (status
        # pbc_formation/driver/<robot>), at most once a second, checked every period
        self.diag_name = tp.suite_topic(self.get_namespace(), tp.DIAGNOSTICS)
        self.pub_diag = tp.quiet_publisher(self, DiagnosticArray, self.diag_name)
        self.sub_estop = self.create_subscription(Bool, self.estop_name, self._on_estop,
                                                  tp.LATCHED)
        self.period = 1.0 / self.values['control_rate']     # read-only: fixed at start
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
        self.pub_status.publish(diagnostics_cdr(
            f'pbc_formation/driver/{self.robot}',
            {'estopped': self.estopped, 'zeroed': self.zeroed, 'rejected': self.rejected,
             'saturated': self.saturated, 'pid': os.getpid()}, now, level, text, self.robot))

    def _subscribe_torques(self):
        """``torque_input``: this robot's ``wheel_torques``, or its entry of the fleet
        message ``<suite ns>/formation/wheel_torques`` (looked up by name)."""
        robots = self.values['robots']
        per_robot, _ = tp.torque_mode(self.values['torque_input'], len(robots))
        self.fleet_input = not per_robot
        if self.fleet_input:
            fleet = FleetWheelCodec(robots)
            self._decode = lambda raw: fleet.decode_robot(raw, self.robot)
            self.torque_topic = tp.suite_topic(self.get_namespace(), tp.FLEET_TORQUES)
        else:
            self._decode, self.torque_topic = self._codec.decode, tp.WHEEL_TORQUES
        self.sub_torque = self.create_subscription(JointState, self.torque_topic,
                                                   self._on_torques, tp.RELIABLE, raw=True,
                                                   **tp.QUIET_SUB)

    def _make_model(self):
        """The motor model, the watchdog's timeout and (velocity mode) the integrator, from
        the typed values: built at start and on a change, read by every callback."""
        v = self.values
        self.timeout_s = v['driver.watchdog_periods'] / v['control_rate']
        gear = as_robot_array('gear_ratio', v['gear_ratio'] if len(v['gear_ratio']) > 1
                              else v['gear_ratio'][0], len(v['robots']))
        self.model = MotorModel(gear[self.index], v['driver.torque_constant'],
                                v['driver.current_limit'], v['driver.torque_limit'],
                                v.get('wheel_torque_limit'))
        self._make_integrator()

    # -- velocity mode (issue 7) ----------------------------------------------------------------
    def _make_integrator(self):
        """Velocity mode: the :class:`NominalIntegrator` of this robot (nominal m_hat, I_hat,
        Theta_hat from the scenario's estimates, wheel geometry, ``driver.max_*``); a
        rebuild (live limit change) keeps the commanded twist. Effort mode: None."""
        v = self.values
        n = len(v['robots'])
        for name in ('estimated_mass', 'estimated_inertia', 'estimated_theta'):
            if name in v:     # validated in both modes (one value per robot)
                as_robot_array(name, v[name], n)
        if v['driver.output'] != 'velocity':
            self.integrator = None
            return
        for name in ('mass', 'inertia', 'com_offset'):
            if name not in v:
                raise ConfigError(name, None, 'required with driver.output: velocity (the '
                                  'nominal model of the robot): ' +
                                  FILE_PARAMETERS[name].allowed())
        fleet = fleet_from_values(v)
        est = estimates_from_values(fleet, v)
        i = self.index
        old = getattr(self, 'integrator', None)
        self.integrator = NominalIntegrator(est.mass[i], est.inertia[i], est.theta[i],
                                            fleet.wheel_radius[i], fleet.half_track[i],
                                            limits_from_config(v))
        if old is not None:
            self.integrator.reset(old.v, old.w)

    def _send_velocity(self, tau_l, tau_r, stamp_ns):
        """Velocity mode: integrate the commanded torques over one period and publish the
        twist on ``cmd_vel``; e-stop and watchdog: zero twist, integrator reset to rest."""
        if self.estopped or self.zeroed:
            self.integrator.reset(0.0, 0.0)
            v_cmd, w_cmd = 0.0, 0.0
        else:
            v_cmd, w_cmd = self.integrator.step(tau_l, tau_r, self.period)
        self.pub_vel.publish(twist_stamped_msg(float(v_cmd), float(w_cmd), stamp_ns,
                                               f'{self.robot}/base_link'))
        self.published += 1

    def _on_set_parameters(self, params):
        result, new, _ = check_changes(self.values, params, build_config=False)
        if result.successful:
            old = self.values
            try:
                self.values = new
                self._make_model()
            except (ConfigError, ValueError) as exc:
                self.values = old        # a refused change changes nothing
                self._make_model()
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
        """A torque request for the frame of its stamp (``wheel_torques``, or this robot's
        entries of ``formation/wheel_torques``): motor model, then wheel_cmd. A message
        without this robot, with names and efforts of different lengths or a non-finite
        value for this robot is rejected and counted."""
        try:
            stamp, tau_l, tau_r = self._decode(msg)
        except Exception as exc:  # noqa: BLE001 -- an input boundary: count, never raise
            self._reject(self.torque_topic, exc)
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

    def diagnostics(self) -> dict:
        """The KeyValues of this driver's status on ``formation/diagnostics``."""
        return {'robot': self.robot, 'rejected_inputs': self.rejected,
                **{f'rejected.{k}': n for k, n in self.rejected_by.items()},
                'saturated': self.saturated, 'zeroed': self.zeroed, 'estopped': self.estopped}

    def _rejection_stamp(self) -> int:
        return self._now_ns()       # rejection reports (InputRejections)

    def _watchdog(self):
        """Every control period: zero once the last valid input is older than the timeout."""
        if self._diag_pending:
            self._report_rejections()
        if self.last_valid is None:
            return
        age = (self._now_ns() - self.last_valid) * 1e-9
        if age <= self.timeout_s + 1e-9:
            return
        if not self.zeroed:
            self.get_logger().warning(
                f'watchdog: no valid wheel_torques for {age * 1e3:.1f} ms, zero torque',
                throttle_duration_sec=1.0)
            self.zeroed = True
            self._publish_status()
        self._send(0.0, 0.0, self._now_ns())

    def _send(self, tau_l, tau_r, stamp_ns):
        if self.integrator is not None:
            self._send_velocity(tau_l, tau_r, stamp_ns)
            return
        self._fast('pub_cmd').publish(self._codec.encode(tau_l, tau_r, stamp_ns))
        self.published += 1


def main(args=None) -> int:
    """``ros2 run pbc_formation driver --ros-args -r __ns:=/wmr1 --params-file FILE``."""
    return run_executable('driver', 'driver --ros-args -r __ns:=/<robot> --params-file FILE',
                          __doc__, DriverNode, args)


if __name__ == '__main__':
    sys.exit(main())
