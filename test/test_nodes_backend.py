"""Pure parts of the node suite (no rclpy context): the simulator's frame-by-frame loop, the
controller backend, motor model, frame assembly, message conversion."""

import math
from pathlib import Path

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.serialization import deserialize_message, serialize_message

from pbc_formation.core.config import load_config
from pbc_formation.core.drive import MotorModel
from pbc_formation.core.loop import FrameLoop
from pbc_formation.core.scenario import simulate
from pbc_formation.nodes.msgs.arrays import SIM_ENERGY_FIELDS, ArrayCodec, labelled_array_msg
from pbc_formation.nodes.msgs.display import diagnostics_cdr, formation_markers
from pbc_formation.nodes.msgs.fields import ClockCodec, clock_msg
from pbc_formation.nodes.msgs.limits import MessageError
from pbc_formation.nodes.msgs.odometry import OdometryCodec, odometry_msg
from pbc_formation.nodes.msgs.poses import (PoseArrayCodec, PoseStampedCodec, pose_array_msg,
                                            pose_array_to_arrays, pose_stamped_msg)
from pbc_formation.nodes.msgs.wheels import WheelCodec, wheel_efforts, wheel_msg
from pbc_formation.nodes.backend import ControllerBackend, FrameAssembler

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / 'config' / 'thesis_sim.yaml'


def _run_backends(cfg, convert_messages=False):
    """The node loop without ROS: plant frame -> controller -> wheel torques -> plant."""
    plant = FrameLoop(cfg)
    ctrl = ControllerBackend(cfg)
    frame = plant.measure(ctrl.ctrl.state.theta_hat)
    while not plant.done:
        x, y, th = frame.x, frame.y, frame.th
        if convert_messages:
            _, x, y, th = pose_array_to_arrays(
                pose_array_msg(x, y, th, frame.stamp_ns), plant.n)
        res = ctrl.step(frame.stamp_ns, x, y, th, frame.v, frame.w)
        plant.advance(res.tau_l, res.tau_r)
        frame = plant.measure(res.theta_hat)
    return plant, ctrl


@pytest.mark.parametrize('scheme', ['apbvc', 'rpbsc'])
def test_backend_loop_reproduces_simulate(scheme):
    cfg = load_config(SIM, scheme=scheme, duration=1.0)
    plant, ctrl = _run_backends(cfg)
    ref = simulate(cfg)
    phi = np.asarray(plant.records['phi'])
    assert phi.shape == ref.series['phi'][:, 0].shape
    # same loop order; only the wheel-torque round trip differs (rounding)
    np.testing.assert_allclose(phi, ref.series['phi'][:, 0], rtol=1e-9, atol=1e-12)
    s, r = plant.summary(), ref.summaries[0]
    assert s['energy']['V0'] == pytest.approx(r['energy']['V0'], rel=1e-12)
    assert s['energy']['dissipated'] == pytest.approx(r['energy']['dissipated'], rel=1e-8)
    np.testing.assert_allclose(ctrl.ctrl.state.theta_hat, r['theta_hat_final'], rtol=1e-8)
    # the thesis' metrics over the same window (the last quarter of this 1 s run)
    assert s['reached'] == r['reached']
    assert s['mean_error_m'] == pytest.approx(r['mean_error_m'], rel=1e-9)


def test_backend_loop_through_messages_agrees():
    cfg = load_config(SIM, scheme='apbvc', duration=0.5)
    plant, _ = _run_backends(cfg, convert_messages=True)
    ref = simulate(cfg)
    np.testing.assert_allclose(plant.records['phi'], ref.series['phi'][:, 0], rtol=1e-8)


