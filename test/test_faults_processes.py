"""Process faults in real time (issue 6): the controller process is killed and restarted
mid-run; a driver process is killed and restarted.

The simulator, the other drivers and a probe run in this process (real-time mode, wall-clock
stamps, an EventsExecutor spun by the test's deadline loops); the killed node runs as its own
process (``python -m pbc_formation.nodes.<node> --ros-args --params-file ...``) and gets
SIGKILL.
Asserted: outcomes (zero commands, robots at rest, the missing driver reported, the
formation converging after the restart). Wall-clock figures are printed (``pytest -s``) and
quoted in docs/nodes.md (Faults and safe stop), never asserted: the machine is shared.
"""

from pathlib import Path
import signal
import subprocess
import sys
import time

import numpy as np
import rclpy
from rclpy.parameter import Parameter

from diagnostic_msgs.msg import DiagnosticArray
from sensor_msgs.msg import JointState

from pbc_formation.core import dynamics as dyn
from pbc_formation.nodes.msgs.wheels import wheel_efforts
from pbc_formation.nodes import topics as tp
from pbc_formation.nodes.bringup import make_executor
from pbc_formation.nodes.controller import ControllerNode
from pbc_formation.nodes.driver import DriverNode
from pbc_formation.nodes.simulator import SimulatorNode

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / 'config' / 'thesis_sim.yaml'
ROBOTS = ['wmr1', 'wmr2', 'wmr3', 'wmr4']
PERIOD = 1 / 240
# The restart test's convergence threshold: 1e-3 J instead of thesis_sim's 1e-5 (headless
# t_conv 8.8-11.8 s instead of 12.4-15.4 s over seeds 0-3), so that it stays bounded when
# the real-time simulator falls behind the wall clock on a loaded machine.
RESTART_PHI_STOP = 1e-3
REST_V, REST_W = 1e-3, 1e-2     # m/s, rad/s: "at rest"


class Rig:
    """Real-time simulator + in-process drivers (+ controller) + probe on one executor."""

    def __init__(self, ctx, drivers, controller: bool = False, overrides=()):
        common = [Parameter('config_file', value=str(SIM)), Parameter('duration', value=300.0),
                  *(Parameter(k, value=v) for k, v in overrides)]
        self.sim = SimulatorNode(context=ctx, parameter_overrides=common + [
            Parameter('lockstep', value=False)])
        self.drivers = [DriverNode(context=ctx, namespace=f'/{r}', parameter_overrides=common)
                        for r in drivers]
        self.controller = ControllerNode(context=ctx, parameter_overrides=common) \
            if controller else None
        self.probe = rclpy.create_node('fault_probe', context=ctx)
        self.cmds = {r: [] for r in ROBOTS}       # (stamp, tau_L, tau_R, wall)
        self.diag = []                            # (wall, level, {key: value})
        for r in ROBOTS:
            self.probe.create_subscription(JointState, f'/{r}/wheel_cmd',
                                           lambda m, r=r: self._on_cmd(r, m), tp.RELIABLE)
        self.probe.create_subscription(DiagnosticArray, '/formation/diagnostics',
                                       self._on_diag, tp.RELIABLE)
        self.nodes = [self.sim, *self.drivers, self.probe] + \
            ([self.controller] if controller else [])
        self.executor = make_executor('events', ctx)
        for node in self.nodes:
            self.executor.add_node(node)

    def wait_for(self, predicate, timeout_s: float, what: str, procs=()):
        """Spin until ``predicate()``; returns the monotonic time it became true."""
        deadline = time.monotonic() + timeout_s
        while not predicate():
            for p in procs:
                assert p.poll() is None, f'{what}: a node process exited ({p.returncode})'
            assert time.monotonic() < deadline, f'timed out ({timeout_s:g} s): {what}'
            self.executor.spin_once(timeout_sec=0.01)
        return time.monotonic()

    def _on_cmd(self, r, msg):
        stamp, tl, tr = wheel_efforts(msg)
        self.cmds[r].append((stamp, tl, tr, time.monotonic()))

    def _on_diag(self, msg):
        st = msg.status[0]
        self.diag.append((time.monotonic(), st.level[0] if isinstance(st.level, bytes)
                          else int(st.level), {kv.key: kv.value for kv in st.values}))

    def at_rest(self) -> bool:
        st = self.sim.backend.state
        return bool(np.max(np.abs(st[dyn.V])) < REST_V and np.max(np.abs(st[dyn.W])) < REST_W)

    def speed(self) -> float:
        return float(np.max(np.abs(self.sim.backend.state[dyn.V])))

    def close(self):
        self.executor.shutdown()
        for node in self.nodes:
            node.destroy_node()


def start_node(module, log, *ros_args):
    return subprocess.Popen([sys.executable, '-m', f'pbc_formation.nodes.{module}',
                             '--ros-args', '--params-file', str(SIM), *ros_args],
                            stdout=log, stderr=subprocess.STDOUT)


