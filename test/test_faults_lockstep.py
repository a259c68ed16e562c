"""Faults injected into the node suite in lock-step (sim time, deterministic), issue 6:
mocap frames dropped, delayed, jittered and noisy; a driver's input stops; the simulator's
command timeout; the e-stop; the motor drivers' brake that brings the robots to rest. Last,
stale pose input to a controller alone, in real time (system-clock stamps).

Times asserted here are sim-time stamps (deterministic); wall-clock figures are printed
(``pytest -s``) and quoted in docs/nodes.md (Faults and safe stop), never asserted.
"""

from pathlib import Path
import time

import numpy as np
import pytest
import rclpy

from sensor_msgs.msg import JointState
from std_msgs.msg import Bool

from pbc_formation.core import dynamics as dyn
from pbc_formation.core.config import load_config
from pbc_formation.core.errors import ConfigError
from pbc_formation.nodes.msgs.poses import pose_array_msg
from pbc_formation.nodes.msgs.wheels import wheel_efforts
from pbc_formation.nodes import topics as tp
from pbc_formation.core.loop import FrameLoop as PlantBackend
from pbc_formation.nodes.backend import period_ns
from pbc_formation.nodes.bringup import Suite

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / 'config' / 'thesis_sim.yaml'
PERIOD_NS = period_ns(240.0)
# experiment levels (config/thesis_experiment.yaml): 0.5 mm, 0.1 deg
NOISE = {'mocap.position_noise': 0.0005, 'mocap.yaw_noise': float(np.radians(0.1))}
FAULTS = {'mocap.drop_rate': 0.2, 'mocap.latency': 1 / 240, 'mocap.jitter': 1 / 240, **NOISE}
REST_V, REST_W = 1e-3, 1e-2     # m/s, rad/s: "at rest"


# -- the brake and the jitter model (the simulator's FrameLoop, no ROS) ---------------------------
def _moving_plant(**kw):
    cfg = load_config(SIM)
    plant = PlantBackend(cfg, **kw)
    plant.state[dyn.V] = [1.0, -0.8, 0.6, 1.2]
    plant.state[dyn.W] = [2.0, -3.0, 1.5, 2.5]
    return plant


def test_brake_brings_the_plant_to_rest_and_coasting_does_not():
    braked = _moving_plant(brake_damping=0.05)
    coast = _moving_plant(brake_damping=0.0)
    kappa0 = sum(dyn.kinetic_energy(coast.state, coast.fleet.mass, coast.fleet.inertia))
    for _ in range(480):                                  # 2 s
        braked.advance(np.zeros(4), np.zeros(4), np.ones(4, bool))
        coast.advance(np.zeros(4), np.zeros(4), np.ones(4, bool))
    assert np.max(np.abs(braked.state[dyn.V])) < 1e-4
    assert np.max(np.abs(braked.state[dyn.W])) < 1e-3
    # zero torque on the frictionless plant: the robots coast (energy conserved)
    kappa = sum(dyn.kinetic_energy(coast.state, coast.fleet.mass, coast.fleet.inertia))
    assert kappa == pytest.approx(kappa0, rel=1e-6)
    assert np.max(np.abs(coast.state[dyn.V])) > 0.5


def test_brake_respects_the_wheel_torque_limit():
    from pbc_formation.core.drive import brake_torques
    tau_l, tau_r = brake_torques(np.array([2.0, 0.01]), np.array([-4.0, 0.0]), 0.0325, 0.135,
                                 0.05, 1.5)
    assert np.max(np.abs(np.r_[tau_l, tau_r])) <= 1.5 + 1e-12
    assert tau_l[0] / tau_r[0] == pytest.approx((2.0 + 0.135 * 4.0) / (2.0 - 0.135 * 4.0))
    assert tau_l[1] == pytest.approx(-0.05 * 0.01 / 0.0325)   # below the limit: linear


def test_jitter_measures_between_the_frame_boundaries():
    dt = 1 / 240
    plant = _moving_plant(jitter=dt)
    plant.measure(plant.theta_hat0)
    prev = plant.state.copy()
    plant.advance(np.zeros(4), np.zeros(4))
    fr = plant.measure(plant.theta_hat0)
    lo = np.minimum(prev[dyn.X], plant.state[dyn.X])
    hi = np.maximum(prev[dyn.X], plant.state[dyn.X])
    assert np.all((fr.x >= lo - 1e-15) & (fr.x <= hi + 1e-15))
    assert not np.allclose(fr.x, plant.state[dyn.X])      # the measurement is older
    assert fr.stamp_ns == plant.stamp_ns()                 # with the nominal stamp
    with pytest.raises(ConfigError, match='mocap.jitter'):
        _moving_plant(jitter=2 * dt)


