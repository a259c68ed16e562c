"""Robust gain tuning: the objective's failures, seeded reproducibility, resuming a study,
the tuned file read by simulate, the report, bad input."""

import json
import math
import subprocess
import sys
import time
from pathlib import Path

import optuna
import pytest

from pbc_formation.cli import main
from pbc_formation.core.config import load_config
from pbc_formation.core.scenario import simulate_batch
from pbc_formation.tune import (BUDGET_MARGIN, PENALTY_FACTOR, SEARCH_SPACE, bounds,
                                next_trial_fits, robust_objective, run_scores, tune)

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / 'config' / 'thesis_sim.yaml'
EXP = ROOT / 'config' / 'thesis_experiment.yaml'


def _row(t_conv, converged=True, diverged=False, peak=None):
    return {'t_conv': t_conv, 'converged': converged, 'diverged': diverged,
            'peak_wheel_torque_nm': peak}


def test_objective_counts_every_failure():
    ok = [_row(5.0 + i) for i in range(9)]
    # p90 of 5, 6, ..., 13, 20 (linear interpolation): 13 + 0.1 x 7; nothing failed
    assert robust_objective(ok + [_row(20.0)], 30.0, None) == pytest.approx(13.7)
    for bad in (_row(None, converged=False), _row(None, converged=False, diverged=True),
                _row(4.0, peak=1.6), _row(4.0, converged=False)):
        scores = run_scores([bad], 30.0, 1.5)
        assert scores[0] == PENALTY_FACTOR * 30.0
        # one failure in ten: worse than the slowest candidate without failure (every run
        # at the duration), and a whole duration worse than the same run converged
        assert robust_objective(ok + [bad], 30.0, 1.5) > \
            robust_objective([_row(30.0)] * 10, 30.0, 1.5)
        assert robust_objective(ok + [bad], 30.0, 1.5) >= \
            robust_objective(ok + [_row(13.0)], 30.0, 1.5) + 30.0
    assert run_scores([_row(4.0, peak=1.4)], 30.0, 1.5)[0] == 4.0
    # failures rank first: 1 failure in 250 runs (the rest fast) is worse than none (slow),
    # 2 failures worse than 1
    fast, slow = [_row(3.0)] * 249, [_row(29.0)] * 249
    one = robust_objective(fast + [_row(None, converged=False)], 30.0, None)
    assert one > robust_objective(slow + [_row(29.0)], 30.0, None)
    assert robust_objective(fast[:-1] + [_row(None, converged=False)] * 2, 30.0, None) > one


def test_peak_torque_is_what_the_controller_asked_for():
    """The experiment file's limit (1.5 N m): a stiff k_s asks for more than the limit at the
    start (the driver saturates it), the file's does not after that bound either way."""
    cfg = load_config(EXP)
    stiff = cfg.with_overrides(**{'time_varying.k_s': 650.0})
    peak = [simulate_batch(c, 'apbvc', [0.8], [0], 0.5, record=False)
            .summaries[0]['peak_wheel_torque'] for c in (cfg, stiff)]
    assert peak[1] > 1.5 and peak[1] > 5 * peak[0]
    assert simulate_batch(load_config(SIM), 'apbvc', [0.8], [0], 0.1,
                          record=False).summaries[0]['peak_wheel_torque'] is None


def test_search_space_reasons_and_ranges():
    for scheme in SEARCH_SPACE:
        cfg = load_config(SIM)
        for name, lo, hi, _, why in bounds(cfg, scheme):
            assert lo < cfg.values[name] < hi and len(why) > 20, name
        # the experiment file's gains are in the ranges too (the first trial is the file's),
        # its turn_time 0 (the thesis step) at the bound
        cfg = load_config(EXP)
        for name, lo, hi, _, _ in bounds(cfg, scheme):
            assert lo <= cfg.values[name] <= hi, name


def _trials(storage):
    study = optuna.load_study(study_name='s', storage=storage)
    return [t.params for t in study.trials]


def test_seed_reproduces_and_a_rerun_continues(tmp_path):
    """Two studies with --seed 3: the same trials, the same best; rerunning the first with
    more trials continues it (its first trials kept, two more run)."""
    cfg = load_config(SIM)
    common = dict(cfg=cfg, scheme='apbvc', us=[-0.8, 0.8], seeds=[0], study_name='s',
                  seed=3, duration=4.0, jobs=1)
    a = tune(trials=3, storage=f'sqlite:///{tmp_path / "a.db"}', **common)
    b = tune(trials=3, storage=f'sqlite:///{tmp_path / "b.db"}', **common)
    assert a['params'] == b['params'] and a['value'] == b['value']
    first = _trials(f'sqlite:///{tmp_path / "a.db"}')
    assert first == _trials(f'sqlite:///{tmp_path / "b.db"}')
    assert len({json.dumps(p, sort_keys=True) for p in first}) == 3   # sampled, not fixed
    c = tune(trials=5, storage=f'sqlite:///{tmp_path / "a.db"}', **common)
    assert c['ran_now'] == 2 and c['trials'] == 5
    assert _trials(f'sqlite:///{tmp_path / "a.db"}')[:3] == first
    assert c['value'] <= a['value']
    with pytest.raises(Exception, match='seeds differs'):
        tune(trials=6, storage=f'sqlite:///{tmp_path / "a.db"}',
             **dict(common, seeds=[1]))