def stop(proc):
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def test_controller_killed_and_restarted(ctx, tmp_path):
    log = open(tmp_path / 'controller.log', 'w')
    stop_override = ('time_varying.phi_stop', RESTART_PHI_STOP)
    rig = Rig(ctx, ROBOTS, overrides=[stop_override])
    procs = [start_node('controller', log, '-p',
                        'time_varying.phi_stop:=%g' % RESTART_PHI_STOP)]
    try:
        sim = rig.sim
        rig.wait_for(lambda: sim.started and sim.backend.t >= 2.0, 40.0, 'first run', procs)
        procs[0].send_signal(signal.SIGKILL)
        procs[0].wait()
        t_kill = time.monotonic()
        k_kill = sim.backend.k
        t_rest = rig.wait_for(rig.at_rest, 15.0, 'robots at rest with the controller down')
        gaps = []
        for r in ROBOTS:
            cmds = rig.cmds[r]
            last = max(c[0] for c in cmds if c[1:3] != (0.0, 0.0))
            zeros = [c for c in cmds if c[0] > last and c[1:3] == (0.0, 0.0)]
            assert zeros, f'{r}: no zero command after the controller died'
            assert all(c[1:3] == (0.0, 0.0) for c in cmds if c[0] > last)
            gaps.append((zeros[0][0] - last) * 1e-9 / PERIOD)
        print(f'\ncontroller killed: last torque -> first zero command (driver clock) '
              f'{min(gaps):.2f}-{max(gaps):.2f} periods; at rest after '
              f'{t_rest - t_kill:.2f} s wall ({(sim.backend.k - k_kill) / 240:.2f} s sim)')
        # restart: a fresh controller (new theta_hat, new time origin) takes over
        procs[0] = start_node('controller', log, '-p',
                              'time_varying.phi_stop:=%g' % RESTART_PHI_STOP)
        t_restart = time.monotonic()
        k_restart = sim.backend.k
        phi_stop = sim.backend.gains.phi_stop
        rig.wait_for(lambda: not rig.at_rest(), 20.0, 'robots moving after the restart', procs)

        def converged():
            phi = sim.backend.records['phi'][k_restart:]
            return bool(phi) and min(phi) <= phi_stop
        try:
            t_conv = rig.wait_for(converged, 60.0, 'formation converged after the restart',
                                  procs)
        except AssertionError as exc:
            phi = sim.backend.records['phi'][k_restart:]
            raise AssertionError(f'{exc}; sim t {sim.backend.t:.2f} s, {len(phi)} frames '
                                 f'since the restart, min phi {min(phi, default=None)}, '
                                 f'last phi {phi[-1] if phi else None}') from None
        print(f'restart -> converged: {t_conv - t_restart:.1f} s wall '
              f'({(sim.backend.k - k_restart) / 240:.1f} s sim)')
        assert sim.backend.summary()['formation_error_m'] < 0.01
    finally:
        for p in procs:
            stop(p)
        rig.close()
        log.close()


def _missing(rig):
    return rig.diag[-1][2].get('missing_drivers', '') if rig.diag else None


def test_driver_killed_fleet_held_then_resumes(ctx, tmp_path):
    log = open(tmp_path / 'driver.log', 'w')
    rig = Rig(ctx, [r for r in ROBOTS if r != 'wmr2'], controller=True)
    procs = [start_node('driver', log, '-r', '__ns:=/wmr2')]
    try:
        sim, ctrl = rig.sim, rig.controller
        rig.wait_for(lambda: sim.started and sim.backend.t >= 1.5, 40.0, 'first run', procs)
        assert ctrl.driver_seen.all() and not ctrl.missing
        procs[0].send_signal(signal.SIGKILL)
        procs[0].wait()
        t_kill = time.monotonic()
        t_seen = rig.wait_for(lambda: _missing(rig) == 'wmr2', 10.0, 'wmr2 reported missing')
        level = rig.diag[-1][1]
        t_rest = rig.wait_for(rig.at_rest, 15.0, 'the whole fleet at rest')
        print(f'\ndriver killed: reported missing after {t_seen - t_kill:.2f} s wall '
              f'(driver_timeout {ctrl.values["driver_timeout"]:g} s), fleet at rest after '
              f'{t_rest - t_kill:.2f} s')
        assert level == 2 and rig.diag[-1][2]['holding'] == 'true'
        # policy: the other robots are held at rest (zero commands) while wmr2 is missing
        for r in ROBOTS:
            if r != 'wmr2':
                late = [c for c in rig.cmds[r] if c[3] > t_seen + 0.1]
                assert late and all(c[1:3] == (0.0, 0.0) for c in late)
        # the driver comes back: the fleet moves again
        procs[0] = start_node('driver', log, '-r', '__ns:=/wmr2')
        t_back = rig.wait_for(lambda: _missing(rig) == '' and rig.speed() > 0.01, 30.0,
                              'control resumed with wmr2 back', procs)
        print(f'driver restarted: control resumed after {t_back - t_rest:.1f} s wall')
        assert not ctrl.missing and rig.diag[-1][1] in (0, 1)
    finally:
        for p in procs:
            stop(p)
        rig.close()
        log.close()