# -- the node suite ---------------------------------------------------------------------------
class Probe:
    """Records wheel_torques / wheel_cmd (stamp, tau_L, tau_R) per robot; can press e-stop."""

    def __init__(self, suite, ctx):
        self.node = rclpy.create_node('fault_probe', context=ctx)
        self.torques = {r: [] for r in suite.simulator.robots}
        self.cmds = {r: [] for r in suite.simulator.robots}
        self.cmd_wall = {r: [] for r in suite.simulator.robots}
        for r in suite.simulator.robots:
            self.node.create_subscription(
                JointState, f'/{r}/wheel_torques',
                lambda m, r=r: self.torques[r].append(wheel_efforts(m)), tp.RELIABLE)
            self.node.create_subscription(JointState, f'/{r}/wheel_cmd',
                                          lambda m, r=r: self._on_cmd(r, m), tp.RELIABLE)
        self.estop = self.node.create_publisher(Bool, '/formation/estop', tp.LATCHED)
        suite.executor.add_node(self.node)
        suite.nodes.append(self.node)

    def _on_cmd(self, r, msg):
        self.cmds[r].append(wheel_efforts(msg))
        self.cmd_wall[r].append(time.perf_counter())


def _braking_log(suite):
    """Record (t, braked mask) of every plant period."""
    plant = suite.simulator.backend
    log = []
    advance = plant.advance

    def logged(tau_l, tau_r, brake=None):
        t = plant.t
        advance(tau_l, tau_r, brake)
        log.append((t, plant.braked.copy()))
    plant.advance = logged
    return log


def _at_rest(plant) -> bool:
    return bool(np.max(np.abs(plant.state[dyn.V])) < REST_V and
                np.max(np.abs(plant.state[dyn.W])) < REST_W)


def _kill(suite, node):
    """As if the node's process died: no more callbacks, ticks or messages (the node is
    destroyed after the suite, so that no queued event of it runs on a destroyed handle)."""
    listeners = suite.simulator.time_listeners
    if node.tick in listeners:
        listeners.remove(node.tick)
    suite.executor.remove_node(node)
    suite.nodes.remove(node)
    suite.killed.append(node)


@pytest.fixture
def make_suite(ctx):
    made = []

    def make(**overrides):
        suite = Suite(SIM, ctx, overrides={'duration': 60.0, **overrides})
        suite.killed = []
        made.append(suite)
        return suite, Probe(suite, ctx)
    yield make
    for suite in made:
        suite.close()
        for node in suite.killed:
            node.destroy_node()


# Pose noise is allowed for by the controller from the declared mocap.position_noise /
# mocap.yaw_noise (core/noise.py: the supervisor tests averaged poses, carried forward with
# the measured twist, tolerances widened by what is left of the noise). On thesis_sim each
# set-point change is a 0.6 s minimum-jerk transition (switching.turn_time): with the
# thesis's step set-point, each turn under 1-2 periods of delay disturbed the formation more
# than the next phase recovered and RPBSC plateaued at phi ~ 5e-4 to 1e-2 J with all faults
# together (docs/nodes.md, Faults and safe stop).


def _run_with_faults(make_suite, scheme, faults, duration, seed=0):
    suite, _ = make_suite(scheme=scheme, **faults, duration=duration, seed=seed)
    wall = time.perf_counter()
    summary = suite.run()
    wall = time.perf_counter() - wall
    frames = int(round(duration * 240)) + 1
    faulty = sorted(k for k in faults if k.startswith('mocap.'))
    print(f'\n{scheme} seed {seed} with {faulty}: t_conv '
          f'{summary["t_conv"]} s, t_stop {summary["t_stop"]} s, {summary["switches"]} '
          f'switches, phi_final {summary["phi_final"]:.2e} J (phi_stop '
          f'{summary["phi_stop"]:.2e}), error {summary["formation_error_m"] * 1e3:.2f} mm, '
          f'dropped {summary["frames_dropped"]} / {frames}, wall {wall:.1f} s')
    assert summary['converged'], summary
    assert summary['lockstep_timeouts'] == 0 and summary['rejected_inputs'] == 0
    assert summary['stale_inputs'] == 0
    return summary, frames


@pytest.mark.parametrize('scheme,seed,duration', [('apbvc', 0, 15.0), ('rpbsc', 0, 16.0),
                                                  ('rpbsc', 3, 20.0)])
def test_formation_converges_with_dropped_delayed_jittered_noisy_frames(
        make_suite, scheme, seed, duration):
    """All four faults together on config/thesis_sim.yaml, its tolerances as they are."""
    summary, frames = _run_with_faults(make_suite, scheme, FAULTS, duration, seed)
    # and stays there: at the end phi is within 10 phi_stop, the formation within 2 mm
    assert summary['phi_final'] <= 10 * summary['phi_stop']
    assert summary['formation_error_m'] < 2e-3
    assert 0.15 < summary['frames_dropped'] / frames < 0.25
    assert summary['controller_steps'] < 0.85 * frames     # the controller saw fewer frames
    if scheme == 'rpbsc':   # the thesis tolerances widened for the declared noise only
        assert summary['stopped'] and summary['switches'] <= 12
        assert summary['phi_final'] <= summary['phi_stop'] < 5 * 2e-5
        assert summary['formation_error_m'] < 1e-3


