"""Controller node: the configured passivity-based scheme for the whole fleet.

State: a :class:`~pbc_formation.nodes.backend.ControllerBackend` (core controller state:
theta_hat, sigma, switches, stop flag; velocity estimator; energy estimate) and a
:class:`~pbc_formation.nodes.backend.FrameAssembler` that groups inputs by stamp.

Inputs: ``mocap/poses`` (PoseArray, robots in config order; ``pose_input: array``, the
default) or ``<robot>/pose`` (PoseStamped, sensor-data QoS, ``pose_input: per_robot``, for
real mocap drivers: poses whose stamps lie within ``sync_tolerance`` form one frame).
Velocities: ``velocity.source: plant`` takes (v, w) from ``<robot>/odom`` of the same stamp;
``differentiate`` differentiates and low-pass filters the poses. A frame is processed when
complete; older incomplete frames are dropped and counted as stale; malformed or non-finite
messages are counted as rejected.

Outputs per processed frame: ``<robot>/wheel_torques`` (JointState, effort [tau_L, tau_R]
[N m] from :func:`pbc_formation.core.drive.wheel_torques`, header stamp = the frame's stamp),
``formation/theta_hat`` (N values, label = robot names), ``formation/energy`` (V, kappa_s,
phi, dissipated [J], the controller's own estimate with m_hat); at ``diagnostics_rate`` (in
frame-stamp time): ``formation/diagnostics`` (one status ``pbc_formation/controller``) and
``formation/markers`` (targets and graph edges).

Faults (README: Faults and safe stop), checked on the node clock (system time; sim time
with ``use_sim_time``; the simulator's frame time handed to :meth:`ControllerNode.tick` in
the in-process lock-step bring-up) every max(control period, ``pose_timeout`` / 4):
no new complete pose frame for ``pose_timeout`` -> zero torque to every robot at each check
and ``stale_input: true`` (level ERROR) in ``formation/diagnostics``, published at
``diagnostics_rate`` on the node clock meanwhile; the next frame resumes control. A driver
whose heartbeat (``<robot>/driver_status``, 10 Hz, aged on the steady clock; a driver in
this process is never missing: it dies with the controller) was seen and is older than
``driver_timeout`` is listed in ``missing_drivers`` (level ERROR), and the whole fleet is
held at rest (zero torque to every robot) until it is back: the formation is a joint task,
and a robot without a driver cannot keep its place.

Parameters: the scenario table of :mod:`pbc_formation.core.config` plus ``pose_input``,
``sync_tolerance``, ``diagnostics_rate``, ``pose_timeout``, ``driver_timeout``. A change goes
through ``Param.check`` and a full :class:`~pbc_formation.core.config.Config` rebuild; an
invalid one is rejected with the reason and changes nothing; a valid one takes effect on the
next control step (gains via ``Controller.set_gains``; a new ``scheme`` starts a new controller
that keeps theta_hat).
Structure (robots, masses, graph, shape, rates) is read-only.
"""

from __future__ import annotations

import collections
import os
import sys
import time

import numpy as np
from rclpy.node import Node

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseArray, PoseStamped
from nav_msgs.msg import Odometry
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from visualization_msgs.msg import MarkerArray

from pbc_formation.core.config import Config
from pbc_formation.nodes import convert as cv
from pbc_formation.nodes import topics as tp
from pbc_formation.nodes.backend import ControllerBackend, FrameAssembler
from pbc_formation.nodes.parameters import (check_changes, declare_from_table, read_values,
                                            run_executable)
from pbc_formation.nodes.simulator import SCENARIO_PARAMETERS

__all__ = ['ControllerNode', 'CONTROLLER_PARAMETERS', 'main']

FAULT_PARAMETERS = ('pose_timeout', 'driver_timeout')
CONTROLLER_PARAMETERS = SCENARIO_PARAMETERS + ('pose_input', 'sync_tolerance',
                                               'diagnostics_rate') + FAULT_PARAMETERS
STATUS_NAME = 'pbc_formation/controller'


