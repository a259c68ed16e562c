"""The sweep command: batched, multi-process runs equal single runs; CSV and summary."""

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from pbc_formation.cli import main
from pbc_formation.core.config import load_config
from pbc_formation.core.errors import ConfigError
from pbc_formation.core.scenario import simulate
from pbc_formation.sweep import parse_seeds, run_sweep, summarise

SIM = Path(__file__).resolve().parents[1] / 'config' / 'thesis_sim.yaml'


def test_parse_seeds():
    assert parse_seeds('0-3,7,2') == [0, 1, 2, 3, 7]
    for bad in ('', 'a', '5-1', '-3'):
        with pytest.raises(ConfigError):
            parse_seeds(bad)


def test_sweep_rows_equal_single_runs():
    """Rows from batches of 3 over 2 processes equal one-at-a-time runs (t_conv exactly,
    terminal error to 1e-9 relative: the batch only changes the array shapes)."""
    rows, _ = run_sweep(SIM, ['rpbsc'], [0.8, -0.8], [0, 1], duration=4.0, jobs=2, batch=3)
    assert [(r['uncertainty'], r['seed']) for r in rows] == [(-0.8, 0), (-0.8, 1), (0.8, 0),
                                                             (0.8, 1)]
    cfg = load_config(SIM)
    for r in rows:
        one = simulate(cfg, 'rpbsc', r['uncertainty'], r['seed'], 4.0).summaries[0]
        assert r['t_conv'] == one['t_conv']
        assert r['switches'] == one['switches']
        assert r['terminal_error_m'] == pytest.approx(one['formation_error_m'], rel=1e-9)
    summary = summarise(rows)
    assert {(s['scheme'], s['uncertainty'], s['runs']) for s in summary} == {
        ('rpbsc', 0.8, 2), ('rpbsc', -0.8, 2)}


@pytest.mark.parametrize('name,schemes,seeds,duration', [
    ('thesis_experiment.yaml', ['apbvc', 'rpbsc'], [0, 4], 25.0),
    ('thesis_experiment_velocity.yaml', ['rpbsc'], [1, 3], 15.0)])
def test_noisy_sweep_rows_equal_single_runs(name, schemes, seeds, duration):
    """With mocap noise too: each scenario draws its noise from its own generator, so a
    batch of 2 gives each seed the run it has alone (the torque loop and the velocity-base
    chain; t_conv and switches exactly, terminal error to 1e-9 relative). Before, the batch
    shared one generator seeded by all its seeds."""
    from pbc_formation.core.scenario import simulate_velocity_batch
    path = SIM.parent / name
    cfg = load_config(path)
    assert cfg.values['mocap.position_noise'] > 0 and cfg.values['mocap.yaw_noise'] > 0
    rows, _ = run_sweep(path, schemes, [0.8], seeds, duration=duration, jobs=2, batch=2)
    assert len(rows) == 2 * len(schemes)
    alone = simulate_velocity_batch if cfg.values['driver.output'] == 'velocity' else \
        lambda c, sch, us, ss, d, record: simulate(c, sch, us[0], ss[0], d)
    for r in rows:
        one = alone(cfg, r['scheme'], [0.8], [r['seed']], duration, record=False)
        one = one.summaries[0]
        assert r['converged'], r          # the comparison is of converging runs
        assert r['t_conv'] == one['t_conv'], r
        assert r['switches'] == one['switches']
        assert r['terminal_error_m'] == pytest.approx(one['formation_error_m'], rel=1e-9)


def test_sweep_cli(tmp_path, capsys):
    out = tmp_path / 'r.csv'
    rc = main(['sweep', '--config', str(SIM), '--schemes', 'apbvc,pbsc', '--uncertainties',
               '0.8', '--seeds', '0-1', '--duration', '2', '--jobs', '1', '--out', str(out),
               '--plots', str(tmp_path / 'p'), '--json'])
    assert rc == 0
    data = json.loads(capsys.readouterr().out)
    assert data['runs'] == 4 and len(data['summary']) == 2
    with out.open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 4 and rows[0]['scheme'] == 'apbvc'
    assert (tmp_path / 'p' / 'sweep.png').stat().st_size > 10_000


@pytest.mark.parametrize('flags', [['--schemes', 'lqr'], ['--uncertainties', '2.0'],
                                   ['--seeds', 'x'], ['--jobs', '0']])
def test_sweep_bad_flags(flags, capsys):
    assert main(['sweep', '--config', str(SIM), '--duration', '1', *flags]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and 'Traceback' not in err


def test_diverging_scenario_is_reported_and_the_others_are_unchanged(monkeypatch):
    """Issue 5: one RPBSC scenario of a batch diverges (its controller output turns NaN
    at t = 0.5 s, as a numerical blow-up would); its row says diverged with the time, and
    the other rows of the same batch (converging with 7 switches by t = 14 s) equal their
    runs alone (t_conv and switches exactly,
    terminal error and energy residual to 1e-9 relative)."""
    from pbc_formation import sweep as sweep_module
    from pbc_formation.core import loop, scenario
    real = loop.make_controller
    poisoned_seed = 1

    def make_controller(*args, **kwargs):
        ctrl = real(*args, **kwargs)
        step = ctrl.step
        row = seeds_in_batch.index(poisoned_seed) if len(seeds_in_batch) > 1 else None

        def poisoned(t, *a):
            out = step(t, *a)
            if row is not None and t >= 0.5:
                out.u_s[row] = np.nan
            return out
        ctrl.step = poisoned
        return ctrl

    real_batch = scenario.simulate_batch
    seeds_in_batch = []

    def simulate_batch(cfg, scheme, us, seeds, *a, **k):
        seeds_in_batch[:] = list(seeds)
        return real_batch(cfg, scheme, us, seeds, *a, **k)

    monkeypatch.setattr(loop, 'make_controller', make_controller)
    monkeypatch.setattr(sweep_module, 'simulate_batch', simulate_batch)   # sweep's own name
    rows, _ = run_sweep(SIM, ['rpbsc'], [0.8], [0, 1, 2], duration=14.0, jobs=1, batch=3)
    bad = [r for r in rows if r['seed'] == poisoned_seed]
    assert len(bad) == 1 and bad[0]['diverged'] and not bad[0]['converged']
    dt = 1 / 240
    assert bad[0]['t_diverged'] == pytest.approx(0.5 + dt, abs=1.5 * dt)
    summary = summarise(rows)
    assert summary[0]['diverged'] == 1 and summary[0]['runs'] == 3
    monkeypatch.undo()
    cfg = load_config(SIM)
    for r in rows:
        if r['seed'] == poisoned_seed:
            continue
        one = simulate(cfg, 'rpbsc', 0.8, r['seed'], 14.0).summaries[0]
        assert not r['diverged'] and r['t_diverged'] is None and r['converged']
        assert r['t_conv'] == one['t_conv'] and r['switches'] == one['switches']
        assert r['terminal_error_m'] == pytest.approx(one['formation_error_m'], rel=1e-9)
        e = one['energy']
        assert r['energy_residual_rel'] == pytest.approx(e['residual'] / e['V0'], rel=1e-9,
                                                         abs=1e-12)
