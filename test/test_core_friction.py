"""The plant's viscous wheel friction (``wheel_friction``, issue 15): tau = -b_w omega per
wheel at omega_{L,R} = (v -+ c w) / r_w, through the actuator's wheel map, inside the RK4
stages; its work on the s-dynamics is a separate term of the energy audit, so the audit stays
an identity. Off, the loop is what it was."""

from pathlib import Path

import numpy as np
import pytest

from pbc_formation.core import drive
from pbc_formation.core import dynamics as dyn
from pbc_formation.core.config import load_config
from pbc_formation.core.errors import ConfigError
from pbc_formation.core.scenario import simulate

ROOT = Path(__file__).resolve().parents[1]
LAB = ROOT / 'config' / 'thesis_experiment_lab.yaml'
SIM = ROOT / 'config' / 'thesis_sim.yaml'
B_W = 2e-3      # N m s/rad


def test_friction_is_the_wheel_torque_through_the_wheel_map():
    v, w = np.array([0.4, -0.3, 0.0]), np.array([1.5, 0.2, -2.0])
    r, c = np.array([0.0325, 0.03, 0.04]), np.array([0.135, 0.1, 0.12])
    f_s, f_r = dyn.friction_wrench(v, w, (B_W, r, c))
    # each wheel against its own speed, by hand
    om_l, om_r = (v - c * w) / r, (v + c * w) / r
    tau_l, tau_r = -B_W * om_l, -B_W * om_r
    np.testing.assert_allclose(f_s, (tau_l + tau_r) / r, rtol=1e-13)
    np.testing.assert_allclose(f_r, c * (tau_r - tau_l) / r, rtol=1e-13)
    np.testing.assert_allclose((f_s, f_r), drive.body_wrench(tau_l, tau_r, r, c), rtol=1e-13)
    # dissipative: the friction power is -b_w (om_l^2 + om_r^2) <= 0
    np.testing.assert_allclose(f_s * v + f_r * w, -B_W * (om_l ** 2 + om_r ** 2), rtol=1e-12)


@pytest.mark.parametrize('v0,w0', [(0.5, 0.0), (0.0, 3.0)])
def test_a_coasting_robot_decelerates_at_the_models_rate(v0, w0):
    # one robot without COM offset (theta = 0, so v and w decouple), zero input, 2 s
    m, inertia, r, c = 3.48, 0.0332, 0.0325, 0.1
    st = dyn.make_state([0.0], [0.0], [0.3], [v0], [w0])
    zero = np.zeros(1)
    fr = (B_W, np.array([r]), np.array([c]))
    out = dyn.integrate_hold(st, zero, zero, 2.0, 2000, m, inertia, 0.0, fr)
    # m v' = -(2 b_w / r^2) v,  I w' = -(2 b_w c^2 / r^2) w
    tau_v, tau_w = m * r * r / (2 * B_W), inertia * r * r / (2 * B_W * c * c)
    assert out[dyn.V, 0] == pytest.approx(v0 * np.exp(-2.0 / tau_v), rel=1e-9, abs=1e-15)
    assert out[dyn.W, 0] == pytest.approx(w0 * np.exp(-2.0 / tau_w), rel=1e-9, abs=1e-15)
    moving = v0 if v0 else w0
    assert abs(out[dyn.V if v0 else dyn.W, 0]) < 0.5 * abs(moving)      # it does slow down
    # the audit's friction work, (2 b_w / r^2) z, is the kinetic energy lost on the s-side
    work = 2 * B_W / r ** 2 * out[dyn.Z, 0]
    assert 0.5 * m * out[dyn.V, 0] ** 2 + work == pytest.approx(0.5 * m * v0 ** 2, rel=1e-9,
                                                                abs=1e-15)


def test_friction_off_is_the_loop_bit_for_bit():
    cfg = load_config(LAB, scheme='rpbsc', duration=0.5)
    a = simulate(cfg)
    b = simulate(cfg.with_overrides(wheel_friction=0.0))
    for name in ('phi', 'x', 'v', 'w', 'u_s', 'residual', 'D'):
        np.testing.assert_array_equal(a.series[name], b.series[name])
    assert a.summaries[0]['energy']['friction'] == 0.0
    assert a.meta['plant'] == dyn.PLANT_KERNEL


@pytest.mark.parametrize('scheme', ['apbvc', 'pbsc'])
def test_the_audit_stays_an_identity_with_friction(scheme):
    # R = V - V0 + D + F is the controller's leak plus the discretisation, friction or not
    # (thesis_sim: true velocities, no torque limit, so R is small and the scheme's own);
    # without the friction term F the residual would move by -F
    base = load_config(SIM, scheme=scheme, duration=4.0)
    off = simulate(base)
    on = simulate(base.with_overrides(wheel_friction=B_W))
    e_off, e_on = off.summaries[0]['energy'], on.summaries[0]['energy']
    assert on.meta['plant'] == 'numpy'          # the C kernel has no friction
    friction = e_on['friction']
    assert friction > 0.01 * e_on['V0']          # friction did work (seen: 1.2 %, 3.5 %)
    assert e_on['dissipated'] < e_off['dissipated']          # the plant is slower
    res_on, res_off = on.series['residual'][:, 0], off.series['residual'][:, 0]
    # seen: 0.27 (APBVC) and 2.9 J (PBSC) of F = 47 and 53 J
    assert np.max(np.abs(res_on - res_off)) < 0.06 * friction
    assert e_on['residual'] == pytest.approx(e_on['V_final'] - e_on['V0'] + e_on['dissipated']
                                             + friction, rel=1e-9, abs=1e-9)
    assert e_off['friction'] == 0.0


def test_friction_is_refused_out_of_range_and_with_the_velocity_base():
    cfg = load_config(LAB)
    for bad in (-1e-3, 2.0):
        with pytest.raises(ConfigError, match='wheel_friction'):
            cfg.with_overrides(wheel_friction=bad)
    with pytest.raises(ConfigError, match='wheel_friction'):
        cfg.with_overrides(wheel_friction=B_W, **{'driver.output': 'velocity'})