def test_plant_drops_and_latency_are_seeded():
    cfg = load_config(SIM, duration=0.2)
    a = FrameLoop(cfg, latency_frames=2, drop_rate=0.3)
    b = FrameLoop(cfg, latency_frames=2, drop_rate=0.3)
    out_a = [a.measure(a.theta_hat0) for _ in range(20)]
    out_b = [b.measure(b.theta_hat0) for _ in range(20)]
    assert out_a[0] is None and out_a[1] is None            # two frames of latency
    assert [f is None for f in out_a] == [f is None for f in out_b]
    assert a.dropped == b.dropped > 0


def test_motor_model_gear_and_ratio_preserving_saturation():
    model = MotorModel(gear_ratio=51.0, torque_constant=0.02, current_limit=2.0)
    (tl, tr), (il, ir), sat = model(1.0, 0.5)
    assert not sat and (tl, tr) == pytest.approx((1.0, 0.5))
    assert il == pytest.approx(1.0 / 51 / 0.02)             # wheel -> motor -> current
    (tl, tr), (il, ir), sat = model(3.0, -1.5)              # i_L = 2.94 A > 2 A
    assert sat
    assert max(abs(il), abs(ir)) == pytest.approx(2.0)
    assert tl / tr == pytest.approx(-2.0)                   # ratio kept
    assert tl == pytest.approx(51 * 0.02 * 2.0)
    torque = MotorModel(gear_ratio=18.0, torque_constant=0.05, torque_limit=0.1)
    (tl, tr), _, sat = torque(-9.0, 0.9)                    # motor torque 0.5 > 0.1 N m
    assert sat and tl == pytest.approx(-18 * 0.1) and tr == pytest.approx(18 * 0.01)


def test_frame_assembler_groups_by_stamp_and_counts_stale():
    fa = FrameAssembler(3, need_twist=True, tolerance_ns=100)
    assert fa.add_pose(0, 1000, 0.0, 0.0, 0.0) is None
    assert fa.add_pose(1, 1050, 1.0, 0.0, 0.0) is None      # within tolerance: same frame
    assert fa.add_pose(2, 2000, 2.0, 0.0, 0.0) is None      # a newer frame begins
    for i in range(3):
        out = fa.add_twist(i, 1000, 0.1 * i, 0.0) if i < 2 else None
    assert out is None
    assert fa.add_pose(2, 1010, 2.0, 0.0, 0.0) is None      # poses done, twist 2 missing
    done = fa.add_twist(2, 1000, 0.2, 0.0)
    assert done is not None
    stamp, x, y, th, v, w = done
    assert stamp == 1000 and x.tolist() == [0.0, 1.0, 2.0] and v.tolist() == [0.0, 0.1, 0.2]
    assert fa.add_pose(0, 900, 0.0, 0.0, 0.0) is None and fa.stale == 1   # late input
    whole = FrameAssembler(2, need_twist=False)
    assert whole.add_poses(5, [0, 1], [0, 0], [0, 0])[0] == 5


