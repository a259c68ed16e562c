"""``pbc-formation status``: a live table of a running suite in the terminal.

``pbc-formation status [--period S] [--once [--json] [--timeout S]]`` watches the suite in
this DDS domain (any process) and shows, refreshing every ``period`` like ``top``
(Ctrl-C to leave):

- per robot: pose (x, y [m], yaw [rad]) from ``mocap/poses``, speed [m/s] (the position
  change over the last ~0.1 s of frame stamps), wheel torques tau_L, tau_R [N m] (per-robot
  ``<robot>/wheel_torques`` or the fleet message), the driver's state from its heartbeat
  ``<robot>/driver_status`` (armed: heartbeat fresh, no e-stop, watchdog not zeroing;
  watchdog; e-stop; rejected and saturated commands);
- for the formation: phi and V [J] (``formation/energy``, the controller's estimate), the
  formation error [m] (of the poses, against the controller's shape), switches, converged,
  holding, frames rejected / stale / late (``formation/diagnostics``), Theta_hat
  (``formation/theta_hat``) against Theta = m d of the controller's parameters (read over
  its parameter services; left out when the controller does not answer).

``--once`` waits (up to ``--timeout``) for poses and energy, prints one snapshot and exits;
``--json`` prints it as one JSON object (:meth:`StatusMonitor.snapshot`). Nothing seen
within the timeout: one line on stderr, exit status 2.
"""

from __future__ import annotations

import json
import math
import sys
import threading
import time

from rclpy.node import Node

from pbc_formation.nodes.parameters import close_ros

__all__ = ['StatusMonitor', 'watch', 'format_table']

HEARTBEAT_STALE_S = 0.5         # a driver heartbeat older than this: the driver is not armed
SPEED_WINDOW_NS = 100_000_000