@pytest.mark.parametrize('fault,duration', [({'mocap.drop_rate': 0.2}, 16.0),
                                            ({'mocap.latency': 1 / 240}, 16.0),
                                            ({'mocap.jitter': 1 / 240}, 16.0)])
def test_rpbsc_converges_on_the_thesis_tolerances_with_noise_and_a_frame_fault(
        make_suite, fault, duration):
    summary, _ = _run_with_faults(make_suite, 'rpbsc', {**NOISE, **fault}, duration)
    assert summary['stopped'] and summary['switches'] <= 10
    assert summary['phi_final'] <= summary['phi_stop'] < 5 * 2e-5
    assert summary['formation_error_m'] < 1e-3


def test_driver_input_stops_zero_within_three_periods_then_rest(make_suite):
    suite, probe = make_suite(lockstep_timeout=0.005)
    sim = suite.simulator
    log = _braking_log(suite)
    suite.start()
    assert suite.spin_until(lambda: sim.backend.t >= 1.0, 30.0)
    _kill(suite, suite.controller)
    t_kill = sim.backend.t
    assert suite.spin_until(lambda: sim.backend.t >= t_kill + 2.0, 60.0)
    for r in sim.robots:
        last = max(s for s, tl, tr in probe.torques[r])
        zeros = [s for s, tl, tr in probe.cmds[r] if s > last and tl == 0.0 and tr == 0.0]
        assert zeros, f'{r}: no zero command after the last torque'
        gap = zeros[0] - last
        print(f'\n{r}: last torque -> first zero command {gap / PERIOD_NS:.2f} periods')
        assert gap <= 3 * PERIOD_NS + 1
        assert all(tl == 0.0 and tr == 0.0 for s, tl, tr in probe.cmds[r] if s > last)
    # the zero command is a stop: the motor drivers brake, every later period
    t_brake = min(t for t, b in log if t > t_kill and b.all())
    assert all(b.all() for t, b in log if t >= t_brake)
    assert t_brake - t_kill <= 4 / 240 + 1e-9
    assert _at_rest(sim.backend), sim.backend.state[[dyn.V, dyn.W]]


def test_simulator_command_timeout_brakes_the_robots(make_suite):
    suite, probe = make_suite(lockstep_timeout=0.005)
    sim = suite.simulator
    log = _braking_log(suite)
    suite.start()
    assert suite.spin_until(lambda: sim.backend.t >= 1.0, 30.0)
    for drv in list(suite.drivers):
        _kill(suite, drv)
    # the commands that reached the simulator before the drivers died
    suite.spin_until(lambda: False, 0.1)
    last = max(s for r in sim.robots for s, _, _ in probe.cmds[r]) * 1e-9
    assert suite.spin_until(lambda: sim.backend.t >= last + 2.0, 60.0)
    t_brake = min(t for t, b in log if t > last and b.all())
    print(f'\ncommand timeout: last command -> brake {(t_brake - last) * 1e3:.1f} ms '
          f'(cmd_timeout {sim.values["cmd_timeout"] * 1e3:g} ms)')
    # held until cmd_timeout, braked from the first period after it, and every later one
    assert not any(b.any() for t, b in log if last < t <= last + sim.values['cmd_timeout'])
    assert t_brake - last <= sim.values['cmd_timeout'] + 1 / 240 + 1e-9
    assert all(b.all() for t, b in log if t >= t_brake)
    assert _at_rest(sim.backend), sim.backend.state[[dyn.V, dyn.W]]


