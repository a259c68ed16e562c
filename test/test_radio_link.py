"""The radio link in the headless loop (issue 15): ``simulate`` with mocap latency, frame
drops and jitter runs the one closed loop as the simulator node does in lock-step with the
controller node (the node's plant :class:`FrameLoop` and :class:`ControllerBackend`, no
ROS), and without faults it is the loop it was."""

from pathlib import Path

import numpy as np
import pytest

from pbc_formation.core.config import load_config
from pbc_formation.core.drive import saturate_pair
from pbc_formation.core.loop import FrameLoop
from pbc_formation.core.scenario import simulate, simulate_batch
from pbc_formation.nodes.backend import ControllerBackend

ROOT = Path(__file__).resolve().parents[1]
LAB = ROOT / 'config' / 'thesis_experiment_lab.yaml'
DT = 1 / 240


def _node_loop(cfg, latency_frames, drop_rate, jitter):
    """The node suite's lock-step without ROS (controller, driver's torque limit, simulator):
    a frame that does not arrive leaves the last command held (zero before the first)."""
    plant = FrameLoop(cfg, latency_frames, drop_rate, jitter)
    ctrl = ControllerBackend(cfg)
    tau = (np.zeros(plant.n), np.zeros(plant.n))
    steps = 0
    frame = plant.measure(ctrl.ctrl.state.theta_hat)
    while not plant.done:
        if frame is not None:
            res = ctrl.step(frame.stamp_ns, frame.x, frame.y, frame.th, frame.v, frame.w)
            # the driver node's motor model saturates (ratio kept), as the loop's actuator
            tau = saturate_pair(res.tau_l, res.tau_r, cfg.values['wheel_torque_limit'])[:2]
            steps += 1
        plant.advance(*tau)
        frame = plant.measure(ctrl.ctrl.state.theta_hat)
    return plant, ctrl, steps


@pytest.mark.parametrize('scheme,faults', [
    ('rpbsc', dict(latency_frames=2, drop_rate=0.2, jitter=DT)),
    ('apbvc', dict(latency_frames=1, drop_rate=0.05, jitter=0.0)),
    ('pbsc', dict(latency_frames=0, drop_rate=0.2, jitter=0.0)),
])
def test_simulate_over_the_radio_link_is_the_node_loop(scheme, faults):
    cfg = load_config(LAB, scheme=scheme, duration=1.5)
    plant, ctrl, steps = _node_loop(cfg, **faults)
    ref = simulate(cfg, **faults)
    assert plant.dropped > 0 or not faults['drop_rate']
    phi = np.asarray(plant.records['phi'])
    assert phi.shape == ref.series['phi'][:, 0].shape
    # the same loop; the node's wheel-torque round trip and its integer-ns stamps (the
    # velocity estimate's dt over a gap: 1 ns in 8.3 ms) differ by rounding (seen: 1.2e-7);
    # a frame of latency or a drop misplaced moves phi by 1e-3 and more
    np.testing.assert_allclose(phi, ref.series['phi'][:, 0], rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(ctrl.ctrl.state.theta_hat, ref.summaries[0]['theta_hat_final'],
                               rtol=1e-6)
    # the controller stepped once per delivered frame (the last frame is not stepped on)
    delivered = cfg_steps = int(round(1.5 / DT))
    assert steps <= delivered - faults['latency_frames']
    assert steps < cfg_steps or not (faults['drop_rate'] or faults['latency_frames'])


def test_the_link_changes_the_run_and_is_seeded():
    cfg = load_config(LAB, scheme='rpbsc', duration=1.0)
    clean = simulate(cfg)
    late = simulate(cfg, latency_frames=2)
    lossy = simulate(cfg, drop_rate=0.2)
    again = simulate(cfg, drop_rate=0.2)
    np.testing.assert_array_equal(lossy.series['phi'], again.series['phi'])
    for run in (late, lossy):
        assert not np.array_equal(run.series['phi'], clean.series['phi'])
    # two frames late: nothing is commanded for the first two periods
    assert np.all(late.series['u_s'][:2] == 0.0)
    assert np.any(clean.series['u_s'][:2] != 0.0)
    # a drop holds the last command: u_s repeats from one period to the next
    rep = np.all(lossy.series['u_s'][1:-1] == lossy.series['u_s'][:-2], axis=(1, 2))
    assert 0.1 < rep.mean() < 0.3


def test_no_faults_is_the_loop_as_before():
    cfg = load_config(LAB, scheme='apbvc', duration=0.5)
    a = simulate(cfg)
    b = simulate(cfg, latency_frames=0, drop_rate=0.0, jitter=0.0)
    for name in ('phi', 'u_s', 'x', 'residual'):
        np.testing.assert_array_equal(a.series[name], b.series[name])


def test_the_link_is_refused_for_a_batch():
    cfg = load_config(LAB, duration=0.1)
    with pytest.raises(ValueError, match='one scenario'):
        simulate_batch(cfg, 'apbvc', [0.7, 0.7], [0, 1], drop_rate=0.1)