def test_next_trial_fits_keeps_the_slowest_trial_and_the_reserve_free():
    # 100 s left: a trial of 20 s and 50 runs of 1 s fit (1.15 x 70 = 80.5), 70 runs do not
    assert next_trial_fits(0.0, 100.0, 20.0, 1.0, 50)
    assert not next_trial_fits(0.0, 100.0, 20.0, 1.0, 70)
    assert next_trial_fits(10.0, 100.0, 20.0, 1.0, 0) and \
        not next_trial_fits(90.0, 100.0, 20.0, 1.0, 0)
    assert next_trial_fits(0.0, 100.0, 99.99 / BUDGET_MARGIN, 0.0, 0) and \
        not next_trial_fits(0.0, 100.0, 100.01 / BUDGET_MARGIN, 0.0, 0)


def test_budget_stops_the_search_in_time_for_the_held_out_runs(tmp_path):
    """No trial count: trials until the deadline; the first trial runs whatever the
    budget, a resumed study past its deadline runs none."""
    storage = f'sqlite:///{tmp_path / "a.db"}'
    common = dict(cfg=load_config(SIM), scheme='apbvc', us=[0.0], seeds=[0], seed=1,
                  duration=1.0, jobs=1, study_name='s', storage=storage)
    res = tune(trials=None, deadline=time.monotonic() - 1.0, **common)
    assert res['ran_now'] == 1 and res['stopped_by'] == 'budget'
    trial_s = res['run_s']
    whole_s = res['slowest_trial_s']     # with sampling and the storage's commit
    res = tune(trials=None, deadline=time.monotonic() - 1.0, **common)
    assert res['ran_now'] == 0 and res['trials'] == 1 and res['stopped_by'] == 'budget'
    # a deadline with room for ~24 trials and a reserve of 40 % of it for the held-out
    # runs: the search stops in time for the reserve (Optuna's timeout alone would run up to
    # the deadline); 40 trials is the cap a broken budget would run into. The room is
    # counted in whole trials (the run alone, as before, left room for one under load; 12
    # left room for one when a trial of this call took 3x the first call's, seen idle)
    span = max(2.0, 24 * whole_s)
    reserve = math.ceil(0.4 * span / trial_s)      # a trial is one run
    t0 = time.monotonic()
    res = tune(trials=40, deadline=t0 + span, reserve_runs=reserve, **common)
    took = time.monotonic() - t0
    assert res['stopped_by'] == 'budget' and 2 <= res['ran_now'] < 39, res
    assert took < 0.8 * span, (took, span)
    with pytest.raises(ValueError):
        tune(trials=None, **dict(common, storage=f'sqlite:///{tmp_path / "c.db"}'))


def test_screening_stops_a_failing_candidate_on_the_first_seeds(tmp_path):
    """Once the best trial failed no run, a candidate that fails one of the first fifth of
    the seeds is not run on the rest; a candidate that passes them is run on all."""
    storage = f'sqlite:///{tmp_path / "a.db"}'
    seeds = list(range(5))
    common = dict(cfg=load_config(SIM), scheme='apbvc', us=[0.0], seeds=seeds,
                  storage=storage, study_name='s', seed=1, duration=17.0, jobs=1)
    first = tune(trials=1, **common)
    assert first['failures'] == {'diverged': 0, 'not_converged': 0, 'over_torque_limit': 0}
    study = optuna.load_study(study_name='s', storage=storage)
    file_gains = study.trials[0].params
    study.enqueue_trial(dict(file_gains, **{'time_varying.omega_o': 2.0}))  # too slow
    study.enqueue_trial(dict(file_gains, **{'time_varying.k_d': 2.9}))      # as good
    tune(trials=3, **common)
    trials = optuna.load_study(study_name='s', storage=storage).trials
    assert [t.user_attrs['runs'] for t in trials] == [5, 1, 5]
    assert [t.user_attrs['screened'] for t in trials] == [False, True, False]
    assert trials[1].value >= 17.0 and trials[2].value < 17.0