class ControllerNode(Node):
    """See the module docstring. ``**kwargs`` go to :class:`rclpy.node.Node`."""

    def __init__(self, node_name: str = 'controller', *, external_clock: bool = False,
                 **kwargs):
        super().__init__(node_name, **kwargs)
        self.external_clock = external_clock   # in-process lock-step: time from tick()
        self._ext_ns = 0
        declare_from_table(self, CONTROLLER_PARAMETERS)
        self.values = read_values(self, CONTROLLER_PARAMETERS)
        self.cfg = Config(dict(self.values))
        v = self.cfg.values
        self.backend = ControllerBackend(self.cfg)
        self.robots = list(self.cfg.fleet.names)
        n = len(self.robots)
        self.per_robot = v['pose_input'] == 'per_robot'
        self._make_assembler()
        self.rejected = 0
        self.latency_ns = collections.deque(maxlen=100_000)  # system clock - frame stamp
        self.compute_s = collections.deque(maxlen=100_000)   # frame complete -> published
        self._last_diag_ns = None
        # per-frame messages as CDR bytes (convert's fast path; foreign layouts fall back)
        self._c_wheel = cv.WheelCodec()
        self._c_theta = cv.ArrayCodec(','.join(self.robots), n)
        self._c_energy = cv.ArrayCodec(cv.CTRL_ENERGY_FIELDS, len(cv.CTRL_ENERGY_FIELDS))
        self._c_array = cv.PoseArrayCodec(n)
        self._c_pose = cv.PoseStampedCodec()
        self._c_odom = [cv.OdometryCodec(r) for r in self.robots]
        self.pub_torque = [self.create_publisher(JointState, tp.robot_topic(r, tp.WHEEL_TORQUES),
                                                 tp.RELIABLE, **tp.QUIET_PUB) for r in self.robots]
        self.pub_theta = self.create_publisher(Float64MultiArray, tp.THETA_HAT, tp.RELIABLE,
                                               **tp.QUIET_PUB)
        self.pub_energy = self.create_publisher(Float64MultiArray, tp.ENERGY, tp.RELIABLE,
                                                **tp.QUIET_PUB)
        self.pub_diag = self.create_publisher(DiagnosticArray, tp.DIAGNOSTICS, tp.RELIABLE,
                                              **tp.QUIET_PUB)
        self.pub_markers = self.create_publisher(MarkerArray, tp.MARKERS, tp.RELIABLE,
                                                 **tp.QUIET_PUB)
        if self.per_robot:
            self.sub_pose = [self.create_subscription(
                PoseStamped, tp.robot_topic(r, tp.POSE),
                lambda msg, i=i: self._on_pose(i, msg), tp.SENSOR, raw=True)
                for i, r in enumerate(self.robots)]
        else:
            self.sub_pose = [self.create_subscription(PoseArray, tp.POSE_ARRAY,
                                                      self._on_pose_array, tp.RELIABLE,
                                                      raw=True)]
        # odometry only while velocity.source is plant (each message costs a callback)
        self.sub_odom = []
        self._subscribe_odometry()
        self._init_faults()
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.get_logger().info(
            f'{n} robots, scheme {self.backend.scheme}, input '
            f'{"per-robot pose topics" if self.per_robot else tp.POSE_ARRAY}, velocity '
            f'{v["velocity.source"]}')

    # -- faults: stale input, missing drivers ------------------------------------------------
    def _init_faults(self):
        n = len(self.robots)
        self.last_frame_ns = None      # node clock at the last processed frame [ns]
        self.stale_input = False
        self.stale_events = 0          # times the input went stale
        self.zero_published = 0        # zero-torque frames sent by the fault handling
        self.driver_last_ns = np.zeros(n, dtype=np.int64)   # steady clock at the heartbeat
        self.driver_seen = np.zeros(n, dtype=bool)
        self.driver_local = np.zeros(n, dtype=bool)   # in this process: dies with us
        self.missing = []              # robots whose driver was seen and is gone
        self._last_xy = None
        self._last_stale_diag_ns = None
        self.sub_status = [self.create_subscription(
            DiagnosticArray, tp.robot_topic(r, tp.DRIVER_STATUS),
            lambda msg, i=i: self._on_driver_status(i, msg), tp.HEARTBEAT, **tp.QUIET_SUB)
            for i, r in enumerate(self.robots)]
        period = max(self.cfg.control_period, self.values['pose_timeout'] / 4)
        self.check_timer = None if self.external_clock else self.create_timer(period,
                                                                              self._check)

    def _now_ns(self) -> int:
        return self._ext_ns if self.external_clock else self.get_clock().now().nanoseconds

    def tick(self, now_ns: int) -> None:
        """External clock (in-process lock-step bring-up): time is ``now_ns``; run the
        fault checks. Replaces the timer on the node clock."""
        self._ext_ns = int(now_ns)
        self._check()

    def _on_driver_status(self, i: int, msg):
        """Heartbeat of robot i's driver, aged on the steady clock (process liveness is a
        wall-time matter, also in lock-step); a driver in this process dies with it."""
        self.driver_last_ns[i] = time.monotonic_ns()
        self.driver_seen[i] = True
        try:
            pid = int(next(kv.value for kv in msg.status[0].values if kv.key == 'pid'))
        except (IndexError, StopIteration, ValueError):
            pid = None
        self.driver_local[i] = pid == os.getpid()
        if self.robots[i] in self.missing:
            self._update_missing()

    def _update_missing(self):
        late = time.monotonic_ns() - self.driver_last_ns > \
            int(self.values['driver_timeout'] * 1e9)
        watched = self.driver_seen & ~self.driver_local & late
        missing = [r for r, w in zip(self.robots, watched) if w]
        if missing != self.missing:
            if missing:
                self.get_logger().error(f'driver missing: {", ".join(missing)}; holding the '
                                        f'fleet at rest')
            else:
                self.get_logger().info('all drivers back; control resumes')
            self.missing = missing

    @property
    def holding(self) -> bool:
        """True while the controller commands zero torque (stale input, missing driver)."""
        return self.stale_input or bool(self.missing)

    def _check(self):
        """Fault checks on the node clock: missing drivers; zero torque while stale."""
        now = self._now_ns()
        self._update_missing()
        if self.last_frame_ns is None:
            return
        age = (now - self.last_frame_ns) * 1e-9
        if age <= self.values['pose_timeout']:
            return
        if not self.stale_input:
            self.stale_input = True
            self.stale_events += 1
            self.get_logger().error(f'no pose frame for {age * 1e3:.1f} ms (pose_timeout '
                                    f'{self.values["pose_timeout"]:g} s): zero torque')
        self._publish_zero(now)
        period = 1e9 / self.values['diagnostics_rate']
        if self._last_stale_diag_ns is None or now - self._last_stale_diag_ns >= period - 1:
            self._last_stale_diag_ns = now
            self.publish_diagnostics(now, *self._last_xy)

    def _publish_zero(self, stamp_ns: int):
        for pub in self.pub_torque:
            pub.publish(self._c_wheel.encode(0.0, 0.0, stamp_ns))
        self.zero_published += 1

    def _subscribe_odometry(self):
        want = self.cfg.values['velocity.source'] == 'plant'
        if want and not self.sub_odom:
            self.sub_odom = [self.create_subscription(
                Odometry, tp.robot_topic(r, tp.ODOM), lambda msg, i=i: self._on_odom(i, msg),
                tp.RELIABLE, raw=True) for i, r in enumerate(self.robots)]
        elif not want and self.sub_odom:
            for sub in self.sub_odom:
                self.destroy_subscription(sub)
            self.sub_odom = []

    def _make_assembler(self):
        v = self.cfg.values
        self.assembler = FrameAssembler(
            len(self.cfg.fleet.names), need_twist=v['velocity.source'] == 'plant',
            tolerance_ns=int(round(v['sync_tolerance'] * 1e9)))

    # -- parameters -------------------------------------------------------------------------
    def _on_set_parameters(self, params):
        result, new, cfg = check_changes(self.values, params)
        if not result.successful:
            return result
        if cfg.values['pose_input'] != self.values['pose_input']:
            return type(result)(successful=False,
                                reason='pose_input: applies at start only (restart the node)')
        old_source = self.values['velocity.source']
        self.values = new
        self.cfg = cfg
        self.backend.reconfigure(cfg)
        if cfg.values['velocity.source'] != old_source or \
                cfg.values['sync_tolerance'] * 1e9 != self.assembler.tolerance_ns:
            stale = self.assembler.stale
            self._make_assembler()
            self.assembler.stale = stale
            self._subscribe_odometry()
        return result

    # -- inputs -----------------------------------------------------------------------------
    def _reject(self, what: str, exc: Exception):
        self.rejected += 1
        self.get_logger().warning(f'{what} rejected: {exc}', throttle_duration_sec=1.0)

    def _on_pose_array(self, msg):
        try:
            stamp, x, y, th = self._c_array.decode(msg)
        except (cv.MessageError, ValueError) as exc:
            self._reject(tp.POSE_ARRAY, exc)
            return
        self._process(self.assembler.add_poses(stamp, x, y, th))

    def _on_pose(self, i, msg):
        try:
            stamp, x, y, th = self._c_pose.decode(msg)
        except (cv.MessageError, ValueError) as exc:
            self._reject(f'{self.robots[i]}/pose', exc)
            return
        self._process(self.assembler.add_pose(i, stamp, x, y, th))

    def _on_odom(self, i, msg):
        if not self.assembler.need_twist:
            return
        try:
            stamp, v, w = self._c_odom[i].decode_twist(msg)
        except (cv.MessageError, ValueError) as exc:
            self._reject(f'{self.robots[i]}/odom', exc)
            return
        self._process(self.assembler.add_twist(i, stamp, v, w))

    # -- control step -----------------------------------------------------------------------
    def _process(self, frame):
        if frame is None:
            return
        t_in = time.perf_counter()
        stamp, x, y, th, v, w = frame
        self.last_frame_ns = self._now_ns()
        self._last_xy = (x, y)
        if self.stale_input:
            self.stale_input = False
            self.get_logger().info('pose frames back: control resumes')
        res = self.backend.step(stamp, x, y, th, v, w)
        if self.missing:   # policy: hold the whole fleet at rest while a driver is missing
            self._publish_zero(stamp)
        else:
            tau_l, tau_r = res.tau_l.tolist(), res.tau_r.tolist()
            for i, pub in enumerate(self.pub_torque):
                pub.publish(self._c_wheel.encode(tau_l[i], tau_r[i], stamp))
        self.latency_ns.append(time.time_ns() - stamp)
        self.compute_s.append(time.perf_counter() - t_in)
        # one theta_hat per frame (the lock-step simulator audits V with it, APBVC)
        self.pub_theta.publish(self._c_theta.encode(res.theta_hat))
        res = self.backend.account()
        if self.pub_energy.get_subscription_count() > 0:
            self.pub_energy.publish(self._c_energy.encode(
                (res.V, res.kappa_s, res.phi, res.dissipated)))
        period = 1e9 / self.values['diagnostics_rate']
        if self._last_diag_ns is None or stamp - self._last_diag_ns >= period - 1:
            self._last_diag_ns = stamp
            self.publish_diagnostics(stamp, x, y)

    def diagnostics(self) -> dict:
        """The KeyValues of ``formation/diagnostics`` as a dict."""
        st = self.backend.status()
        return {'scheme': st['scheme'], 'uncertainty': self.values['uncertainty'],
                'sigma': st['sigma'], 'switches': st['switches'],
                'converged': st['converged'], 't_conv': st['t_conv'],
                'stopped': st['stopped'], 'phi': st['phi'], 'rejected_inputs': self.rejected,
                'stale_inputs': self.assembler.stale, 'robots': self.robots,
                'stale_input': self.stale_input, 'pose_age': self._pose_age(),
                'missing_drivers': list(self.missing), 'holding': self.holding}

    def _pose_age(self):
        if self.last_frame_ns is None:
            return None
        return (self._now_ns() - self.last_frame_ns) * 1e-9

    def publish_diagnostics(self, stamp, x, y):
        """Publish diagnostics and markers for the frame at ``stamp``."""
        d = self.diagnostics()
        level = 0 if not (d['rejected_inputs'] or d['stale_inputs']) else 1
        msg = 'converged' if d['converged'] else 'running'
        if d['missing_drivers']:
            level, msg = 2, f'driver missing: {",".join(d["missing_drivers"])}; fleet held'
        if d['stale_input']:
            level, msg = 2, 'stale pose input: zero torque'
        self.pub_diag.publish(cv.diagnostics_msg(STATUS_NAME, d, stamp, level, msg))
        form = self.cfg.formation
        cx = float(np.mean(x - form.ox))
        cy = float(np.mean(y - form.oy))
        self.pub_markers.publish(cv.formation_markers(form.ox + cx, form.oy + cy, form.edges,
                                                      x, y, stamp))


def main(args=None) -> int:
    """``ros2 run pbc_formation controller [--ros-args --params-file FILE]``."""
    return run_executable('controller', 'controller [--ros-args --params-file FILE]',
                          __doc__, ControllerNode, args)


if __name__ == '__main__':
    sys.exit(main())
