"""The sweep command: batched, multi-process runs equal single runs; CSV and summary."""

import csv
import json
from pathlib import Path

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
