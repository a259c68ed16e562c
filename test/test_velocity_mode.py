"""Velocity-controlled bases (issue 7): the driver's nominal integrator, the simulated base's
wheel-speed loop, the closed loop of the whole chain, the driver node in velocity mode and
the one-command bring-up of the chain (agreeing with the headless chain)."""

from pathlib import Path
import time

import numpy as np
import pytest
import rclpy
import yaml
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter

from geometry_msgs.msg import TwistStamped
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool

from pbc_formation.core import dynamics as dyn
from pbc_formation.core.config import load_config
from pbc_formation.core.errors import ConfigError
from pbc_formation.core.scenario import simulate_velocity_batch
from pbc_formation.core.velocity_base import NominalIntegrator, VelocityLimits, base_hold
from pbc_formation.nodes.msgs.odometry import odometry_msg, twist_stamped_to_vw
from pbc_formation.nodes.msgs.poses import pose_array_msg
from pbc_formation.nodes.msgs.wheels import wheel_efforts, wheel_msg
from pbc_formation.nodes import topics as tp
from pbc_formation.nodes.bringup import run_suite
from pbc_formation.nodes.driver import DriverNode

ROOT = Path(__file__).resolve().parents[1]
EXP = ROOT / 'config' / 'thesis_experiment.yaml'
VEL = ROOT / 'config' / 'thesis_experiment_velocity.yaml'
DOCUMENTED_DIFF = {'driver.output', 'driver.max_speed', 'driver.max_yaw_rate',
                   'driver.max_accel', 'driver.max_yaw_accel', 'velocity.source',
                   'base.bandwidth', 'base.torque_limit'}


def test_integrator_conserves_nominal_energy_and_integrates_exactly():
    m, inr, th = np.array([0.9, 0.7]), np.array([0.02, 0.007]), np.array([0.09, 0.04])
    integ = NominalIntegrator(m, inr, th, 0.0325, np.array([0.135, 0.1]), substeps=4)
    integ.reset([0.4, -0.2], [2.0, -3.0])
    e0 = 0.5 * (m * integ.v ** 2 + inr * integ.w ** 2)
    for _ in range(240):
        integ.step(np.zeros(2), np.zeros(2), 1 / 240)
    e1 = 0.5 * (m * integ.v ** 2 + inr * integ.w ** 2)
    np.testing.assert_allclose(e1, e0, rtol=1e-9)
    assert not np.allclose(integ.v, [0.4, -0.2])       # the Coriolis terms did act
    # w = 0: v' = u_s / m_hat exactly (u_s = 2 tau / r_w)
    integ = NominalIntegrator(2.0, 0.1, 0.2, 0.05, 0.1)
    v, w = integ.step(0.1, 0.1, 0.5)
    assert float(v) == pytest.approx(0.5 * (0.2 / 0.05) / 2.0, rel=1e-12) and float(w) == 0.0


def test_integrator_limits_and_scalar_path_agree():
    lim = VelocityLimits(max_speed=0.3, max_yaw_rate=2.0, max_accel=1.0, max_yaw_accel=5.0)
    vec = NominalIntegrator(np.array([1.0, 1.0]), np.array([0.01, 0.01]),
                            np.array([0.05, 0.05]), 0.0325, 0.1, lim)
    one = NominalIntegrator(1.0, 0.01, 0.05, 0.0325, 0.1, lim)
    rng = np.random.default_rng(3)
    for _ in range(200):
        tl, tr = rng.normal(0, 0.2, 2)
        v, w = vec.step(np.array([tl, 0.0]), np.array([tr, 0.0]), 1 / 240)
        v1, w1 = one.step(tl, tr, 1 / 240)
        assert abs(v[0] - v1) < 1e-12 and abs(w[0] - w1) < 1e-12
        assert abs(v1) <= 0.3 and abs(w1) <= 2.0
    assert one.limited > 0
    # acceleration limit: from rest with a huge torque, |v| grows by at most a_max dt
    acc = NominalIntegrator(1.0, 0.01, 0.0, 0.0325, 0.1, VelocityLimits(max_accel=1.0))
    v, _ = acc.step(10.0, 10.0, 0.1)
    assert float(v) == pytest.approx(0.1, rel=1e-12)
    with pytest.raises(ValueError):
        one.step(float('nan'), 0.0, 1 / 240)
    with pytest.raises(ConfigError, match='driver.max_accel'):
        VelocityLimits(max_accel=-1.0)