def test_estop_zero_within_one_period_until_released(make_suite):
    suite, probe = make_suite()
    sim = suite.simulator
    log = _braking_log(suite)
    suite.start()
    assert suite.spin_until(lambda: sim.backend.t >= 1.0, 30.0)
    n0 = {r: len(probe.cmds[r]) for r in sim.robots}
    wall0 = time.perf_counter()
    probe.estop.publish(Bool(data=True))

    def zero_from_all():
        return all(any(tl == 0.0 and tr == 0.0 for _, tl, tr in probe.cmds[r][n0[r]:])
                   for r in sim.robots)
    assert suite.spin_until(zero_from_all, 10.0)
    t_e = {}
    lat = []
    for r in sim.robots:
        k = next(i for i in range(n0[r], len(probe.cmds[r]))
                 if probe.cmds[r][i][1:] == (0.0, 0.0))
        t_e[r] = probe.cmds[r][k][0]           # the driver's sim time when the e-stop came
        lat.append(probe.cmd_wall[r][k] - wall0)
    print(f'\ne-stop -> zero command of every driver: {max(lat) * 1e3:.2f} ms wall '
          f'(one period {1e3 / 240:.2f} ms)')
    t_stop = max(t_e.values())
    assert suite.spin_until(lambda: sim.backend.t >= t_stop * 1e-9 + 1.5, 60.0)
    for r in sim.robots:   # stays zero, frame after frame, while the controller keeps going
        after = [c for c in probe.cmds[r] if c[0] > t_e[r]]
        assert len(after) > 300 and all(c[1:] == (0.0, 0.0) for c in after)
    # the plant is braked from the period after the e-stop on
    assert all(b.all() for t, b in log if t >= t_stop * 1e-9 + 1 / 240 - 1e-9)
    assert _at_rest(sim.backend)
    assert all(d.estopped for d in suite.drivers)
    # released: commands follow the controller again and the robots move
    t_rel = sim.backend.t
    probe.estop.publish(Bool(data=False))
    assert suite.spin_until(lambda: sim.backend.t >= t_rel + 0.5, 30.0)
    for r in sim.robots:
        assert any(c[1:] != (0.0, 0.0) for c in probe.cmds[r] if c[0] * 1e-9 > t_rel)
    assert not _at_rest(sim.backend)


# -- stale pose input (controller alone, real time: system-clock stamps) ----------------------
def test_stale_pose_input_zero_torque_reported_then_resumed(ctx):
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseArray
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from pbc_formation.nodes.controller import ControllerNode
    ctrl = ControllerNode(context=ctx, parameter_overrides=[
        Parameter('config_file', value=str(SIM)),
        Parameter('velocity.source', value='differentiate')])
    node = rclpy.create_node('fake_mocap', context=ctx)
    pub = node.create_publisher(PoseArray, '/mocap/poses', tp.RELIABLE)
    torques = {r: [] for r in ctrl.robots}
    diag = []
    for r in ctrl.robots:
        node.create_subscription(JointState, f'/{r}/wheel_torques',
                                 lambda m, r=r: torques[r].append(wheel_efforts(m)),
                                 tp.RELIABLE)
    node.create_subscription(DiagnosticArray, '/formation/diagnostics', lambda m: diag.append(
        (m.header.stamp.sec * 10**9 + m.header.stamp.nanosec, m.status[0].level[0],
         {kv.key: kv.value for kv in m.status[0].values})), tp.RELIABLE)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(ctrl)
    ex.add_node(node)
    x, y, th = [0.3, 1.4, 1.1, -0.2], [-0.1, 0.2, 1.3, 0.9], [0.1, -0.4, 2.0, -2.5]

    def run(seconds, publish):
        end = time.monotonic() + seconds
        last = None
        while time.monotonic() < end:
            if publish:
                last = time.time_ns()
                pub.publish(pose_array_msg(x, y, th, last))
            ex.spin_once(timeout_sec=0.01)
        return last
    try:
        deadline = time.monotonic() + 10
        while pub.get_subscription_count() == 0 or not ctrl.pub_torque[0].get_subscription_count():
            assert time.monotonic() < deadline
            ex.spin_once(timeout_sec=0.05)
        last_frame = run(0.5, True)
        n = {r: len(torques[r]) for r in ctrl.robots}
        run(0.5, False)                                        # the mocap stops
        assert ctrl.stale_input and ctrl.stale_events == 1
        gap = []
        for r in ctrl.robots:
            zeros = [s for s, tl, tr in torques[r][n[r]:] if (tl, tr) == (0.0, 0.0)]
            assert len(zeros) >= 5, r                          # zero at every check
            assert zeros[0] - last_frame >= ctrl.values['pose_timeout'] * 1e9
            gap.append((zeros[0] - last_frame) * 1e-6)
        print(f'\nlast pose frame -> first zero torque {min(gap):.1f}-{max(gap):.1f} ms '
              f'(pose_timeout {ctrl.values["pose_timeout"] * 1e3:g} ms)')
        stale = [d for d in diag if d[0] > last_frame]
        assert stale and all(d[1] == 2 and d[2]['stale_input'] == 'true' for d in stale)
        k = {r: len(torques[r]) for r in ctrl.robots}
        run(0.3, True)                                         # frames come back
        assert not ctrl.stale_input
        for r in ctrl.robots:
            assert any((tl, tr) != (0.0, 0.0) for _, tl, tr in torques[r][k[r]:])
        assert diag[-1][2]['stale_input'] == 'false' and diag[-1][1] in (0, 1)
    finally:
        ex.shutdown()
        ctrl.destroy_node()
        node.destroy_node()
