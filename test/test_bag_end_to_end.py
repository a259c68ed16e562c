"""run -> bag -> analyze (issue 4, acceptance 1): the bag alone reproduces the run's summary.

A lock-step APBVC run of the thesis scenario through the node suite (``run_suite`` with
``record=``), 12.6 s of sim time (t_conv ~12.4 s), then ``pbc-formation analyze`` on the bag:
t_conv within one control period, terminal formation error within 1e-6 m, same switches and
Theta_hat, and every per-frame topic of the simulator recorded once per frame.
"""

import json
import os
from pathlib import Path

import pytest
import rclpy

from pbc_formation.bag.reader import BagReader
from pbc_formation.cli import main

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / 'config' / 'thesis_sim.yaml'
bringup = pytest.importorskip('pbc_formation.nodes.bringup')


def test_run_record_analyze_reproduces_the_summary(tmp_path, capfd):
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx, args=[])
    bag = tmp_path / 'run'
    try:
        summary, (t, phi) = bringup.run_suite(SIM, context=ctx, scheme='apbvc',
                                              duration=12.6, record=str(bag))
    finally:
        rclpy.try_shutdown(context=ctx)
    assert summary['converged'], summary
    assert main(['analyze', str(bag), '--json']) == 0
    s = json.loads(capfd.readouterr().out)
    period = 1.0 / float(s['topics']['/mocap/poses']['rate_hz'])
    assert s['scheme'] == 'apbvc' and s['robots'] == ['wmr1', 'wmr2', 'wmr3', 'wmr4']
    assert s['converged'] and abs(s['t_conv'] - summary['t_conv']) <= period
    assert s['formation_error_m'] == pytest.approx(summary['formation_error_m'], abs=1e-6)
    assert s['switches'] == summary['switches']
    assert s['theta_hat_final'] == pytest.approx(summary['theta_hat_final'], abs=1e-9)
    assert s['theta_true'] == pytest.approx(summary['theta_true'])
    assert s['energy']['V0'] == pytest.approx(summary['energy']['V0'], rel=1e-9)
    # the simulator's per-frame topics: one message per published frame (frame k stamped
    # k / 240 s, k = 0 .. 12.6 s * 240 - 1), none lost
    frames = int(round(12.6 * 240))
    with BagReader(bag) as reader:
        counts = {n: i.count for n, i in reader.topics.items()}
        stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
                  for _, _, m in reader.decoded(['/mocap/poses'])]
    assert [round(v * 240 / 1e9) for v in stamps] == list(range(frames))
    for name in ['/mocap/poses', '/sim/energy', '/clock'] + [
            f'/{r}/{k}' for r in s['robots'] for k in ('pose', 'odom')]:
        assert counts[name] == frames, (name, counts[name], frames)
    assert len(t) >= frames


@pytest.mark.skipif(not os.environ.get('PBC_SLOW_TESTS'),
                    reason='60 s thesis run (~40 s wall); set PBC_SLOW_TESTS=1')
def test_sixty_second_thesis_run_records_every_message(tmp_path):
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx, args=[])
    bag = tmp_path / 'run60'
    try:
        summary, (t, phi) = bringup.run_suite(SIM, context=ctx, scheme='apbvc',
                                              duration=60.0, record=str(bag))
    finally:
        rclpy.try_shutdown(context=ctx)
    frames = 60 * 240
    steps = summary['controller_steps']
    with BagReader(bag) as reader:
        counts = {n: i.count for n, i in reader.topics.items()}
    robots = [f'wmr{i}' for i in range(1, 5)]
    for name in ['/mocap/poses', '/sim/energy', '/clock'] + [
            f'/{r}/{k}' for r in robots for k in ('pose', 'odom')]:
        assert counts[name] == frames, (name, counts[name])
    for name in ['/formation/energy', '/formation/theta_hat'] + [
            f'/{r}/wheel_torques' for r in robots]:
        assert counts[name] == steps, (name, counts[name], steps)
    for r in robots:   # the driver's answer to the very last frame may still be in flight
        assert steps - 1 <= counts[f'/{r}/wheel_cmd'] <= steps
    assert counts['/formation/diagnostics'] >= 599
