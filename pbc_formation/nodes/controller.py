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
[N m] from :func:`pbc_formation.core.drive.wheel_torques`, header stamp = the frame's stamp)
and/or the fleet message ``formation/wheel_torques`` (one JointState, name
``['<robot>/left', '<robot>/right', ...]`` in config order, effort [tau_L, tau_R, ...],
same stamp), as ``torque_output`` says (auto: per-robot up to
:data:`~pbc_formation.nodes.topics.PER_ROBOT_TORQUES_MAX` robots, fleet above),
``formation/theta_hat`` (N values, label = robot names; while subscribed),
``formation/energy`` (V, kappa_s, phi, dissipated [J], the controller's own estimate with
m_hat; while subscribed); at ``diagnostics_rate`` (in frame-stamp time, while either has a
subscriber): ``formation/diagnostics`` (one status ``pbc_formation/controller``) and
``formation/markers`` (targets and graph edges).

Parameters: the scenario table of :mod:`pbc_formation.core.config` plus ``pose_input``,
``sync_tolerance``, ``diagnostics_rate``, ``torque_output`` (start-up only). A change goes
through ``Param.check`` and a full :class:`~pbc_formation.core.config.Config` rebuild; an
invalid one is rejected with the reason and changes nothing; a valid one takes effect on
the next control step (gains via ``Controller.set_gains``; a new ``scheme`` starts a new
controller that keeps theta_hat).
Structure (robots, masses, graph, shape, rates) is read-only.
"""

from __future__ import annotations

import collections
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

CONTROLLER_PARAMETERS = SCENARIO_PARAMETERS + ('pose_input', 'sync_tolerance',
                                               'diagnostics_rate', 'torque_output')
STATUS_NAME = 'pbc_formation/controller'


class ControllerNode(Node):
    """See the module docstring. ``**kwargs`` go to :class:`rclpy.node.Node`."""

    def __init__(self, node_name: str = 'controller', **kwargs):
        super().__init__(node_name, **kwargs)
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
        self._make_torque_publishers()
        self.pub_theta = self.create_publisher(Float64MultiArray, tp.THETA_HAT, tp.RELIABLE,
                                               **tp.QUIET_PUB)
        self.pub_energy = self.create_publisher(Float64MultiArray, tp.ENERGY, tp.RELIABLE,
                                                **tp.QUIET_PUB)
        self.pub_diag = self.create_publisher(DiagnosticArray, tp.DIAGNOSTICS, tp.RELIABLE,
                                              **tp.QUIET_PUB)
        self.pub_markers = self.create_publisher(MarkerArray, tp.MARKERS, tp.RELIABLE,
                                                 **tp.QUIET_PUB)
        self._raw_theta = tp.RawPublisher(self.pub_theta)     # per-frame publish path
        self._raw_energy = tp.RawPublisher(self.pub_energy)
        self._raw_diag = tp.RawPublisher(self.pub_diag)
        self._raw_markers = tp.RawPublisher(self.pub_markers)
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
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.get_logger().info(
            f'{n} robots, scheme {self.backend.scheme}, input '
            f'{"per-robot pose topics" if self.per_robot else tp.POSE_ARRAY}, velocity '
            f'{v["velocity.source"]}')

    # -- torque outputs ---------------------------------------------------------------------
    def _make_torque_publishers(self):
        """``torque_output``: per-robot ``<robot>/wheel_torques`` and/or the fleet message
        ``formation/wheel_torques`` (one JointState per frame for all robots)."""
        per_robot, fleet = tp.torque_mode(self.values['torque_output'], len(self.robots))
        self.pub_torque = [self.create_publisher(JointState, tp.robot_topic(r, tp.WHEEL_TORQUES),
                                                 tp.RELIABLE, **tp.QUIET_PUB)
                           for r in self.robots] if per_robot else []
        self.pub_fleet = self.create_publisher(JointState, tp.FLEET_TORQUES, tp.RELIABLE,
                                               **tp.QUIET_PUB) if fleet else None
        self._c_fleet = cv.FleetWheelCodec(self.robots) if fleet else None
        self._raw_torque = [tp.RawPublisher(p).publish for p in self.pub_torque]
        self._raw_fleet = tp.RawPublisher(self.pub_fleet).publish if fleet else None

    def torque_publishers(self) -> list:
        """Every wheel-torque publisher of this controller (per-robot first, then fleet)."""
        return self.pub_torque + ([self.pub_fleet] if self.pub_fleet is not None else [])

    def _publish_torques(self, tau_l, tau_r, stamp):
        """Wheel torques (N,) [N m] of the frame at ``stamp`` on the configured topics
        (the fleet message first: large fleets are why it exists)."""
        if self._raw_fleet is not None:
            self._raw_fleet(self._c_fleet.encode(tau_l, tau_r, stamp))
        if self._raw_torque:
            encode = self._c_wheel.encode
            for publish, a, b in zip(self._raw_torque, tau_l.tolist(), tau_r.tolist()):
                publish(encode(a, b, stamp))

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
        res = self.backend.step(stamp, x, y, th, v, w)
        self._publish_torques(res.tau_l, res.tau_r, stamp)
        self.latency_ns.append(time.time_ns() - stamp)
        self.compute_s.append(time.perf_counter() - t_in)
        # one theta_hat per frame while someone listens (the lock-step simulator audits V
        # with it, APBVC; the recorder)
        if self._raw_theta.subscription_count() > 0:
            self._raw_theta.publish(self._c_theta.encode(res.theta_hat))
        res = self.backend.account()
        if self._raw_energy.subscription_count() > 0:
            self._raw_energy.publish(self._c_energy.encode(
                (res.V, res.kappa_s, res.phi, res.dissipated)))
        period = 1e9 / self.values['diagnostics_rate']
        if self._last_diag_ns is None or stamp - self._last_diag_ns >= period - 1:
            self._last_diag_ns = stamp
            # built from Python message objects (~0.5-1 ms with markers): only for listeners
            if self._raw_diag.subscription_count() > 0 or \
                    self._raw_markers.subscription_count() > 0:
                self.publish_diagnostics(stamp, x, y)

    def diagnostics(self) -> dict:
        """The KeyValues of ``formation/diagnostics`` as a dict."""
        st = self.backend.status()
        return {'scheme': st['scheme'], 'uncertainty': self.values['uncertainty'],
                'sigma': st['sigma'], 'switches': st['switches'],
                'converged': st['converged'], 't_conv': st['t_conv'],
                'stopped': st['stopped'], 'phi': st['phi'], 'rejected_inputs': self.rejected,
                'stale_inputs': self.assembler.stale, 'robots': self.robots}

    def publish_diagnostics(self, stamp, x, y):
        """Publish diagnostics and markers for the frame at ``stamp``."""
        d = self.diagnostics()
        level = 0 if not (d['rejected_inputs'] or d['stale_inputs']) else 1
        msg = 'converged' if d['converged'] else 'running'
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
