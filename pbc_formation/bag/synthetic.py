"""A synthetic publisher of the suite's topic contract, for tests, benchmarks and demos.

State: the frame index k. Output: every topic of the suite (relative names) for a formation
that converges exponentially, s(t) = o_d + c + (s(0) - o_d - c) exp(-t / tau), headings
th_i(t) = omega t, so phi(t) = phi(0) exp(-2 t / tau) and t_conv is known in closed form.
Time stamps are sim time t = k / rate_hz (and ``/clock`` carries it).

Parameters: ``robots`` (names), ``rate_hz`` [Hz] frame rate in sim time, ``k_s`` [N/m],
``phi_stop`` [J], ``tau`` [s].
"""

from __future__ import annotations

import math

import numpy as np
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data

__all__ = ['SyntheticSuite', 'formation_phi', 'spin_until', 'BackgroundSpinner', 'wait_matched']


def formation_phi(x, y, ox, oy, edges, k_s) -> float:
    """phi(s) = 1/2 k_s sum over edges of |(s_i - o_i) - (s_j - o_j)|^2 [J] (5.3)."""
    ex = np.asarray(x) - ox
    ey = np.asarray(y) - oy
    return 0.5 * k_s * float(sum((ex[i] - ex[j]) ** 2 + (ey[i] - ey[j]) ** 2
                                 for i, j in edges))


