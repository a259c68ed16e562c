"""Controller node: the configured passivity-based scheme for the whole fleet.

State: a :class:`~pbc_formation.nodes.backend.ControllerBackend` (core controller state:
theta_hat, sigma, switches, stop flag; velocity estimator; energy estimate) and a
:class:`~pbc_formation.nodes.backend.FrameAssembler` that groups inputs by stamp.

Inputs: ``mocap/poses`` (PoseArray, ``pose_input: array``, the default) or one PoseStamped
topic per robot (``pose_input: per_robot``, named by ``mocap.topic_pattern`` and
``mocap.bodies``); with ``velocity.source: plant`` ``<robot>/odom`` or the fleet's
``formation/wheel_states`` (``velocity.topic``), else the poses differentiated; the drivers'
heartbeats ``<robot>/driver_status``. A frame is processed when complete; malformed or
out-of-range messages are rejected and counted by reason (``input.*`` parameters).

Outputs per processed frame: ``<robot>/wheel_torques`` and/or ``formation/wheel_torques``
(JointState, ``torque_output``), ``formation/theta_hat`` and ``formation/energy`` (while
subscribed); at ``diagnostics_rate``: ``formation/diagnostics`` and ``formation/markers``.

Faults, checked on the node clock (sim time with ``use_sim_time``; the simulator's frame
time handed to :meth:`ControllerNode.tick` in the in-process lock-step bring-up) every
max(control period, ``pose_timeout`` / 4): no new pose frame for ``pose_timeout`` -> zero
torque to every robot and ``stale_input: true``; a driver whose heartbeat is older than
``driver_timeout`` -> the whole fleet held at rest until it is back.

Parameters: the scenario table plus ``pose_input``, ``sync_tolerance``,
``diagnostics_rate``, ``torque_output``, ``velocity.topic``, ``velocity.odom_sync``,
``pose_timeout``, ``driver_timeout``, ``realtime.priority``, ``realtime.gc``. A change is
checked once and takes effect on the next control step; structure (robots, masses, graph,
shape, rates) is read-only. Topics, parameters and faults in full: docs/nodes.md.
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
from pbc_formation.nodes.msgs.arrays import CTRL_ENERGY_FIELDS, ArrayCodec
from pbc_formation.nodes.msgs.display import MarkersCodec, diagnostics_cdr
from pbc_formation.nodes.msgs.limits import InputLimits, MessageError
from pbc_formation.nodes.msgs.odometry import OdometryCodec
from pbc_formation.nodes.msgs.poses import PoseArrayCodec, PoseStampedCodec
from pbc_formation.nodes.msgs.wheels import FleetWheelCodec, FleetWheelStateCodec, WheelCodec
from pbc_formation.nodes import topics as tp
from pbc_formation.nodes.backend import ControllerBackend, FrameAssembler
from pbc_formation.nodes.mocap import MocapMonitor, pose_topics
from pbc_formation.nodes.parameters import (CheckedParameters, check_changes,
                                            declare_from_table, run_executable)
from pbc_formation.nodes.realtime import GcPolicy, set_fifo_priority
from pbc_formation.nodes.rejections import InputRejections
from pbc_formation.nodes.schema import (CONTROLLER_PARAMETERS, FILE_PARAMETERS,
                                        INPUT_PARAMETERS, NodeSettings)

__all__ = ['ControllerNode', 'CONTROLLER_PARAMETERS', 'main']

STATUS_NAME = 'pbc_formation/controller'


class ControllerNode(CheckedParameters, InputRejections, Node):
    """See the module docstring. ``**kwargs`` go to :class:`rclpy.node.Node`."""

    def __init__(self, node_name: str = 'controller', *, external_clock: bool = False,
                 **kwargs):
        super().__init__(node_name, **kwargs)
        self.external_clock = external_clock   # in-process lock-step: time from tick()
        self._ext_ns = 0
        self.values = declare_from_table(self, CONTROLLER_PARAMETERS)
        self.cfg = Config(dict(self.values), FILE_PARAMETERS)
        self.settings = NodeSettings.from_values(self.values)
        self.backend = ControllerBackend(self.cfg)
        self.robots = list(self.cfg.fleet.names)
        n = len(self.robots)
        self.per_robot = self.settings.pose_input == 'per_robot'
        self._make_assembler()
        self._init_rejections(('non_finite_output',))   # reported in diagnostics()
        # per processed frame (ints and floats: nothing for the garbage collector to track):
        # its stamp, system clock at the start of processing and at publication - the stamp
        self.stamps_ns = collections.deque(maxlen=100_000)
        self.queue_ns = collections.deque(maxlen=100_000)    # stamp -> processing starts
        self.latency_ns = collections.deque(maxlen=100_000)  # stamp -> torques published
        self.compute_s = collections.deque(maxlen=100_000)   # frame complete -> published
        self._last_diag_ns = None
        # per-frame messages as CDR bytes (nodes.msgs' fast path; foreign layouts fall back)
        self._c_wheel = WheelCodec()
        self._c_theta = ArrayCodec(','.join(self.robots), n)
        self._c_energy = ArrayCodec(CTRL_ENERGY_FIELDS, len(CTRL_ENERGY_FIELDS))
        self._c_markers = None      # (formation, its MarkersCodec), built at the first use
        self._make_input_codecs()
        self._fast = tp.FastPublishers(self)     # the per-frame publish path
        self._make_torque_publishers()
        self.pub_theta = tp.quiet_publisher(self, Float64MultiArray, tp.THETA_HAT)
        self.pub_energy = tp.quiet_publisher(self, Float64MultiArray, tp.ENERGY)
        self.pub_diag = tp.quiet_publisher(self, DiagnosticArray, tp.DIAGNOSTICS)
        self.pub_markers = tp.quiet_publisher(self, MarkerArray, tp.MARKERS)
        self.mocap = None
        if self.per_robot:
            self._subscribe_mocap()
        else:
            self.sub_pose = [self.create_subscription(PoseArray, tp.POSE_ARRAY,
                                                      self._on_pose_array, tp.RELIABLE,
                                                      raw=True)]
        # odometry only while velocity.source is plant (each message costs a callback)
        self.sub_odom = []
        self.sub_wheel_states = None
        self._subscribe_odometry()
        self._init_faults()
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._init_realtime()
        self.get_logger().info(
            f'{n} robots, scheme {self.backend.scheme}, input '
            f'{", ".join(self.pose_topics) if self.per_robot else tp.POSE_ARRAY}, velocity '
            f'{self.cfg.sensor.velocity_source}')

    def _subscribe_mocap(self):
        """Per-robot pose topics named by ``mocap.topic_pattern`` / ``mocap.bodies``
        (sensor-data QoS, source stamps kept), with the missing/late monitor."""
        bodies = list(self.settings.mocap_bodies or self.robots)
        self.pose_topics = pose_topics(self.settings.mocap_topic_pattern, self.robots, bodies)
        self.mocap = MocapMonitor(bodies)
        self.sub_pose = [self.create_subscription(
            PoseStamped, name, lambda msg, i=i: self._on_pose(i, msg), tp.SENSOR, raw=True)
            for i, name in enumerate(self.pose_topics)]

    # -- scheduling: real-time priority, garbage collection (pbc_formation.nodes.realtime) --
    def _init_realtime(self):
        """``realtime.priority``: SCHED_FIFO for this process's threads (a warning if not
        permitted); ``realtime.gc``: the collector policy, applied last (after the set-up
        of the node, whose objects it freezes)."""
        priority = self.settings.realtime_priority
        problem = set_fifo_priority(priority)
        if problem:
            self.get_logger().warning(f'realtime.priority {priority}: {problem}; normal '
                                      'scheduling')
        self.realtime_priority = 0 if problem else priority
        self.gc_policy = GcPolicy(self.settings.realtime_gc)
        self.gc_policy.apply()

    def destroy_node(self):
        policy = getattr(self, 'gc_policy', None)
        if policy is not None:
            policy.release()
        return super().destroy_node()

    # -- torque outputs ---------------------------------------------------------------------
    def _make_torque_publishers(self):
        """``torque_output``: per-robot ``<robot>/wheel_torques`` and/or the fleet message
        ``formation/wheel_torques`` (one JointState per frame for all robots)."""
        per_robot, fleet = tp.torque_mode(self.settings.torque_output, len(self.robots))
        if per_robot and len(self.robots) > tp.PER_ROBOT_TORQUES_MAX:
            self.get_logger().warning(
                f'torque_output {self.settings.torque_output}: {len(self.robots)} per-robot '
                f'torque topics; above {tp.PER_ROBOT_TORQUES_MAX} robots they cost more than '
                'the fleet message and cannot keep 240 Hz at 64 (docs/performance.md); '
                'torque_output auto uses the fleet topic there')
        self.pub_torque = [tp.quiet_publisher(self, JointState, tp.robot_topic(
            r, tp.WHEEL_TORQUES)) for r in self.robots] if per_robot else []
        self.pub_fleet = tp.quiet_publisher(self, JointState, tp.FLEET_TORQUES) if fleet else None
        self._c_fleet = FleetWheelCodec(self.robots) if fleet else None

    def torque_publishers(self) -> list:
        """Every wheel-torque publisher of this controller (per-robot first, then fleet)."""
        return self.pub_torque + ([self.pub_fleet] if self.pub_fleet is not None else [])

    def _publish_torques(self, tau_l, tau_r, stamp):
        """Wheel torques (N,) [N m] of the frame at ``stamp`` on the configured topics
        (the fleet message first: large fleets are why it exists)."""
        fleet = self._fast('pub_fleet')
        if fleet is not None:
            fleet.publish(self._c_fleet.encode(tau_l, tau_r, stamp))
        per_robot = self._fast('pub_torque')
        if per_robot:
            encode = self._c_wheel.encode
            for pub, a, b in zip(per_robot, tau_l.tolist(), tau_r.tolist()):
                pub.publish(encode(a, b, stamp))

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
        self._remote_driver = False    # a heartbeat from another process was seen
        self._last_xy = None
        self._last_stale_diag_ns = None
        self.sub_status = [self.create_subscription(
            DiagnosticArray, tp.robot_topic(r, tp.DRIVER_STATUS),
            lambda msg, i=i: self._on_driver_status(i, msg), tp.HEARTBEAT, **tp.QUIET_SUB)
            for i, r in enumerate(self.robots)]
        period = max(self.cfg.control_period, self.settings.pose_timeout / 4)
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
        if not self.driver_local[i]:
            self._remote_driver = True
        if self.robots[i] in self.missing:
            self._update_missing()

    def _update_missing(self):
        if not self._remote_driver and not self.missing:
            return      # no driver outside this process ever seen: none can be missing
        late = time.monotonic_ns() - self.driver_last_ns > \
            int(self.settings.driver_timeout * 1e9)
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
        self.gc_policy.idle()
        self._update_missing()
        if self.last_frame_ns is None:
            return
        age = (now - self.last_frame_ns) * 1e-9
        if age <= self.settings.pose_timeout:
            return
        if not self.stale_input:
            self.stale_input = True
            self.stale_events += 1
            self.get_logger().error(f'no pose frame for {age * 1e3:.1f} ms (pose_timeout '
                                    f'{self.settings.pose_timeout:g} s): zero torque')
        self._publish_zero(now)
        period = 1e9 / self.settings.diagnostics_rate
        if self._last_stale_diag_ns is None or now - self._last_stale_diag_ns >= period - 1:
            self._last_stale_diag_ns = now
            self.publish_diagnostics(now, *self._last_xy)

    def _publish_zero(self, stamp_ns: int):
        zero = np.zeros(len(self.robots))
        self._publish_torques(zero, zero, stamp_ns)
        self.zero_published += 1

    def _subscribe_odometry(self):
        """With ``velocity.source: plant``: every ``<robot>/odom`` or, ``velocity.topic``
        fleet, the one ``formation/wheel_states``; none otherwise."""
        want = self.cfg.sensor.velocity_source == 'plant'
        per_robot, _ = tp.torque_mode(self.settings.velocity_topic, len(self.robots))
        if want and per_robot and not self.sub_odom:
            self.sub_odom = [self.create_subscription(
                Odometry, tp.robot_topic(r, tp.ODOM), lambda msg, i=i: self._on_odom(i, msg),
                tp.RELIABLE, raw=True) for i, r in enumerate(self.robots)]
        elif not want and self.sub_odom:
            for sub in self.sub_odom:
                self.destroy_subscription(sub)
            self.sub_odom = []
        if want and not per_robot and self.sub_wheel_states is None:
            self.sub_wheel_states = self.create_subscription(
                JointState, tp.WHEEL_STATES, self._on_wheel_states, tp.RELIABLE, raw=True)
        elif not want and self.sub_wheel_states is not None:
            self.destroy_subscription(self.sub_wheel_states)
            self.sub_wheel_states = None

    def _make_input_codecs(self):
        self.limits = InputLimits.from_values(self.values)
        self._future_bound_ns = -1      # node clock + input.max_future at the last reading
        self._c_array = PoseArrayCodec(len(self.robots), limits=self.limits)
        self._c_pose = PoseStampedCodec(limits=self.limits)
        self._c_odom = [OdometryCodec(r, limits=self.limits) for r in self.robots]
        fl = self.cfg.fleet
        self._c_states = FleetWheelStateCodec(self.robots, fl.wheel_radius, fl.half_track,
                                              limits=self.limits)

    def _make_assembler(self):
        st = self.settings
        self.latest_odom = {}     # velocity.odom_sync latest: robot index -> (stamp, v, w)
        self.assembler = FrameAssembler(
            len(self.cfg.fleet.names), need_twist=self.cfg.sensor.velocity_source == 'plant'
            and st.velocity_odom_sync == 'stamp',
            tolerance_ns=int(round(st.sync_tolerance * 1e9)))

    # -- parameters -------------------------------------------------------------------------
    def _on_set_parameters(self, params):
        result, new, cfg = check_changes(self.values, params)
        if not result.successful:
            return result
        old, settings = self.cfg.sensor, NodeSettings.from_values(new)
        input_changed = any(new.get(k) != self.values.get(k) for k in INPUT_PARAMETERS)
        resync = cfg.sensor.velocity_source != old.velocity_source or \
            settings.velocity_odom_sync != self.settings.velocity_odom_sync or \
            settings.sync_tolerance != self.settings.sync_tolerance
        self.values, self.settings = new, settings
        if input_changed:
            self._make_input_codecs()
        self.cfg = cfg
        self.backend.reconfigure(cfg)
        if resync:
            stale = self.assembler.stale
            self._make_assembler()
            self.assembler.stale = stale
            self._subscribe_odometry()
        return result

    # -- inputs -----------------------------------------------------------------------------
    # Every input is decoded and validated by its codec (msgs.limits.InputLimits) and its stamp
    # checked here; a rejected message is counted by reason and changes nothing.
    def _check_stamp(self, stamp: int, what: str) -> None:
        """Out of order: not after the last processed frame. Future: later than the node
        clock plus ``input.max_future`` (once the clock runs; relative to the clock, not to
        the last frame, so a pause in the mocap stream does not lock the input out). If the
        node clock steps back (a restarted simulator's sim time), the bound of the last reading
        stays until a stamp passes it: lenient by at most the step."""
        last = self.assembler.last_ns
        if last is not None and stamp <= last:
            raise MessageError(f'{what}: stamp {stamp} ns not after the last processed '
                               f'frame {last} ns', 'out_of_order')
        # the clock is read (~6 us) only when the stamp passes the bound of the last reading:
        # about once per max_future in a healthy stream instead of for every message
        if stamp <= self._future_bound_ns:
            return
        now = self.get_clock().now().nanoseconds
        if now <= 0:        # sim time before the first /clock: no bound yet
            return
        self._future_bound_ns = now + self.limits.max_future_ns
        if stamp > self._future_bound_ns:
            raise MessageError(f'{what}: stamp {stamp} ns more than input.max_future '
                               f'ahead of the clock ({now} ns)', 'future')

    def _on_pose_array(self, msg):
        try:
            stamp, x, y, th = self._c_array.decode(msg)
            self._check_stamp(stamp, tp.POSE_ARRAY)
        except Exception as exc:  # noqa: BLE001 -- an input boundary: count, never raise
            self._reject(tp.POSE_ARRAY, exc)
            return
        self._process(self.assembler.add_poses(stamp, x, y, th))

    def _on_pose(self, i, msg):
        try:
            stamp, x, y, th = self._c_pose.decode(msg)
            self._check_stamp(stamp, f'{self.robots[i]}/pose')
        except Exception as exc:  # noqa: BLE001
            if getattr(exc, 'reason', '') == 'out_of_order':
                self.mocap.late[i] += 1      # a body arriving after its frame was processed
            self._reject(f'{self.robots[i]}/pose', exc)
            return
        self._process(self.mocap.add_pose(self.assembler, i, stamp, x, y, th))

    def _on_odom(self, i, msg):
        try:
            stamp, v, w = self._c_odom[i].decode_twist(msg)
            if self.assembler.need_twist:
                self._check_stamp(stamp, f'{self.robots[i]}/odom')
        except Exception as exc:  # noqa: BLE001
            self._reject(f'{self.robots[i]}/odom', exc)
            return
        if self.assembler.need_twist:
            self._process(self.assembler.add_twist(i, stamp, v, w))
        elif self.cfg.sensor.velocity_source == 'plant':     # velocity.odom_sync latest
            self._keep_latest(i, stamp, v, w)

    def _on_wheel_states(self, msg):
        """``formation/wheel_states``: every robot's (v, w) from its wheel speeds."""
        try:
            stamp, v, w = self._c_states.decode(msg)
            if self.assembler.need_twist:
                self._check_stamp(stamp, tp.WHEEL_STATES)
        except Exception as exc:  # noqa: BLE001
            self._reject(tp.WHEEL_STATES, exc)
            return
        if self.assembler.need_twist:
            self._process(self.assembler.add_twists(stamp, v, w))
        elif self.cfg.sensor.velocity_source == 'plant':     # velocity.odom_sync latest
            for i in range(len(self.robots)):
                self._keep_latest(i, stamp, v[i], w[i])

    # -- control step -----------------------------------------------------------------------
    def _keep_latest(self, i, stamp, v, w):
        """``velocity.odom_sync: latest``: keep each robot's newest (stamp, v, w)."""
        latest = self.latest_odom
        if i not in latest or stamp >= latest[i][0]:
            latest[i] = (stamp, v, w)

    def _with_latest_odom(self, frame):
        """The frame with the newest odometry twist of every robot, or None (counted
        stale) when one is missing or older than 0.1 s before the frame's stamp."""
        stamp = frame[0]
        latest = self.latest_odom
        if len(latest) < len(self.robots) or any(
                stamp - latest[i][0] > 100_000_000 for i in range(len(self.robots))):
            self.assembler.stale += 1
            return None
        v = np.array([latest[i][1] for i in range(len(self.robots))])
        w = np.array([latest[i][2] for i in range(len(self.robots))])
        return frame[:4] + (v, w)

    def _process(self, frame):
        if frame is not None and frame[4] is None and \
                self.cfg.sensor.velocity_source == 'plant':
            frame = self._with_latest_odom(frame)
        if frame is None:
            return
        t_in = time.perf_counter()
        stamp, x, y, th, v, w = frame
        self.stamps_ns.append(stamp)
        self.queue_ns.append(time.time_ns() - stamp)
        self.last_frame_ns = self._now_ns()
        self._last_xy = (x, y)
        if self.stale_input:
            self.stale_input = False
            self.get_logger().info('pose frames back: control resumes')
        res = self.backend.step(stamp, x, y, th, v, w)
        if self.missing:   # policy: hold the whole fleet at rest while a driver is missing
            self._publish_zero(stamp)
        else:
            tau_l, tau_r = res.tau_l, res.tau_r
            finite = np.logical_and.reduce     # ndarray.all without its Python wrapper
            if not (finite(np.isfinite(tau_l), axis=None) and
                    finite(np.isfinite(tau_r), axis=None)):
                # never a NaN on a wheel: validated inputs should make this unreachable
                self.rejected_by['non_finite_output'] += 1
                self.get_logger().error('non-finite wheel torques, commanding zero',
                                        throttle_duration_sec=1.0)
                tau_l = tau_r = np.zeros(len(tau_l))
            self._publish_torques(tau_l, tau_r, stamp)
        self.latency_ns.append(time.time_ns() - stamp)
        self.compute_s.append(time.perf_counter() - t_in)
        # one theta_hat per frame while someone listens (the lock-step simulator audits V
        # with it, APBVC; the recorder)
        theta = self._fast('pub_theta')
        if theta.subscription_count() > 0:
            theta.publish(self._c_theta.encode(res.theta_hat))
        res = self.backend.account()
        energy = self._fast('pub_energy')
        if energy.subscription_count() > 0:
            energy.publish(self._c_energy.encode(
                (res.V, res.kappa_s, res.phi, res.dissipated)))
        period = 1e9 / self.settings.diagnostics_rate
        if self._last_diag_ns is None or stamp - self._last_diag_ns >= period - 1:
            self._last_diag_ns = stamp
            # built from Python message objects (~0.5-1 ms with markers): only for listeners
            if self._fast('pub_diag').subscription_count() > 0 or \
                    self._fast('pub_markers').subscription_count() > 0:
                self.publish_diagnostics(stamp, x, y)
        self.gc_policy.after_frame()      # realtime.gc frame: the frame is out, collect now

    def diagnostics(self) -> dict:
        """The KeyValues of ``formation/diagnostics`` as a dict."""
        st = self.backend.status()
        return {'scheme': st['scheme'], 'uncertainty': self.values['uncertainty'],
                'sigma': st['sigma'], 'switches': st['switches'],
                'converged': st['converged'], 't_conv': st['t_conv'],
                'stopped': st['stopped'], 'phi': st['phi'], 'rejected_inputs': self.rejected,
                'stale_inputs': self.assembler.stale, 'robots': self.robots,
                **{f'rejected.{k}': n for k, n in self.rejected_by.items()},
                'stale_input': self.stale_input, 'pose_age': self._pose_age(),
                'missing_drivers': list(self.missing), 'holding': self.holding,
                **self._mocap_report()}

    def _pose_age(self):
        if self.last_frame_ns is None:
            return None
        return (self._now_ns() - self.last_frame_ns) * 1e-9

    def _mocap_report(self) -> dict:
        """Per-body missing/late counts and the bodies silent for over 0.5 s of frame time
        (per-robot input only)."""
        if self.mocap is None:
            return {}
        now = self.assembler.last_ns if self.assembler.last_ns is not None else 0
        silent = self.mocap.silent(max(now, max(self.mocap.last_stamp)), 500_000_000)
        return {**self.mocap.report(), 'mocap_silent': silent,
                'mocap_topics': self.pose_topics}

    def publish_diagnostics(self, stamp, x, y):
        """Publish diagnostics and markers for the frame at ``stamp``."""
        d = self.diagnostics()
        level = 0 if not (d['rejected_inputs'] or d['stale_inputs']) else 1
        if d['rejected.non_finite_output']:
            level = 2
        msg = 'converged' if d['converged'] else 'running'
        if d['missing_drivers']:
            level, msg = 2, f'driver missing: {",".join(d["missing_drivers"])}; fleet held'
        if d['stale_input']:
            level, msg = 2, 'stale pose input: zero torque'
        # as CDR bytes (nodes.msgs.display), through the per-frame publish path
        self._fast('pub_diag').publish(diagnostics_cdr(STATUS_NAME, d, stamp, level, msg))
        form = self.cfg.formation
        cx = float(np.mean(x - form.ox))
        cy = float(np.mean(y - form.oy))
        markers = self._c_markers
        if markers is None or markers[0] is not form:
            markers = self._c_markers = (form, MarkersCodec(len(self.robots), form.edges))
        self._fast('pub_markers').publish(markers[1].encode(form.ox + cx, form.oy + cy, x, y,
                                                            stamp))


def main(args=None) -> int:
    """``ros2 run pbc_formation controller [--ros-args --params-file FILE]``."""
    return run_executable('controller', 'controller [--ros-args --params-file FILE]',
                          __doc__, ControllerNode, args)


if __name__ == '__main__':
    sys.exit(main())
