"""The thesis' metrics in the summaries: ``reached`` (phi crossed phi_stop), ``converged``
(reached and the practical stop holds), ``mean_error_m`` (the formation error averaged over
the last 10 s, or the last quarter) and ``formation_error_m`` (terminal), the same in
``simulate --json`` and the sweep rows."""

import json
from pathlib import Path

import numpy as np
import pytest

from pbc_formation.cli import main
from pbc_formation.core.config import load_config
from pbc_formation.core.scenario import mean_error_first, mean_error_start, simulate_batch

SIM = Path(__file__).resolve().parents[1] / 'config' / 'thesis_sim.yaml'
EXP = SIM.with_name('thesis_experiment.yaml')


def test_window():
    assert mean_error_start(40.0) == 30.0 and mean_error_start(20.0) == 15.0
    assert mean_error_start(8.0) == 6.0
    assert mean_error_first(8.0, 0.25) == 24


@pytest.mark.parametrize('seeds', [[2], [2, 3]], ids=['floats', 'batch'])
def test_summary_metrics_match_the_series(seeds):
    """mean_error_m is the mean of the recorded error over the window, reached is t_conv
    set, converged is reached and stopped; the float audit (one run) and the batched one
    give the same."""
    cfg = load_config(SIM, duration=6.0)
    for scheme in ('pbvc', 'rpbsc'):
        res = simulate_batch(cfg, scheme, [0.8] * len(seeds), seeds)
        k0 = mean_error_first(6.0, cfg.control_period)
        for i, s in enumerate(res.summaries):
            err = res.series['error'][:, i]
            assert s['mean_error_m'] == pytest.approx(np.mean(err[k0:]), rel=1e-12)
            assert s['mean_error_m'] != pytest.approx(np.mean(err), rel=1e-3)
            assert s['formation_error_m'] == pytest.approx(err[-1], rel=1e-12)
            assert s['reached'] == (s['t_conv'] is not None)
            assert s['converged'] == (s['reached'] and s['stopped'])


def test_reached_without_converging():
    """config/thesis_experiment.yaml (gains not fitted): PBVC at U = 0.8 dips under phi_stop
    while the robots still circle (measured: reached at 2.8-3.7 s, never stopped), at U = 0.2
    it reaches and stops."""
    cfg = load_config(EXP, duration=8.0)
    res = simulate_batch(cfg, 'pbvc', [0.8, 0.2], [0, 0], record=False).summaries
    assert res[0]['reached'] and not res[0]['converged'] and not res[0]['stopped']
    assert res[1]['reached'] and res[1]['converged']


def test_simulate_json_and_sweep_rows(capsys, tmp_path):
    assert main(['simulate', '--config', str(SIM), '--scheme', 'pbvc', '--duration', '2',
                 '--json']) == 0
    s = json.loads(capsys.readouterr().out)
    assert isinstance(s['reached'], bool) and isinstance(s['converged'], bool)
    assert s['mean_error_m'] > 0 and s['formation_error_m'] > 0
    from pbc_formation.sweep import ROW_FIELDS, run_sweep
    rows, _ = run_sweep(SIM, ['pbvc'], [0.8], [0], duration=2.0)
    assert {'reached', 'converged', 'mean_error_m', 'terminal_error_m'} <= set(ROW_FIELDS)
    assert rows[0]['mean_error_m'] == pytest.approx(s['mean_error_m'], rel=1e-9)


def test_dissipation_state_balances_the_kinetic_energy():
    """The plant's quadrature state z (D = b_s sum z) against its own kinetic energy: under
    pure damping u_s = -b_s v (w = 0), kappa + b_s z stays at kappa(0) for the numpy
    right-hand side (rk4_step) and for the plant kernel (integrate_hold)."""
    from pbc_formation.core import dynamics as dyn
    mass, inertia, theta = np.array([3.4, 4.2]), np.array([0.1, 0.2]), np.array([0.3, 0.2])
    b_s, dt = 2.0, 1e-3
    for step in ('rk4', 'kernel'):
        st = dyn.make_state(np.zeros(2), np.zeros(2), np.zeros(2), np.array([2.0, -1.5]),
                            np.zeros(2))
        kappa0 = 0.5 * np.sum(mass * st[dyn.V] ** 2)
        for _ in range(500):
            u_s = -b_s * st[dyn.V]
            if step == 'rk4':
                st = dyn.rk4_step(st, u_s, np.zeros(2), dt, mass, inertia, theta)
            else:
                st = dyn.integrate_hold(st, u_s, np.zeros(2), dt, 1, mass, inertia, theta)
        kappa = 0.5 * np.sum(mass * st[dyn.V] ** 2)
        assert kappa < 0.8 * kappa0
        # the held force leaves an O(dt) balance error (1.1e-4 measured); z = int |v| would
        # be off by ~40 %
        assert kappa + b_s * np.sum(st[dyn.Z]) == pytest.approx(kappa0, rel=1e-3), step
