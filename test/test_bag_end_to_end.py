"""run -> bag -> analyze (issue 4, acceptances 1 and 3) on the node suite itself.

One lock-step APBVC run of the thesis scenario through the node suite (``run_suite`` with
``record=``), 60 s of sim time (t_conv ~12.4 s; ~40 s of wall time with recording), shared by
the tests of this module:

- ``pbc-formation analyze`` on the bag reproduces the run's summary: t_conv within one control
  period, terminal formation error within 1e-6 m, same switches, Theta_hat and V0 (the bag
  holds the fleet's ``formation/wheel_torques``: a lock-step run's ``auto`` topics);
- recorded == published on every topic: the simulator's per-frame topics hold one message per
  published frame (frame stamps k / 240 s, k = 0 .. 14400, none missing: the recorder takes
  them at the publishers, the final frame included), the controller's topics one per control
  step, the drivers' commands one per step (the answer to the very last frame may still be in
  flight when the run ends).
"""

import json
from pathlib import Path

import pytest
import rclpy

from pbc_formation.bag.reader import BagReader
from pbc_formation.cli import main

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / 'config' / 'thesis_sim.yaml'
DURATION = 60.0
bringup = pytest.importorskip('pbc_formation.nodes.bringup')


@pytest.fixture(scope='module')
def run60(tmp_path_factory):
    bag = tmp_path_factory.mktemp('e2e') / 'run60'
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx, args=[])
    try:
        summary, (t, phi) = bringup.run_suite(SIM, context=ctx, scheme='apbvc',
                                              duration=DURATION, record=str(bag))
    finally:
        rclpy.try_shutdown(context=ctx)
    return bag, summary


def test_analyze_reproduces_the_run_summary(run60, capfd):
    bag, summary = run60
    assert summary['converged'], summary
    assert main(['analyze', str(bag), '--json']) == 0
    s = json.loads(capfd.readouterr().out)
    period = 1.0 / float(s['topics']['/mocap/poses']['rate_hz'])
    assert period == pytest.approx(1 / 240)
    assert s['scheme'] == 'apbvc' and s['robots'] == ['wmr1', 'wmr2', 'wmr3', 'wmr4']
    assert s['converged'] and abs(s['t_conv'] - summary['t_conv']) <= period
    assert s['formation_error_m'] == pytest.approx(summary['formation_error_m'], abs=1e-6)
    assert s['switches'] == summary['switches']
    assert s['theta_hat_final'] == pytest.approx(summary['theta_hat_final'], abs=1e-9)
    assert s['theta_true'] == pytest.approx(summary['theta_true'])
    assert s['energy']['V0'] == pytest.approx(summary['energy']['V0'], rel=1e-9)


def test_recorded_equals_published_on_every_topic(run60):
    bag, summary = run60
    frames = int(round(DURATION * 240))
    steps = summary['controller_steps']
    assert frames - 1 <= steps <= frames
    robots = ['wmr1', 'wmr2', 'wmr3', 'wmr4']
    with BagReader(bag) as reader:
        counts = {n: i.count for n, i in reader.topics.items()}
        stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
                  for _, _, m in reader.decoded(['/mocap/poses'])]
    assert [round(v * 240 / 1e9) for v in stamps] == list(range(frames + 1))
    for name in ['/mocap/poses', '/sim/energy', '/clock', '/formation/wheel_states'] + [
            f'/{r}/{k}' for r in robots for k in ('pose', 'odom')]:
        assert counts[name] == frames + 1, (name, counts[name], frames + 1)
    # the lock-step run's `auto` topics, recorded or not: the fleet's wheel torques, no
    # per-robot torque topic (odometry is still recorded: the bag listens to it)
    for name in ['/formation/energy', '/formation/theta_hat', '/formation/wheel_torques']:
        assert counts[name] == steps, (name, counts[name], steps)
    assert not [n for n in counts if n.endswith('/wheel_torques') and
                n != '/formation/wheel_torques'], sorted(counts)
    for r in robots:
        assert steps - 1 <= counts[f'/{r}/wheel_cmd'] <= steps
    assert counts['/formation/diagnostics'] >= 10 * DURATION - 1
    assert len(counts) == 21