class StatusMonitor(Node):
    """Subscribes to the suite's outputs and keeps the newest of each; see the module doc.
    Callbacks on the node's executor; :meth:`snapshot` from any thread."""

    def __init__(self, node_name: str = 'status', **kwargs):
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseArray
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray

        from pbc_formation.nodes import topics as tp
        super().__init__(node_name, **kwargs)
        self._tp = tp
        self._types = {'DiagnosticArray': DiagnosticArray, 'JointState': JointState}
        self._lock = threading.Lock()
        self.poses = None               # (stamp_ns, x, y, yaw) lists
        self._history = []              # (stamp_ns, x, y) for the speed
        self.speed = None
        self.torques = {}               # robot -> (tau_l, tau_r)
        self.drivers = {}               # robot -> (monotonic s, {key: value})
        self.energy = None
        self.theta_hat = None
        self.controller = {}
        self.config = None              # the controller's Config, once read
        self._driver_subs = {}
        self._torque_subs = {}
        self.create_subscription(PoseArray, tp.POSE_ARRAY, self._on_poses, tp.RELIABLE)
        self.create_subscription(Float64MultiArray, tp.ENERGY, self._on_energy, tp.RELIABLE)
        self.create_subscription(Float64MultiArray, tp.THETA_HAT, self._on_theta, tp.RELIABLE)
        self.create_subscription(DiagnosticArray, tp.DIAGNOSTICS, self._on_diag, tp.RELIABLE)
        self.create_subscription(JointState, tp.FLEET_TORQUES, self._on_fleet, tp.RELIABLE)
        self._param_client = None
        self._config_thread = None
        self.create_timer(0.5, self._discover)

    # -- inputs ------------------------------------------------------------------------------

    def _discover(self) -> None:
        """Per-robot topics of the robots named by the controller (its theta_hat labels or
        its parameters), and the controller's parameters (on a thread: service waits)."""
        tp = self._tp
        robots = self.robots()
        for robot in robots:
            if robot not in self._driver_subs:
                self._driver_subs[robot] = self.create_subscription(
                    self._types['DiagnosticArray'], tp.robot_topic(robot, tp.DRIVER_STATUS),
                    lambda msg, r=robot: self._on_driver(r, msg), tp.HEARTBEAT)
                self._torque_subs[robot] = self.create_subscription(
                    self._types['JointState'], tp.robot_topic(robot, tp.WHEEL_TORQUES),
                    lambda msg, r=robot: self._on_torques(r, msg), tp.RELIABLE)
        if self.config is None and self._config_thread is None and any(
                name == 'controller' for name, _ in self.get_node_names_and_namespaces()):
            from rclpy.parameter_client import AsyncParameterClient
            ns = next(ns for name, ns in self.get_node_names_and_namespaces()
                      if name == 'controller')
            self._param_client = AsyncParameterClient(self, f'{ns.rstrip("/")}/controller')
            self._config_thread = threading.Thread(target=self._read_config, daemon=True)
            self._config_thread.start()

    def _read_config(self) -> None:
        from rclpy.parameter import parameter_value_to_python

        from pbc_formation.core.config import PARAMETERS, Config, parse_parameters
        from pbc_formation.nodes.param import remote_parameters, wait_future
        if not self._param_client.wait_for_services(timeout_sec=5.0):
            self._config_thread = None
            return
        listed = wait_future(self._param_client.list_parameters())
        names = [] if listed is None else [n for n in listed.result.names if n in PARAMETERS]
        values = remote_parameters(self._param_client, names) if names else None
        try:
            plain = {}
            for name, msg in (values or {}).items():
                value = parameter_value_to_python(msg)
                if value is None:
                    continue
                if isinstance(value, (list, tuple)) or hasattr(value, 'tolist'):
                    value = list(value)
                plain[name] = value
            cfg = Config(parse_parameters(plain))
        except Exception:  # noqa: BLE001 -- not our controller, or not answering: unknown
            cfg = None
        with self._lock:
            self.config = cfg
        if cfg is None:
            self._config_thread = None

    def robots(self) -> list[str]:
        with self._lock:
            if self.config is not None:
                return list(self.config.fleet.names)
            if self.theta_hat is not None and self.theta_hat[1]:
                return list(self.theta_hat[1])
        return []

    def _on_poses(self, msg) -> None:
        from pbc_formation.nodes.msgs.fields import quaternion_to_yaw
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        x = [p.position.x for p in msg.poses]
        y = [p.position.y for p in msg.poses]
        yaw = [quaternion_to_yaw(p.orientation) for p in msg.poses]
        with self._lock:
            self.poses = (stamp, x, y, yaw)
            hist = self._history = [h for h in self._history
                                    if stamp - h[0] <= SPEED_WINDOW_NS and h[0] < stamp and
                                    len(h[1]) == len(x)] + [(stamp, x, y)]
            t0, x0, y0 = hist[0]
            if stamp > t0:
                dt = (stamp - t0) * 1e-9
                self.speed = [math.hypot(a - b, c - d) / dt
                              for a, b, c, d in zip(x, x0, y, y0)]

    def _on_energy(self, msg) -> None:
        with self._lock:
            self.energy = list(msg.data)

    def _on_theta(self, msg) -> None:
        labels = msg.layout.dim[0].label.split(',') if msg.layout.dim else []
        with self._lock:
            self.theta_hat = (list(msg.data), labels)

    def _on_diag(self, msg) -> None:
        for status in msg.status:
            if status.name == 'pbc_formation/controller':
                with self._lock:
                    self.controller = {kv.key: kv.value for kv in status.values}

    def _on_driver(self, robot: str, msg) -> None:
        if msg.status:
            with self._lock:
                self.drivers[robot] = (time.monotonic(),
                                       {kv.key: kv.value for kv in msg.status[0].values})

    def _on_torques(self, robot: str, msg) -> None:
        if len(msg.effort) >= 2:
            with self._lock:
                self.torques[robot] = (float(msg.effort[0]), float(msg.effort[1]))

    def _on_fleet(self, msg) -> None:
        with self._lock:
            for name, value in zip(msg.name, msg.effort):
                robot, _, side = name.rpartition('/')
                left, right = self.torques.get(robot, (None, None))
                if side == 'left':
                    left = float(value)
                elif side == 'right':
                    right = float(value)
                self.torques[robot] = (left, right)

    # -- output ------------------------------------------------------------------------------

    def ready(self) -> bool:
        with self._lock:
            return self.poses is not None and self.energy is not None

    def snapshot(self) -> dict:
        """The newest state as plain data (None where nothing was seen)."""
        from pbc_formation.core.formation import formation_error
        robots = self.robots()
        now = time.monotonic()
        with self._lock:
            poses, speed, cfg = self.poses, self.speed, self.config
            rows = []
            for i, robot in enumerate(robots):
                pose = (None, None, None) if poses is None or i >= len(poses[1]) else (
                    poses[1][i], poses[2][i], poses[3][i])
                seen, values = self.drivers.get(robot, (None, {}))
                age = None if seen is None else now - seen
                estop = values.get('estopped') == 'true'
                zeroed = values.get('zeroed') == 'true'
                tau = self.torques.get(robot, (None, None))
                rows.append({
                    'name': robot, 'x': pose[0], 'y': pose[1], 'yaw': pose[2],
                    'speed': None if speed is None or i >= len(speed) else speed[i],
                    'tau_l': tau[0], 'tau_r': tau[1],
                    'driver': None if seen is None else {
                        'armed': age <= HEARTBEAT_STALE_S and not estop and not zeroed,
                        'watchdog': zeroed, 'estop': estop, 'heartbeat_age_s': age,
                        'rejected': _int(values.get('rejected')),
                        'saturated': _int(values.get('saturated'))}})
            energy = self.energy
            theta = self.theta_hat
            ctrl = dict(self.controller)
        error = None
        if cfg is not None and poses is not None and len(poses[1]) == len(cfg.fleet.names):
            import numpy as np
            error = float(formation_error(np.asarray(poses[1]), np.asarray(poses[2]),
                                          cfg.formation.ox, cfg.formation.oy))
        return {
            'robots': rows,
            'formation': {
                'phi': None if energy is None else energy[2],
                'V': None if energy is None else energy[0],
                'formation_error_m': error,
                'switches': _int(ctrl.get('switches')),
                'converged': _bool(ctrl.get('converged')),
                'holding': _bool(ctrl.get('holding')),
                'scheme': ctrl.get('scheme'),
                'theta_hat': None if theta is None else theta[0],
                'theta_true': None if cfg is None else [float(v) for v in cfg.fleet.theta],
                'rejected_frames': _int(ctrl.get('rejected_inputs')),
                'stale_frames': _int(ctrl.get('stale_inputs')),
                # per-body mocap input only (late bodies of a frame already processed)
                'late_frames': _int(ctrl.get('mocap_late_total')),
            },
        }