def test_base_loop_is_a_first_order_lag_of_its_bandwidth():
    # w = 0, no Coriolis: v' = omega_b (v_c - v), the loop sampled (held) every plant
    # sub-step h = 1/1200 s: v_k = v_c (1 - (1 - omega_b h)^k), ~ the continuous lag
    st = dyn.make_state(np.zeros(2), np.zeros(2), np.zeros(2))
    mass, inertia, theta = np.array([3.0, 4.0]), np.array([0.03, 0.1]), np.array([0.2, 0.4])
    omega_b = 2 * np.pi * 10.0
    for _ in range(24):                                   # 0.1 s
        st, sat = base_hold(st, np.array([0.5, -0.3]), np.zeros(2), 1 / 240, 5, mass,
                            inertia, theta, 0.0325, 0.1, omega_b)
    expect = np.array([0.5, -0.3]) * (1 - (1 - omega_b / 1200) ** 120)
    np.testing.assert_allclose(st[dyn.V], expect, rtol=1e-9)
    np.testing.assert_allclose(st[dyn.V], np.array([0.5, -0.3]) * (
        1 - np.exp(-omega_b * 0.1)), rtol=1e-3)
    assert not sat.any()
    # a torque limit caps the wheel torques: the acceleration is at most 2 tau / (r_w m)
    st = dyn.make_state(np.zeros(2), np.zeros(2), np.zeros(2))
    st, sat = base_hold(st, np.array([5.0, 5.0]), np.zeros(2), 1 / 240, 5, mass, inertia,
                        theta, 0.0325, 0.1, omega_b, torque_limit=0.5)
    assert sat.all()
    np.testing.assert_allclose(st[dyn.V], 2 * 0.5 / (0.0325 * mass) / 240, rtol=1e-9)


def test_velocity_config_is_the_effort_config_with_the_documented_differences():
    eff = yaml.safe_load(EXP.read_text())['/**']['ros__parameters']
    vel = yaml.safe_load(VEL.read_text())['/**']['ros__parameters']

    def flat(tree, pre=''):
        out = {}
        for k, v in tree.items():
            out.update(flat(v, f'{pre}{k}.') if isinstance(v, dict) else {f'{pre}{k}': v})
        return out
    fe, fv = flat(eff), flat(vel)
    changed = {k for k in fe.keys() | fv.keys() if fe.get(k) != fv.get(k)}
    assert changed <= DOCUMENTED_DIFF, changed - DOCUMENTED_DIFF
    assert fv['driver.output'] == 'velocity' and fe['driver.output'] == 'effort'


@pytest.mark.parametrize('scheme', ['apbvc', 'rpbsc'])
def test_velocity_chain_converges_on_the_experiment(scheme):
    """Acceptance: the velocity chain converges on the experiment configuration (U = 0.8)."""
    cfg = load_config(VEL)
    res = simulate_velocity_batch(cfg, scheme, [0.8], [0], 25.0, record=False)
    s = res.summaries[0]
    print(f'\nvelocity chain {scheme}: t_conv {s["t_conv"]}, error '
          f'{s["formation_error_m"] * 100:.3f} cm, base {s["base"]}')
    assert s['converged'] and not s['diverged'], s
    assert s['formation_error_m'] < 0.01
    assert s['base']['saturated_fraction'] < 0.05     # the base mostly tracks unsaturated


def _spin_until(executor, pred, timeout=20.0):
    deadline = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < deadline, 'timed out'
        executor.spin_once(timeout_sec=0.05)


def test_driver_velocity_mode_integrates_torques_into_cmd_vel(ctx):
    # the watchdog (wall clock here) at its longest, 0.42 s: it must not fire between inputs
    drv = DriverNode(context=ctx, namespace='/small1', parameter_overrides=[
        Parameter('config_file', value=str(VEL)),
        Parameter('driver.watchdog_periods', value=100.0)])
    assert drv.integrator is not None and drv.pub_vel is not None
    probe = rclpy.create_node('probe', context=ctx)
    got = []
    probe.create_subscription(TwistStamped, '/small1/cmd_vel',
                              lambda m: got.append(twist_stamped_to_vw(m)), tp.RELIABLE)
    pub = probe.create_publisher(JointState, '/small1/wheel_torques', tp.RELIABLE)
    estop = probe.create_publisher(Bool, '/formation/estop', tp.LATCHED)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(drv)
    ex.add_node(probe)
    try:
        _spin_until(ex, lambda: pub.get_subscription_count() > 0 and
                    drv.pub_vel.get_subscription_count() > 0)
        cfg = load_config(VEL)
        est = cfg.estimates()
        ref = NominalIntegrator(est.mass[1], est.inertia[1], est.theta[1], 0.0325, 0.1,
                                VelocityLimits(max_accel=8.0, max_yaw_accel=50.0))
        torques = [(0.02, 0.03), (0.01, -0.02), (-0.03, 0.0)]
        for k, (tl, tr) in enumerate(torques):
            pub.publish(wheel_msg(tl, tr, 1000 + k))
            _spin_until(ex, lambda k=k: len(got) > k)
            v, w = ref.step(tl, tr, 1 / 240)
            assert got[k] == (1000 + k, pytest.approx(v, abs=1e-12),
                              pytest.approx(w, abs=1e-12))
        assert got[-1][1] != 0.0
        estop.publish(Bool(data=True))
        _spin_until(ex, lambda: drv.estopped and len(got) > len(torques))
        assert got[-1][1:] == (0.0, 0.0)
        pub.publish(wheel_msg(0.02, 0.03, 2000))
        _spin_until(ex, lambda: got[-1][0] == 2000)
        assert got[-1][1:] == (0.0, 0.0)                   # e-stopped: zero twist
        assert drv.rejected == 0
        # the watchdog: no input for 0.42 s -> zero twist stamped with the node's clock
        estop.publish(Bool(data=False))
        _spin_until(ex, lambda: not drv.estopped)
        pub.publish(wheel_msg(0.02, 0.03, 3000))
        _spin_until(ex, lambda: got[-1][0] == 3000)
        assert got[-1][1] != 0.0
        _spin_until(ex, lambda: drv.zeroed, timeout=5.0)
        _spin_until(ex, lambda: got[-1][0] > 10**15)
        assert got[-1][1:] == (0.0, 0.0)
        assert float(drv.integrator.v) == 0.0 and float(drv.integrator.w) == 0.0
    finally:
        ex.shutdown()
        drv.destroy_node()
        probe.destroy_node()


