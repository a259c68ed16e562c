"""Simulator node: the plant with the true parameters, standing in for VICON.

State: a :class:`~pbc_formation.core.loop.FrameLoop` (the core's closed loop stepped frame
by frame: plant state, frame index, true energy ledger, seeded noise/drop generators), the
held wheel command of every robot and its stamp, the latest ``formation/theta_hat``.

Inputs: ``<robot>/wheel_cmd`` (JointState, effort [tau_L, tau_R] [N m], held; a command
older than ``cmd_timeout`` or a stop (zero on both wheels) is braked by the motor drivers,
``brake.damping``), ``formation/theta_hat`` (the APBVC term of the audited V); with
``driver.output: velocity`` ``<robot>/cmd_vel`` (TwistStamped) instead of ``wheel_cmd``,
tracked by the base's wheel-speed loop (``base.bandwidth``, ``base.torque_limit``).

Outputs, once per frame (``control_rate``): ``mocap/poses`` (PoseArray), ``sim/energy``
(the true audit), and while subscribed ``/clock``, ``<robot>/pose`` (under
``mocap.topic_pattern`` / ``mocap.bodies``), ``<robot>/odom``, ``formation/wheel_states``;
after a rejected input, at most once a second, ``formation/diagnostics``. In real time, an
output that only viewers read (:data:`~pbc_formation.nodes.topics.VIEWER_NODES`: the
Foxglove bridge, a recorder) goes out once every robot's command for the frame came back
(else before the next frame), off the pose-to-torque path; the same message and stamp.

Modes: ``lockstep: true`` advances one control period only when the commands stamped with the
last published frame arrived from every robot (and, for APBVC, that frame's theta_hat), or
after ``lockstep_timeout`` of wall time; frame k is stamped k / control_rate from 0.
``lockstep: false`` paces at wall-clock rate with a steady timer and stamps frames with the
system clock, like a mocap driver. The run ends after ``duration`` (the last frame is
published, :attr:`SimulatorNode.done` resolves with the summary; ``main`` then exits).

Parameters: the scenario table plus ``mocap.latency``, ``mocap.drop_rate``,
``mocap.jitter``, ``lockstep``, ``lockstep_timeout``, ``cmd_timeout``, ``brake.damping``.
Live: ``mocap.position_noise``, ``mocap.yaw_noise``, ``cmd_timeout``, ``lockstep_timeout``,
``brake.damping``; a change of any other one is refused with a reason. Topics, parameters
and the mocap faults in full: docs/nodes.md.
"""

from __future__ import annotations

import sys
import time

import numpy as np
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.task import Future

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseArray, PoseStamped, TwistStamped
from nav_msgs.msg import Odometry
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from pbc_formation.core.config import Config
from pbc_formation.core.loop import FrameLoop
from pbc_formation.core.textfmt import number, seconds
from pbc_formation.nodes.msgs.arrays import SIM_ENERGY_FIELDS, ArrayCodec
from pbc_formation.nodes.msgs.fields import ClockCodec
from pbc_formation.nodes.msgs.limits import MessageError
from pbc_formation.nodes.msgs.odometry import OdometryCodec, twist_stamped_to_vw
from pbc_formation.nodes.msgs.poses import PoseArrayCodec, PoseStampedCodec
from pbc_formation.nodes.msgs.wheels import FleetWheelStateCodec, WheelCodec
from pbc_formation.nodes import topics as tp
from pbc_formation.nodes.mocap import pose_topics
from pbc_formation.nodes.rejections import InputRejections
from pbc_formation.nodes.parameters import (CheckedParameters, check_changes,
                                            declare_from_table, run_executable)
from pbc_formation.nodes.schema import (FILE_PARAMETERS, SIMULATOR_LIVE, SIMULATOR_PARAMETERS,
                                        NodeSettings)

__all__ = ['SimulatorNode', 'SIMULATOR_PARAMETERS', 'main']

START_SETTLE_S = 0.5   # wall time between "all endpoints matched" and frame 0 (auto start)
READERS_PERIOD_S = 0.1  # real time: how often the readers of the listener outputs are counted