def test_convert_round_trips():
    msg = pose_array_msg([0.5, -1.0], [2.0, 3.0], [3.0, -3.1], 1_234_567_890_123)
    stamp, x, y, th = pose_array_to_arrays(msg, 2)
    assert stamp == 1_234_567_890_123 and msg.header.frame_id == 'world'
    np.testing.assert_allclose(th, [3.0, -3.1], atol=1e-12)
    msg = pose_array_msg([1.0, 1.0], [1.0, 1.0], [0.0, 0.0], 5)
    assert pose_array_to_arrays(msg, 2)[1].tolist() == [1.0, 1.0]
    with pytest.raises(MessageError):
        pose_array_to_arrays(msg, 3)
    odom = odometry_msg('wmr1', 1.0, 2.0, 0.3, 0.4, -0.5, 7)
    assert odom.child_frame_id == 'wmr1/base_link'
    assert OdometryCodec('wmr1').decode_twist(serialize_message(odom)) == (7, 0.4, -0.5)
    js = wheel_msg(1.5, -2.5, 9)
    assert list(js.name) == ['left_wheel', 'right_wheel']
    assert wheel_efforts(js) == (9, 1.5, -2.5)
    js.name = ['right_wheel', 'left_wheel']                 # looked up by name
    assert wheel_efforts(js) == (9, -2.5, 1.5)
    js.effort = [math.nan, 0.0]
    with pytest.raises(MessageError):
        wheel_efforts(js)
    arr = labelled_array_msg([1, 2, 3, 4, 5], SIM_ENERGY_FIELDS)
    assert arr.layout.dim[0].label == 'V,kappa_s,phi,dissipated,residual'
    assert ArrayCodec(SIM_ENERGY_FIELDS, 5).decode(serialize_message(arr)).tolist() == \
        [1, 2, 3, 4, 5]
    diag = deserialize_message(diagnostics_cdr('pbc_formation/controller', {
        'converged': True, 't_conv': None, 'robots': ['a', 'b']}, 3), DiagnosticArray)
    kv = {k.key: k.value for k in diag.status[0].values}
    assert kv == {'converged': 'true', 't_conv': '', 'robots': 'a,b'}
    mk = formation_markers([0, 1], [0, 0], [(0, 1)], [0, 1], [1, 1], 3)
    assert len(mk.markers) == 2 and len(mk.markers[1].points) == 2


@pytest.mark.parametrize('scheme', ['apbvc', 'rpbsc'])
def test_plant_audit_on_floats_equals_the_array_audit(scheme):
    """The small-fleet energy audit (Python floats) against the array audit: V, kappa_s, phi
    and D to 1e-12 relative, the residual (a difference of those) to 1e-12 of V(0), the
    metrics alike."""
    cfg = load_config(SIM, scheme=scheme)
    fast, ref = FrameLoop(cfg, record=True), FrameLoop(cfg, record=True)
    assert fast.loop.floats
    ref.loop.floats = False
    rng = np.random.default_rng(11)
    theta = cfg.estimates().theta
    for k in range(120):
        tau_l, tau_r = rng.normal(size=4), rng.normal(size=4)
        th_hat = theta * (1.0 + 0.02 * k)
        fast.measure(th_hat)
        ref.measure(th_hat)
        a, b = fast.energy, ref.energy
        np.testing.assert_allclose(a[:4], b[:4], rtol=1e-12, atol=0.0)
        assert abs(a[4] - b[4]) <= 1e-12 * ref.loop.ledger.v0[0]
        fast.advance(tau_l, tau_r)
        ref.advance(tau_l, tau_r)
    la, lb = fast.loop, ref.loop
    assert la.err_count == lb.err_count
    assert la.err_sum[0] == pytest.approx(lb.err_sum[0], rel=1e-12)
    assert la.ledger.max_leak[0] == pytest.approx(lb.ledger.max_leak[0], rel=1e-9)
    np.testing.assert_array_equal(la.t_conv, lb.t_conv)
    np.testing.assert_allclose(la.series['error'][:120], lb.series['error'][:120], rtol=1e-12)