def test_run_suite_velocity_chain_agrees_with_the_headless_chain(ctx):
    summary, (t, phi) = run_suite(VEL, context=ctx, scheme='apbvc', duration=1.5)
    ref = simulate_velocity_batch(load_config(VEL, scheme='apbvc', duration=1.5))
    assert summary['lockstep_timeouts'] == 0 and summary['rejected_inputs'] == 0
    np.testing.assert_allclose(phi, ref.series['phi'][:, 0], rtol=1e-6, atol=1e-9)
    assert summary['energy']['V0'] == pytest.approx(ref.summaries[0]['energy']['V0'])


def test_controller_takes_the_latest_base_odometry(ctx):
    """velocity.odom_sync latest: a base's wheel odometry on its own clock (not stamped like
    the mocap frames) supplies (v, w); odometry older than 0.1 s skips the frame."""
    from geometry_msgs.msg import PoseArray
    from nav_msgs.msg import Odometry

    from pbc_formation.core.controllers import make_controller
    from pbc_formation.core.drive import wheel_torques
    from pbc_formation.nodes.controller import ControllerNode
    ctrl = ControllerNode(context=ctx, parameter_overrides=[
        Parameter('config_file', value=str(VEL)), Parameter('scheme', value='pbsc'),
        Parameter('velocity.odom_sync', value='latest')])
    probe = rclpy.create_node('probe', context=ctx)
    got = []
    probe.create_subscription(JointState, '/small2/wheel_torques',
                              lambda m: got.append(wheel_efforts(m)), tp.RELIABLE)
    pub_pose = probe.create_publisher(PoseArray, '/mocap/poses', tp.RELIABLE)
    pub_odom = [probe.create_publisher(Odometry, f'/{r}/odom', tp.RELIABLE)
                for r in ctrl.robots]
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(ctrl)
    ex.add_node(probe)
    x, y, th = np.array([0.1, 1.2, 0.4]), np.array([0.0, 0.3, 1.1]), np.array([0.2, -1.0, 2.0])
    v, w = np.array([0.05, -0.1, 0.2]), np.array([0.3, 0.0, -0.4])
    t0 = 5_000_000_000
    try:
        _spin_until(ex, lambda: pub_pose.get_subscription_count() > 0 and all(
            p.get_subscription_count() > 0 for p in pub_odom) and
            ctrl.pub_torque[2].get_subscription_count() > 0)
        for i, p in enumerate(pub_odom):        # stamped 3.1 ms before the frame, own clock
            p.publish(odometry_msg(ctrl.robots[i], 0.0, 0.0, 0.0, v[i], w[i],
                                   t0 - 3_100_000 + i))
        _spin_until(ex, lambda: len(ctrl.latest_odom) == 3)
        pub_pose.publish(pose_array_msg(x, y, th, t0))
        _spin_until(ex, lambda: len(got) == 1)
        cfg = load_config(VEL, scheme='pbsc')
        est = cfg.estimates()
        core = make_controller('pbsc', cfg.gains(), cfg.formation, est.theta,
                               mass_hat=est.mass)
        out = core.step(0.0, x, y, th, v, w, cfg.control_period)
        tl, tr = wheel_torques(out.u_s, out.u_r, cfg.fleet.wheel_radius, cfg.fleet.half_track)
        assert got[0] == (t0, pytest.approx(tl[2], rel=1e-12), pytest.approx(tr[2], rel=1e-12))
        stale = ctrl.assembler.stale
        pub_pose.publish(pose_array_msg(x, y, th, t0 + 200_000_000))   # odometry 0.2 s old
        _spin_until(ex, lambda: ctrl.assembler.stale > stale)
        assert len(got) == 1
    finally:
        ex.shutdown()
        ctrl.destroy_node()
        probe.destroy_node()