def test_tune_cli_writes_a_file_simulate_runs_and_a_report(tmp_path):
    out = tmp_path / 'tuned.yaml'
    proc = subprocess.run(
        [sys.executable, '-m', 'pbc_formation.cli', 'tune', '--config', str(EXP),
         '--scheme', 'rpbsc', '--uncertainties', '-0.8:0.8', '--u-points', '2', '--seeds',
         '0', '--trials', '2', '--duration', '4', '--seed', '1', '--jobs', '1', '--out',
         str(out), '--json', '--budget', '170'], cwd=ROOT, capture_output=True, text=True,
        timeout=180)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ''            # no progress when not a terminal
    res = json.loads(proc.stdout)
    assert res['stopped_by'] == 'trials' and res['trials_now'] == 2 and res['trials'] == 2
    assert 0 < res['search_s'] < res['wall_s'] < 170 and res['runs_per_s'] > 0
    cfg = load_config(out)
    assert cfg.values['scheme'] == 'rpbsc'
    for name, val in res['params'].items():
        assert cfg.values[name] == pytest.approx(val, rel=1e-12)
    src = load_config(EXP).values
    assert {k: v for k, v in cfg.values.items() if k not in res['params'] and k != 'scheme'} \
        == {k: v for k, v in src.items() if k not in res['params'] and k != 'scheme'}
    assert res['holdout']['file:all']['runs'] == 2     # seed 1, never searched
    # the torque rule holds (no --allow-saturation): the asked-over-limit count is the
    # failure count of that kind
    for key in ('file:all', 'tuned:all'):
        h = res['holdout'][key]
        assert h['asked_over_limit'] == h['over_torque_limit'] and h['peak_torque_nm'] > 0
    md = Path(res['report']).read_text()
    assert '| tuned | all |' in md and '| file | +0.80 |' in md
    assert Path(res['plot']).stat().st_size > 10_000
    assert res['storage'].startswith('sqlite:///')
    sim = subprocess.run([sys.executable, '-m', 'pbc_formation.cli', 'simulate', '--config',
                          str(out), '--duration', '1', '--json'], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    assert sim.returncode == 0, sim.stderr
    assert json.loads(sim.stdout)['scheme'] == 'rpbsc'


@pytest.mark.parametrize('flags,what', [
    (['--uncertainties', '0.8:-0.8'], '--uncertainties'),
    (['--uncertainties', '-0.8'], '--uncertainties'),
    (['--uncertainties', '0:1.5'], '--uncertainties'),
    (['--seeds', '5-1'], '--seeds'),
    (['--seeds', 'x'], '--seeds'),
    (['--trials', '0'], '--trials'),
    (['--scheme', 'lqr'], '--scheme'),
    (['--storage', 'nosuchdb://x'], '--storage'),
    (['--scheduler', 'tcp://127.0.0.1:1', '--connect-timeout', '1'], '--scheduler')])
def test_tune_bad_input_one_line_exit_2(flags, what, tmp_path, capsys):
    argv = ['tune', '--config', str(SIM), '--scheme', 'apbvc', '--seeds', '0', '--trials',
            '1', '--duration', '1', '--out', str(tmp_path / 't.yaml')]
    for i in range(0, len(flags), 2):
        if flags[i] in argv:
            j = argv.index(flags[i])
            del argv[j:j + 2]
    try:
        rc = main(argv + flags)
    except SystemExit as exc:       # argparse's own checks (--scheme choices)
        rc = exc.code
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1 and what in err, err
    assert 'Traceback' not in err and not (tmp_path / 't.yaml').exists()


def test_tune_needs_a_budget_or_a_trial_count(tmp_path, capsys):
    rc = main(['tune', '--config', str(SIM), '--scheme', 'apbvc', '--seeds', '0', '--budget',
               '0', '--out', str(tmp_path / 't.yaml')])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1 and '--budget' in err, err
    assert not list(tmp_path.iterdir())


def test_allow_saturation_drops_the_torque_rule(tmp_path):
    """The experiment file's own gains ask for more than its 1.5 N m at the start of every
    run (the drivers clip it): failures under the file's limit, none with limit=None
    (--allow-saturation), and a study keeps to the rule it was started with."""
    from pbc_formation.core.errors import ConfigError
    kw = dict(cfg=load_config(EXP), scheme='apbvc', us=[0.0, 0.8], seeds=[0], trials=1,
              study_name='s', duration=0.5, jobs=1)
    strict = tune(storage=f'sqlite:///{tmp_path / "a.db"}', **kw)
    assert strict['failures']['over_torque_limit'] == 2
    with pytest.raises(ConfigError, match='torque_limit differs'):
        tune(storage=f'sqlite:///{tmp_path / "a.db"}', limit=None, **kw)
    loose = tune(storage=f'sqlite:///{tmp_path / "b.db"}', limit=None, **kw)
    assert loose['failures']['over_torque_limit'] == 0