def _int(text):
    try:
        return int(text)
    except (TypeError, ValueError):
        return None


def _bool(text):
    return None if text is None else text == 'true'


def _num(value, fmt: str = '{:+.3f}') -> str:
    return '-' if value is None else fmt.format(value)


def format_table(snap: dict) -> str:
    """The snapshot as the terminal table."""
    lines = [f'{"robot":<10} {"x [m]":>8} {"y [m]":>8} {"yaw":>7} {"v [m/s]":>8} '
             f'{"tau_L":>8} {"tau_R":>8}  driver']
    for r in snap['robots']:
        d = r['driver']
        if d is None:
            state = 'no heartbeat'
        else:
            state = ('armed' if d['armed'] else 'NOT ARMED') + \
                (' E-STOP' if d['estop'] else '') + (' watchdog' if d['watchdog'] else '') + \
                f' (rejected {d["rejected"]}, saturated {d["saturated"]})'
        lines.append(f'{r["name"]:<10} {_num(r["x"]):>8} {_num(r["y"]):>8} '
                     f'{_num(r["yaw"], "{:+.2f}"):>7} {_num(r["speed"]):>8} '
                     f'{_num(r["tau_l"]):>8} {_num(r["tau_r"]):>8}  {state}')
    f = snap['formation']
    lines.append('')
    lines.append(f'phi {_num(f["phi"], "{:.4g}")} J   V {_num(f["V"], "{:.4g}")} J   '
                 f'formation error {_num(f["formation_error_m"], "{:.4g}")} m   '
                 f'switches {_num(f["switches"], "{}")}   scheme {f["scheme"] or "-"}   '
                 f'converged {f["converged"]}   holding {f["holding"]}')
    hat, true = f['theta_hat'], f['theta_true']
    if hat is not None:
        pairs = [f'{h:.4f}' + (f'/{t:.4f}' if true is not None and i < len(true) else '')
                 for i, (h, t) in enumerate(zip(hat, true or [None] * len(hat)))]
        lines.append('Theta_hat' + (' / m d' if true is not None else '') + ': ' +
                     '  '.join(pairs))
    lines.append(f'frames rejected {_num(f["rejected_frames"], "{}")}   stale '
                 f'{_num(f["stale_frames"], "{}")}   late {_num(f["late_frames"], "{}")}')
    return '\n'.join(lines)


def watch(once: bool = False, as_json: bool = False, timeout_s: float = 15.0,
          period_s: float = 0.5) -> int:
    """``pbc-formation status``: the live table every ``period_s``, or with ``once`` one
    snapshot (JSON with ``as_json``) after waiting up to ``timeout_s`` for the suite; the
    exit status."""
    import os

    import rclpy
    from rclpy.context import Context

    from pbc_formation import PbcError
    from pbc_formation.nodes.bringup import default_executor, make_executor
    context = Context()
    rclpy.init(context=context, args=[])
    node = executor = None
    try:
        node = StatusMonitor(context=context)
        executor = make_executor(default_executor(), context)
        executor.add_node(node)
        if once:
            deadline = time.monotonic() + timeout_s
            # the poses and energy, then up to 2 s more for heartbeats, diagnostics, config
            while not node.ready() and time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.05)
            if not node.ready():
                raise PbcError(f'status: no suite seen within {timeout_s:g} s (no '
                               f'mocap/poses and formation/energy in ROS_DOMAIN_ID '
                               f'{os.environ.get("ROS_DOMAIN_ID", "0")})')
            more = min(deadline, time.monotonic() + 2.0)
            while time.monotonic() < more and (node.config is None or not node.controller or
                                               len(node.drivers) < len(node.robots())):
                executor.spin_once(timeout_sec=0.05)
            snap = node.snapshot()
            print(json.dumps(snap) if as_json else format_table(snap))
            return 0
        next_draw = 0.0
        while context.ok():
            executor.spin_once(timeout_sec=0.05)
            if time.monotonic() >= next_draw:
                next_draw = time.monotonic() + period_s
                sys.stdout.write('\x1b[H\x1b[2J' + format_table(node.snapshot()) + '\n')
                sys.stdout.flush()
    except KeyboardInterrupt:
        return 0
    finally:
        close_ros(node, executor, context)
    return 0