class SyntheticSuite(Node):
    """Publishes one frame of every suite topic per :meth:`step`; counts what it published."""

    def __init__(self, *, robots=('r1', 'r2', 'r3', 'r4'), rate_hz: float = 240.0,
                 k_s: float = 200.0, phi_stop: float = 2e-5, tau: float = 2.0,
                 reliable_poses: bool = False, node_name: str = 'synthetic_suite', **kwargs):
        super().__init__(node_name, **kwargs)
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseArray, PoseStamped
        from nav_msgs.msg import Odometry
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray
        from visualization_msgs.msg import MarkerArray
        self.robots = list(robots)
        n = len(self.robots)
        self.rate_hz = float(rate_hz)
        self.k_s = float(k_s)
        self.phi_stop = float(phi_stop)
        self.tau = float(tau)
        ang = 2 * math.pi * np.arange(n) / n
        self.ox, self.oy = np.cos(ang), np.sin(ang)
        self.edges = [(i, (i + 1) % n) for i in range(n)] if n > 2 else [(0, 1)]
        rng = np.random.default_rng(1)
        self.x0 = self.ox + rng.uniform(-1, 1, n)
        self.y0 = self.oy + rng.uniform(-1, 1, n)
        self.theta_true = 0.1 * (1 + np.arange(n))
        self.k = 0
        sensor = qos_profile_sensor_data if not reliable_poses else QoSProfile(depth=1000)
        reliable = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        self._pubs = {}

        def pub(name, cls, qos=reliable):
            self._pubs[name] = self.create_publisher(cls, name, qos)

        pub('/clock', Clock)
        pub('mocap/poses', PoseArray)
        for r in self.robots:
            pub(f'{r}/pose', PoseStamped, sensor)
            pub(f'{r}/odom', Odometry)
            pub(f'{r}/wheel_torques', JointState)
            pub(f'{r}/wheel_cmd', JointState)
        pub('sim/energy', Float64MultiArray)
        pub('formation/energy', Float64MultiArray)
        pub('formation/theta_hat', Float64MultiArray)
        pub('formation/diagnostics', DiagnosticArray)
        pub('formation/markers', MarkerArray)
        self.counts = {self._pubs[name].topic_name: 0 for name in self._pubs}
        self._types = dict(Clock=Clock, PoseArray=PoseArray, PoseStamped=PoseStamped,
                           Odometry=Odometry, JointState=JointState,
                           Float64MultiArray=Float64MultiArray,
                           DiagnosticArray=DiagnosticArray, MarkerArray=MarkerArray)

    @property
    def publishers_by_topic(self):
        return {p.topic_name: p for p in self._pubs.values()}

    def run_info(self) -> dict:
        """The run information a bring-up would pass to the recorder."""
        return {'scheme': 'synthetic', 'uncertainty': '0.0', 'seed': '1',
                'config_file': '', 'robots': ','.join(self.robots), 'k_s': repr(self.k_s),
                'phi_stop': repr(self.phi_stop),
                'offsets_x': ','.join(repr(float(v)) for v in self.ox),
                'offsets_y': ','.join(repr(float(v)) for v in self.oy),
                'edges': ','.join(f'{i}-{j}' for i, j in self.edges),
                'theta_true': ','.join(repr(float(v)) for v in self.theta_true)}

    def state(self, t: float):
        """(x, y, th) at sim time t [s]."""
        c = np.mean(self.x0 - self.ox), np.mean(self.y0 - self.oy)
        decay = math.exp(-t / self.tau)
        x = self.ox + c[0] + (self.x0 - self.ox - c[0]) * decay
        y = self.oy + c[1] + (self.y0 - self.oy - c[1]) * decay
        th = np.full(len(self.robots), 0.3 * t)
        return x, y, th

    def phi(self, t: float) -> float:
        x, y, _ = self.state(t)
        return formation_phi(x, y, self.ox, self.oy, self.edges, self.k_s)

    def t_conv(self) -> float:
        """First frame time with phi <= phi_stop [s]."""
        k = 0
        while self.phi(k / self.rate_hz) > self.phi_stop:
            k += 1
        return k / self.rate_hz

    def _publish(self, name, msg):
        pub = self._pubs[name]
        pub.publish(msg)
        self.counts[pub.topic_name] += 1

    def step(self, extras: bool = True) -> float:
        """Publish frame k and advance; returns its sim time [s]. ``extras``: also the
        per-robot odometry, torques, commands and the diagnostics/markers (every 24th)."""
        T = self._types
        t = self.k / self.rate_hz
        sec, nsec = int(t), int(round((t - int(t)) * 1e9))
        if nsec >= 1_000_000_000:
            sec, nsec = sec + 1, nsec - 1_000_000_000
        x, y, th = self.state(t)
        clock = T['Clock']()
        clock.clock.sec, clock.clock.nanosec = sec, nsec
        self._publish('/clock', clock)
        frame = T['PoseArray']()
        frame.header.stamp = clock.clock
        frame.header.frame_id = 'world'
        for i, r in enumerate(self.robots):
            ps = T['PoseStamped']()
            ps.header = frame.header
            ps.pose.position.x, ps.pose.position.y = float(x[i]), float(y[i])
            ps.pose.orientation.z = math.sin(th[i] / 2)
            ps.pose.orientation.w = math.cos(th[i] / 2)
            frame.poses.append(ps.pose)
            self._publish(f'{r}/pose', ps)
        self._publish('mocap/poses', frame)
        phi = self.phi(t)
        energy = T['Float64MultiArray']()
        energy.layout.dim = [self._dim('V,kappa_s,phi,dissipated,residual', 5)]
        v0 = self.phi(0.0)
        energy.data = [phi + 0.01 * phi, 0.01 * phi, phi, v0 - 1.01 * phi, 0.0]
        self._publish('sim/energy', energy)
        if extras:
            fe = T['Float64MultiArray']()
            fe.layout.dim = [self._dim('V,kappa_s,phi,dissipated', 4)]
            fe.data = list(energy.data[:4])
            self._publish('formation/energy', fe)
            est = T['Float64MultiArray']()
            est.layout.dim = [self._dim(','.join(self.robots), len(self.robots))]
            est.data = [float(v) for v in self.theta_true * (1 - 0.5 * math.exp(-t))]
            self._publish('formation/theta_hat', est)
            for i, r in enumerate(self.robots):
                odom = T['Odometry']()
                odom.header = frame.header
                odom.pose.pose = frame.poses[i]
                self._publish(f'{r}/odom', odom)
                for name in ('wheel_torques', 'wheel_cmd'):
                    js = T['JointState']()
                    js.header = frame.header
                    js.name = ['left_wheel', 'right_wheel']
                    js.effort = [0.01 * i, -0.01 * i]
                    self._publish(f'{r}/{name}', js)
            if self.k % 24 == 0:
                self._publish('formation/diagnostics', self._diagnostics(t, phi))
                self._publish('formation/markers', T['MarkerArray']())
        self.k += 1
        return t

    def _dim(self, label, size):
        from std_msgs.msg import MultiArrayDimension
        return MultiArrayDimension(label=label, size=size, stride=size)

    def _diagnostics(self, t, phi):
        from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
        arr = self._types['DiagnosticArray']()
        status = DiagnosticStatus(name='pbc_formation/controller', message='running')
        conv = phi <= self.phi_stop
        values = {'scheme': 'synthetic', 'uncertainty': '0.0', 'sigma': '0', 'switches': '0',
                  'converged': str(conv).lower(), 't_conv': '', 'stopped': str(conv).lower(),
                  'phi': repr(phi), 'robots': ','.join(self.robots)}
        status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        arr.status = [status]
        return arr


def spin_until(executor, predicate, timeout: float, step: float = 0.02) -> bool:
    """Spin ``executor`` until ``predicate()`` is true or ``timeout`` [s]; its last value."""
    import time
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        executor.spin_once(timeout_sec=step)
    return bool(predicate())


class BackgroundSpinner:
    """Spins an executor in a thread (``with BackgroundSpinner(ex): ...``)."""

    def __init__(self, executor, step: float = 0.05):
        import threading
        self.executor = executor
        self.step = step
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self._stop.is_set():
            try:
                self.executor.spin_once(timeout_sec=self.step)
            except Exception:  # noqa: BLE001 - context shut down under us
                if self._stop.is_set():
                    return
                raise

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(timeout=5.0)


def wait_matched(publishers, timeout: float = 10.0) -> bool:
    """Wait until every publisher has at least one matched subscription."""
    import time
    deadline = time.monotonic() + timeout
    pubs = list(publishers)
    while time.monotonic() < deadline:
        if all(p.get_subscription_count() > 0 for p in pubs):
            return True
        time.sleep(0.01)
    return False