class SimulatorNode(CheckedParameters, InputRejections, Node):
    """See the module docstring. ``**kwargs`` go to :class:`rclpy.node.Node`."""

    def __init__(self, node_name: str = 'simulator', *, autostart: bool = True, **kwargs):
        super().__init__(node_name, **kwargs)
        if self.get_parameter('use_sim_time').value:
            raise ValueError('simulator: use_sim_time must be false (it publishes /clock)')
        self.values = declare_from_table(self, SIMULATOR_PARAMETERS)
        self.cfg = Config(dict(self.values), FILE_PARAMETERS)
        self.settings = NodeSettings.from_values(self.values)
        sensor, timing = self.cfg.sensor, self.cfg.timing
        latency = int(round(sensor.latency * timing.control_rate))
        self.backend = FrameLoop(self.cfg, latency, sensor.drop_rate, sensor.jitter,
                                 self.cfg.actuator.brake_damping)
        self.robots = list(self.cfg.fleet.names)
        n = self.backend.n
        self.lockstep = self.settings.lockstep
        self.cmd_l = np.zeros(n)
        self.cmd_r = np.zeros(n)
        self.cmd_stamp = np.full(n, -1, dtype=np.int64)   # ns, -1: none yet
        self.frame_l = np.zeros(n)      # lock-step: the command stamped with the frame
        self.frame_r = np.zeros(n)
        self.got = np.zeros(n, dtype=bool)
        self.need_theta = self.backend.scheme == 'apbvc'
        self.got_theta = False
        self.theta_hat = self.backend.theta_hat0.copy()
        self.waiting_ns = None
        self.wait_since = 0.0
        self.started = False
        self.autostart = autostart
        self._ready_since = None
        self.finished = False
        self.rejection_status = 'pbc_formation/simulator'
        self._init_rejections()
        self.lockstep_timeouts = 0
        self.done = Future()
        self.time_listeners = []   # in process: callables(now_ns) told each new frame time
        # in process, real time: callables() told once a frame's outputs are all out (its
        # commands came back, or the next frame is due): the Foxglove feed's batch
        self.answered_listeners = []
        self._last_stamp = 0
        # per-frame messages go out and come in as CDR bytes (nodes.msgs' fast path)
        self._c_clock = ClockCodec()
        self._c_energy = ArrayCodec(SIM_ENERGY_FIELDS, len(SIM_ENERGY_FIELDS))
        self._c_array = PoseArrayCodec(n)
        self._c_pose = PoseStampedCodec()
        self._c_odom = [OdometryCodec(r) for r in self.robots]
        fl = self.cfg.fleet
        self._c_states = FleetWheelStateCodec(self.robots, fl.wheel_radius, fl.half_track)
        self._c_wheel = WheelCodec()
        self._c_theta = ArrayCodec(','.join(self.robots), n)
        # publishers
        self.pub_clock = tp.quiet_publisher(self, ClockMsg, tp.CLOCK)
        self.pub_array = tp.quiet_publisher(self, PoseArray, tp.POSE_ARRAY)
        self.pub_energy = tp.quiet_publisher(self, Float64MultiArray, tp.SIM_ENERGY)
        bodies = self.settings.mocap_bodies
        self.pose_topics = pose_topics(self.settings.mocap_topic_pattern, self.robots,
                                       bodies and list(bodies))  # as a mocap driver names them
        self.pub_pose = [tp.quiet_publisher(self, PoseStamped, name, tp.SENSOR)
                         for name in self.pose_topics]
        self.pub_diag = tp.quiet_publisher(self, DiagnosticArray, tp.DIAGNOSTICS)
        self.pub_odom = [tp.quiet_publisher(self, Odometry, tp.robot_topic(r, tp.ODOM))
                         for r in self.robots]
        self.pub_wheel_states = tp.quiet_publisher(self, JointState, tp.WHEEL_STATES)
        # the per-frame publish path (topics.RawPublisher: no per-call Python checks)
        self._fast = tp.FastPublishers(self)
        # real time: the listener outputs that only viewers read wait for the commands
        self._viewer_only = {}       # publisher -> True: only viewers read it (_check_readers)
        self._reader_counts = {}     # publisher -> its DDS reader count when classified
        self._readers_at = 0.0       # time.monotonic() of the next count
        self._pending = False        # a frame's viewer-only outputs wait (_flush)
        self._pending_frame = None
        self._pending_stamp = -1
        # subscriptions
        self.sub_theta = self.create_subscription(Float64MultiArray, tp.THETA_HAT,
                                                  self._on_theta_hat, tp.RELIABLE,
                                                  raw=True, **tp.QUIET_SUB)
        # the commands: wheel torques, or a velocity base's twist (v, w) from <robot>/cmd_vel
        # (TwistStamped, read as a message), held in cmd_l / cmd_r (frame_l / frame_r)
        self.velocity_base = self.cfg.actuator.output == 'velocity'
        kind, topic, on_cmd = (TwistStamped, tp.CMD_VEL, self._on_cmd_vel) if \
            self.velocity_base else (JointState, tp.WHEEL_CMD, self._on_wheel_cmd)
        self.sub_cmd = [self.create_subscription(
            kind, tp.robot_topic(r, topic), lambda msg, i=i: on_cmd(i, msg), tp.RELIABLE,
            raw=not self.velocity_base, **tp.QUIET_SUB) for i, r in enumerate(self.robots)]
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        if self.lockstep:
            self.timer = self.create_timer(0.01, self._watch, clock=self._steady)
        else:
            self.timer = self.create_timer(self.cfg.control_period, self._tick,
                                           clock=self._steady)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.get_logger().info(
            f'{n} robots, scheme {self.backend.scheme}, {timing.control_rate:g} Hz, '
            f'{"lock-step" if self.lockstep else "real-time"}, duration {timing.duration:g} s')

    # -- parameters -------------------------------------------------------------------------
    def _on_set_parameters(self, params):
        result, new, cfg = check_changes(self.values, params)
        if result.successful:
            fixed = sorted(k for k in new if k not in SIMULATOR_LIVE and
                           new[k] != self.values.get(k))
            if fixed:
                result.successful = False
                result.reason = (f'{fixed[0]}: set at start only (--ros-args -p / a params '
                                 f'file); live: {", ".join(sorted(SIMULATOR_LIVE))}')
                return result
            self.values, self.settings = new, NodeSettings.from_values(new)
            self.backend.set_noise(cfg.sensor.position_noise, cfg.sensor.yaw_noise)
            self.backend.set_brake(cfg.actuator.brake_damping)
            self.cfg = cfg
        return result

    # -- graph readiness ----------------------------------------------------------------------
    def endpoints_ready(self) -> bool:
        """Some controller reads the poses and every robot's command topic has a writer."""
        reader = self.pub_array.get_subscription_count() > 0 or all(
            p.get_subscription_count() > 0 for p in self.pub_pose)
        writers = all(self.count_publishers(s.topic_name) > 0 for s in self.sub_cmd)
        return reader and writers

    def start(self) -> None:
        """Publish frame 0 (lock-step) / start the wall-clock ticks (real time)."""
        if self.started:
            return
        self.started = True
        self.backend.wall0 = time.perf_counter()
        if self.lockstep and not self._publish_frame():
            self._advance()   # frame 0 dropped or delayed (mocap faults): go on to the next

    def _maybe_autostart(self) -> None:
        if self.started or not self.autostart:
            return
        now = time.monotonic()
        if not self.endpoints_ready():
            self._ready_since = None
            return
        if self._ready_since is None:
            self._ready_since = now
        if now - self._ready_since >= START_SETTLE_S:
            self.start()

    # -- callbacks ----------------------------------------------------------------------------
    def _on_theta_hat(self, msg):
        try:
            vals = self._c_theta.decode(msg)
        except Exception as exc:  # noqa: BLE001 -- an input boundary: count, never raise
            self._reject(tp.THETA_HAT, exc)
            return
        self.theta_hat = vals
        if self.lockstep and self.waiting_ns is not None and self.need_theta:
            # the controller publishes theta_hat and then the torques for one frame
            self.got_theta = True
            self._maybe_advance()

    def _on_wheel_cmd(self, i: int, msg):
        try:
            stamp, tau_l, tau_r = self._c_wheel.decode(msg)
        except Exception as exc:  # noqa: BLE001
            self._reject(f'{self.robots[i]}/wheel_cmd', exc)
            return
        self._hold(i, stamp, tau_l, tau_r)

    def _hold(self, i: int, stamp: int, a: float, b: float):
        """Robot i's valid command (wheel torques, or a velocity base's twist) stamped
        ``stamp``: held if it is the newest, and the lock-step frame's if it answers it."""
        if stamp >= self.cmd_stamp[i]:
            self.cmd_l[i] = a
            self.cmd_r[i] = b
            self.cmd_stamp[i] = stamp
            if self._pending and stamp >= self._pending_stamp and \
                    (self.cmd_stamp >= self._pending_stamp).all():
                self._flush()        # the frame is answered: its viewers' outputs now
        if self.lockstep and stamp == self.waiting_ns:
            self.frame_l[i] = a
            self.frame_r[i] = b
            self.got[i] = True
            self._maybe_advance()

    def _on_cmd_vel(self, i: int, msg):
        try:
            stamp, v_cmd, w_cmd = twist_stamped_to_vw(msg)
        except (MessageError, ValueError) as exc:
            self._reject(f'{self.robots[i]}/cmd_vel', exc)
            return
        self._hold(i, stamp, v_cmd, w_cmd)

    def diagnostics(self) -> dict:
        """The KeyValues of the simulator's status on ``formation/diagnostics``."""
        return {'rejected_inputs': self.rejected,
                **{f'rejected.{k}': n for k, n in self.rejected_by.items()},
                'lockstep_timeouts': self.lockstep_timeouts, 't': self.backend.t}

    def _rejection_stamp(self) -> int:
        return self._last_stamp     # rejection reports (InputRejections) in frame time

    def _all_got(self) -> bool:
        return np.count_nonzero(self.got) == len(self.got)   # got.all(), a tenth the cost

    def _maybe_advance(self):
        if self._all_got() and (self.got_theta or not self.need_theta):
            self._advance()

    def _watch(self):
        """Lock-step supervision (10 ms wall timer): auto start and command timeout."""
        if not self.started:
            self._maybe_autostart()
            return
        if self.finished or self.waiting_ns is None:
            return
        if time.monotonic() - self.wait_since > self.settings.lockstep_timeout:
            self.lockstep_timeouts += 1
            missing = [r for r, g in zip(self.robots, self.got) if not g]
            self.get_logger().warning(
                f'lock-step: no command from {missing} for frame t = {self.backend.t:.4f} s '
                f'within {self.settings.lockstep_timeout:g} s; advancing with held commands',
                throttle_duration_sec=1.0)
            self._advance()

    def _tick(self):
        """Real-time mode: one frame per wall-clock control period."""
        if not self.started:
            self._maybe_autostart()
            if not self.started:
                return
            self._publish_frame()
            return
        if self.finished:
            return
        self._advance()

    # -- stepping -------------------------------------------------------------------------
    def _held_torques(self):
        """Commands to hold and the brake mask: in lock-step the ones stamped with the frame
        (deterministic), else (and for robots that missed the frame) the latest.

        The motor drivers brake (:meth:`FrameLoop.advance`) a robot whose command is
        older than ``cmd_timeout`` (or none came yet) or is a stop command: exactly zero
        on both wheels, which is what a driver sends on its watchdog and on e-stop."""
        if self.lockstep and self._all_got():    # the usual lock-step case, no masks needed
            tau_l, tau_r = self.frame_l.copy(), self.frame_r.copy()
            return tau_l, tau_r, (tau_l == 0.0) & (tau_r == 0.0)
        age = (self._last_stamp - self.cmd_stamp) * 1e-9
        fresh = (self.cmd_stamp >= 0) & (age <= self.settings.cmd_timeout)
        tau_l = np.where(fresh, self.cmd_l, 0.0)
        tau_r = np.where(fresh, self.cmd_r, 0.0)
        if self.lockstep:
            fresh = fresh | self.got
            tau_l = np.where(self.got, self.frame_l, tau_l)
            tau_r = np.where(self.got, self.frame_r, tau_r)
        brake = ~fresh | ((tau_l == 0.0) & (tau_r == 0.0))
        return tau_l, tau_r, brake

    def _advance(self):
        """Hold the commands over one period, then publish the next frame(s)."""
        if self._pending:
            self._flush()            # a command missed the last frame: its outputs first
        while True:
            a, b, brake = self._held_torques()
            # wheel torques with the motor drivers' brake mask, or a velocity base's twist
            # (v, w) tracked by its wheel-speed loop (a stale command: zero twist, it brakes)
            if self.velocity_base:
                self.backend.advance_velocity(a, b)
            else:
                self.backend.advance(a, b, brake)
            published = self._publish_frame()
            if published or self.finished or not self.lockstep:
                return
            # a dropped / delayed frame: nothing to wait for in lock-step

    def _publish_frame(self) -> bool:
        """Measure and publish the current frame; True when a pose frame went out."""
        be = self.backend
        frame = be.measure(self.theta_hat)
        # real time: stamped with the system clock at publication, as a mocap driver does
        stamp = be.stamp_ns() if self.lockstep else time.time_ns()
        if frame is not None and not self.lockstep and be.latency_frames == 0:
            frame.stamp_ns = stamp
        self._last_stamp = stamp
        # /clock before the frame: a recorder on sim time logs frame k at k's clock
        clock = self._fast('pub_clock')
        if clock.subscription_count() > 0:    # in process nobody needs /clock
            clock.publish(self._c_clock.encode(stamp))
        for listener in self.time_listeners:
            listener(stamp)
        self.got[:] = False
        self.got_theta = False
        self.waiting_ns = None
        if self._diag_pending:
            self._report_rejections()
        if frame is not None:
            self._send(frame)
        self._outputs(frame, False)
        if not self.lockstep:
            self._pending, self._pending_frame = True, frame
            self._pending_stamp = -1 if frame is None else frame.stamp_ns
        if be.done:
            self._finish()
        return frame is not None

    def _send(self, fr):
        # the pose frame first (all a controller on differentiated velocities waits for),
        # then (_outputs) the odometry, sent only while someone subscribes
        self._fast('pub_array').publish(self._c_array.encode(fr.x, fr.y, fr.th, fr.stamp_ns))
        self.waiting_ns = fr.stamp_ns
        self.wait_since = time.monotonic()

    def _outputs(self, fr, later: bool) -> None:
        """The outputs of frame ``fr`` (None: dropped) sent only while someone subscribes:
        ``later`` False those a control node may read, with the frame; True those that only
        viewers read (:meth:`_check_readers`; real time), once the frame is answered."""
        only = self._viewer_only
        if fr is not None:
            stamp = fr.stamp_ns
            states = self._fast('pub_wheel_states')
            if only.get(self.pub_wheel_states, False) is later and \
                    states.subscription_count() > 0:
                states.publish(self._c_states.encode(fr.v.tolist(), fr.w.tolist(), stamp))
            raw_odom, raw_pose = self._fast('pub_odom'), self._fast('pub_pose')
            odom = [i for i, pub in enumerate(raw_odom) if only.get(self.pub_odom[i], False)
                    is later and pub.subscription_count() > 0]
            if odom:
                tx, ty, tth = fr.true_x.tolist(), fr.true_y.tolist(), fr.true_th.tolist()
                tv, tw = fr.v.tolist(), fr.w.tolist()
                for i in odom:
                    raw_odom[i].publish(self._c_odom[i].encode(tx[i], ty[i], tth[i], tv[i],
                                                               tw[i], stamp))
            poses = [i for i, pub in enumerate(raw_pose) if only.get(self.pub_pose[i], False)
                     is later and pub.subscription_count() > 0]
            if poses:
                mx, my, mth = fr.x.tolist(), fr.y.tolist(), fr.th.tolist()
                for i in poses:
                    raw_pose[i].publish(self._c_pose.encode(mx[i], my[i], mth[i], stamp))
        energy = self._fast('pub_energy')
        if only.get(self.pub_energy, False) is later and energy.subscription_count() > 0:
            energy.publish(self._c_energy.encode(self.backend.energy))

    def _flush(self) -> None:
        """Real time: the pending frame's viewer-only outputs (before the plant moves on:
        the frame's audit), then, at most every :data:`READERS_PERIOD_S`, the readers."""
        fr, self._pending, self._pending_frame = self._pending_frame, False, None
        self._outputs(fr, True)
        for listener in self.answered_listeners:
            listener()
        self._check_readers()

    def _check_readers(self) -> None:
        """Which listener outputs only viewers read: a publisher whose DDS reader count
        changed is looked up in the ROS graph (off the pose-to-torque path: from
        :meth:`_flush`); viewer-only when every reader's node is in
        :data:`~pbc_formation.nodes.topics.VIEWER_NODES` (none: an in-process recorder's
        tap at most). Until the graph shows as many readers as DDS counts: not."""
        now = time.monotonic()
        if now < self._readers_at:
            return
        self._readers_at = now + READERS_PERIOD_S
        counts = self._reader_counts
        for pub in (self.pub_wheel_states, *self.pub_odom, *self.pub_pose, self.pub_energy):
            n = pub.get_subscription_count()
            if counts.get(pub) == n:
                continue
            readers = self.get_subscriptions_info_by_topic(pub.topic_name)
            settled = len(readers) == n
            self._viewer_only[pub] = settled and all(
                r.node_name in tp.VIEWER_NODES for r in readers)
            counts[pub] = n if settled else None

    def _finish(self):
        if self.finished:
            return
        self.finished = True
        if self._pending:
            self._flush()            # the last frame's: nothing lost
        self.waiting_ns = None
        summary = self.backend.summary()
        summary['lockstep_timeouts'] = self.lockstep_timeouts
        self.get_logger().info(
            f'done: t = {number(self.backend.t, ".3f", "s")}, phi_final '
            f'{number(summary["phi_final"], ".3e", "J")}, t_conv {seconds(summary["t_conv"])}'
            f', wall {number(summary["wall_s"], ".2f", "s")}')
        if not self.done.done():
            self.done.set_result(summary)


def main(args=None) -> int:
    """``ros2 run pbc_formation simulator [--ros-args --params-file FILE]``."""
    return run_executable('simulator',
                          'simulator [--ros-args --params-file FILE [-p lockstep:=true]]',
                          __doc__, SimulatorNode, args, done=lambda node: node.done.done())


if __name__ == '__main__':
    sys.exit(main())