def test_cdr_codecs_are_rclpys_serialization():
    from geometry_msgs.msg import PoseArray
    x, y, th = np.array([0.5, -1.0, 2.0]), np.array([1.0, 0.0, -2.0]), np.array([0.3, -3.0, 1.0])
    stamp = 1_700_000_000_123_456_789
    cases = [
        (PoseArrayCodec(3).encode(x, y, th, stamp), pose_array_msg(x, y, th, stamp)),
        (PoseStampedCodec().encode(0.5, 1.0, 0.3, stamp),
         pose_stamped_msg(0.5, 1.0, 0.3, stamp)),
        (OdometryCodec('wmr2').encode(0.5, 1.0, 0.3, 0.2, -0.1, stamp),
         odometry_msg('wmr2', 0.5, 1.0, 0.3, 0.2, -0.1, stamp)),
        (WheelCodec().encode(1.5, -0.5, stamp), wheel_msg(1.5, -0.5, stamp)),
        (ArrayCodec('a,b,c', 3).encode([1.0, 2.0, 3.0]),
         labelled_array_msg([1.0, 2.0, 3.0], 'a,b,c')),
        (ClockCodec().encode(stamp), clock_msg(stamp)),
    ]
    for raw, msg in cases:
        # same message; byte equality would also compare the (unspecified) padding
        assert deserialize_message(raw, type(msg)) == msg, type(msg).__name__
        # the CDR length; rclpy's buffer may be longer (exact bytes: test_interop.py)
        assert len(raw) <= len(serialize_message(msg))
    # decoding: own layout (padding bytes are not compared), and foreign layouts
    codec = PoseArrayCodec(3)
    raw = bytearray(codec.encode(x, y, th, stamp))
    raw[22:24] = b'\xee\xee'                       # padding after 'world\0' + count
    got = codec.decode(bytes(raw))
    assert got[0] == stamp and np.allclose(got[3], th, atol=1e-15)
    foreign = pose_array_msg(x, y, th, stamp)
    foreign.poses[1].position.z = 0.5              # another layout: deserialized
    assert codec.decode(serialize_message(foreign))[1].tolist() == x.tolist()
    for frame in ('map', ''):                      # only the configured frame (input.frame_id)
        with pytest.raises(MessageError):
            codec.decode(serialize_message(pose_array_msg(x, y, th, stamp, frame_id=frame)))
    wheel = WheelCodec()
    js = wheel_msg(1.0, 2.0, 5)
    js.position = [9.0, 9.0]                      # another layout: read by name, not offset
    assert wheel.decode(serialize_message(js)) == (5, 1.0, 2.0)
    js = wheel_msg(1.0, 2.0, 5)
    js.effort = [math.inf, 0.0]
    with pytest.raises(MessageError):
        wheel.decode(serialize_message(js))
    assert deserialize_message(cases[0][0], PoseArray).poses[2].position.y == -2.0


def test_motor_model_wheel_limit_is_the_core_saturation():
    from pbc_formation.core.drive import saturate_pair
    model = MotorModel(gear_ratio=18.0, torque_constant=0.05, wheel_limit=0.4)
    (tl, tr), _, sat = model(0.9, -0.3)
    a, b, _ = saturate_pair(0.9, -0.3, 0.4)
    assert sat and (tl, tr) == (float(a), float(b))      # bit for bit as simulate()
    assert model(0.3, 0.1)[0] == (0.3, 0.1)               # unsaturated: unchanged


@pytest.mark.parametrize('scheme', ['pbvc', 'apbvc', 'pbsc', 'rpbsc'])
def test_controller_backend_float_path_equals_array_path(scheme):
    """The per-frame float path (scalar controller's step_floats, float wheel map and energy)
    gives the same bits as the array path, over a whole run with switching and a gain change."""
    cfg = load_config(SIM, scheme=scheme, duration=3.0)
    runs = []
    for floats in (True, False):
        plant, ctrl = FrameLoop(cfg), ControllerBackend(cfg)
        assert ctrl._floats            # the scalar controller is picked for 4 robots
        ctrl._floats = floats
        frame = plant.measure(ctrl.ctrl.state.theta_hat)
        rows = []
        while not plant.done:
            res = ctrl.step(frame.stamp_ns, frame.x, frame.y, frame.th, frame.v, frame.w)
            res = ctrl.account()
            rows.append(np.r_[res.tau_l, res.tau_r, res.u_s, res.u_r, res.phi, res.V,
                              res.dissipated, res.theta_hat])
            plant.advance(res.tau_l, res.tau_r)
            frame = plant.measure(res.theta_hat)
        runs.append((np.array(rows), ctrl.status()))
    (a, st_a), (b, st_b) = runs
    assert a.shape == b.shape and a.shape[0] == 720
    np.testing.assert_array_equal(a, b)
    assert st_a == st_b
