"""Robust gain tuning over the inertial uncertainty: ``pbc-formation tune``.

``pbc-formation tune --config FILE --scheme apbvc|rpbsc --uncertainties -0.8:0.8
--seeds 0-39 [--trials N] [--budget S] [--u-points 5] [--holdout-seeds 40-79]
[--duration S] [--allow-saturation] [--scheduler tcp://HOST:PORT] [--storage URL]
[--study NAME] [--seed K] [--jobs J] [--json] --out tuned.yaml``

Optuna searches the gains of :data:`SEARCH_SPACE` for the scheme. Each trial runs every
(U, seed) of the search set through the batched sweep (:func:`pbc_formation.sweep.run_sweep`,
on local processes or on the Dask cluster of ``--scheduler``; first the first fifth of the
seeds, the rest only if the candidate can still be the best) and scores the gains with
:func:`robust_objective`: the 90th percentile of t_conv over all runs, a failed run (diverged,
not converged, or asking for more than the file's ``wheel_torque_limit``) counting as
:data:`PENALTY_FACTOR` x duration, plus a whole duration per failed run (so failures rank
first). The whole command keeps to ``--budget`` seconds of wall time (default
:data:`DEFAULT_BUDGET`): no trial is started that would not leave time for the held-out runs.
The study lives in an RDB storage (default: SQLite beside ``--out``), so rerunning the same
command continues it. The best gains are written into a copy of the parameter file
(``--out``, accepted as is by ``simulate``, ``run`` and the nodes) and compared with the
file's gains on held-out seeds the search never saw: ``<out>.report.md`` (tables) and
``<out>.report.png`` (plot).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

from pbc_formation.core.config import PARAMETERS, load_config
from pbc_formation.core.errors import ConfigError
from pbc_formation.sweep import connect, parse_seeds, run_sweep

__all__ = ['SEARCH_SPACE', 'PENALTY_FACTOR', 'parse_range', 'uncertainty_grid', 'bounds',
           'robust_objective', 'run_scores', 'next_trial_fits', 'tune', 'write_tuned_yaml',
           'command']

# The gains searched per scheme: (parameter, how its range is given, lo, hi, log scale,
# reason). 'factor': lo and hi multiply the file's value (the gains scale with the robots'
# masses and the configuration's k_s, so a range relative to the file fits every fleet);
# 'abs': absolute bounds. Changing k_s scales the family's phi_stop with it (see
# _with_dependents): phi <= phi_stop is the formation-error test sqrt(2 phi_stop / k_s) up to
# the Laplacian, so a tuned k_s cannot make "converged" easier or harder to reach.
SEARCH_SPACE = {
    # The ranges were narrowed where one-at-a-time probes on thesis_sim.yaml (U -0.8, 0, 0.8,
    # seeds 0-1, the file's other gains) failed every run at the old bound: in a budget of
    # ~25 trials, random trials that fail teach the sampler little.
    'apbvc': (
        ('time_varying.k_s', 'factor', 0.25, 3.0, True,
         'formation stiffness (5.3): speed of the position loop and the peak force '
         'k_s x initial error, hence the torque asked for; phi_stop follows it. x2.8 did '
         'not converge at the file\'s b_s'),
        ('time_varying.b_s', 'factor', 0.3, 5.0, True,
         'translational damping: too little oscillates, too much creeps; x0.33 did not '
         'converge, x10 diverged (the held period: b_s dt / m near 2 is unstable)'),
        ('time_varying.k_p', 'abs', 0.5, 50.0, True,
         'heading stiffness: the robots push along their headings, so the heading must '
         'track th_o(t) faster than the position loop moves'),
        ('time_varying.k_d', 'abs', 0.1, 20.0, True,
         'heading damping, against robot inertias of 0.03-0.4 kg m^2 (critical damping '
         'near 2 sqrt(k_p I))'),
        ('time_varying.gamma', 'abs', 1.0, 10.0, True,
         'adaptation gain (3.10): faster Theta_hat learning, but a stiffer estimate '
         'excited by w^2 v (and by noise through v); 0.5 and 20 did not converge'),
        ('time_varying.omega_o', 'abs', 2.0, 5.5, False,
         'heading reference rate: the rotation that makes every direction reachable for '
         'the underactuated robots; faster sweeps more often but costs Theta w^2 force; '
         '1.5 and 6 rad/s did not converge, 5 was faster than the file\'s 3'),
    ),
    'rpbsc': (
        ('switching.k_s', 'factor', 0.5, 4.0, True,
         'formation stiffness (5.3); phi_stop follows it (see above); x0.25 failed a run'),
        ('switching.b_s', 'factor', 0.3, 3.0, True,
         'translational damping: between switches the robots move along fixed headings, '
         'damping decides how fast each leg settles onto G_sigma; x0.1 and x10 did not '
         'converge'),
        ('switching.k_p', 'factor', 0.2, 6.0, True,
         'heading stiffness towards th_sigma (relative: it scales with the robots\' '
         'inertias): the supervisor waits for |th - th_sigma| <= heading_tol; 0.5 and 7 '
         'did not converge in thesis_sim, 100 (the old bound) was the fastest'),
        ('switching.k_d', 'factor', 0.25, 4.0, True,
         'heading damping (relative, as k_p): settles |w| <= rate_tol after each turn; '
         'x0.2 did not converge'),
        ('robust.eta', 'factor', 0.5, 10.0, True,
         'sliding gain (4.5): must exceed |Theta_tilde| |w| to absorb the leak (4.7); larger '
         'is more robust but brakes the robots while they turn; x0.1 did not converge'),
        ('robust.eps_s', 'factor', 0.1, 10.0, True,
         'boundary layer of sat(v / eps_s) (4.13), the epsilon of the sliding term: thin '
         'chatters, thick leaves a residual leak'),
        ('switching.eps_v', 'factor', 0.1, 10.0, True,
         'supervisor: max ||v|| to switch; small waits long at each leg, large switches '
         'while still moving'),
        ('switching.heading_tol', 'factor', 0.1, 10.0, True,
         'supervisor: max |th - th_sigma| to switch'),
        ('switching.rate_tol', 'factor', 0.1, 10.0, True,
         'supervisor: max |w| to switch (also where sgn becomes sat)'),
        ('switching.delta_m', 'factor', 0.1, 100.0, True,
         'supervisor: half-width of the strip around G_sigma that counts as reached; the '
         'condition that ends a leg in thesis_sim (||v|| is ~1/3 eps_v by then), so it sets '
         'the leg time; x10 (the old bound) was the fastest'),
        ('switching.min_dwell', 'abs', 0.1, 1.0, False,
         'supervisor: min time between switches (guards against chattering switches); '
         'not binding up to 1 s in thesis_sim (legs of 1.1-2.4 s), 2 s slowed every run'),
        ('switching.turn_time', 'abs', 0.0, 1.0, False,
         'set-point transition time (0: the thesis step): the robots move along the turning '
         'heading during a turn, which brings back the error of the leg before; '
         'thesis_sim\'s 0.6 s leaves ~1/10 of phi per leg (5-9 switches), 0.2 s ~1/60 but '
         'stalled some runs at phi ~ 300 phi_stop, 1.2 s is slower'),
    ),
}

PENALTY_FACTOR = 2.0      # a failed run scores 2 x duration (above any t_conv <= duration)
HOLDOUT_U = 5             # default uncertainty points of the grid
DEFAULT_BUDGET = 540.0    # s, --budget: the whole documented command within 10 minutes
SCREEN_DIVISOR = 5        # a trial first runs the first 1/5 of the seeds (all U), see tune
SCREEN_P90 = 1.3          # ... and stops there if it failed a run or its p90 is 1.3 x the best
# TPE's random trials before it models (Optuna's default 10 is half of what a 10-minute
# budget runs; the file's gains are one of them)
STARTUP_TRIALS = 5
REPORT_S = 8.0            # s of the budget kept for writing the file, report and plot


def parse_range(name: str, text: str, lo=-9.0, hi=1.0) -> tuple:
    """'LO:HI' -> (LO, HI), lo <= LO < HI < hi."""
    try:
        a, b = (float(p) for p in str(text).split(':'))
    except ValueError:
        raise ConfigError(name, text, "a range 'LO:HI', e.g. '-0.8:0.8'") from None
    if not (math.isfinite(a) and math.isfinite(b) and lo <= a < b < hi):
        raise ConfigError(name, text, f"a range 'LO:HI' with {lo:g} <= LO < HI < {hi:g}")
    return a, b


def uncertainty_grid(lo: float, hi: float, points: int) -> list:
    """``points`` uncertainties evenly spaced over [lo, hi], both ends included."""
    return [float(round(u, 12)) for u in np.linspace(lo, hi, points)]


def bounds(cfg, scheme: str) -> list:
    """[(parameter, lo, hi, log, reason), ...] of :data:`SEARCH_SPACE` for this file, each
    range clipped to the parameter's allowed values."""
    out = []
    for name, how, a, b, log, why in SEARCH_SPACE[scheme]:
        base = cfg.values[name]
        lo, hi = (a * base, b * base) if how == 'factor' else (a, b)
        p = PARAMETERS[name]
        lo = max(lo, p.lo if not p.lo_open else math.nextafter(p.lo, math.inf))
        hi = min(hi, p.hi)
        out.append((name, float(lo), float(hi), log, why))
    return out


def _with_dependents(cfg, scheme: str, params: dict) -> dict:
    """The overrides of ``params``, with the family's phi_stop scaled like its k_s."""
    out = dict(params)
    fam = 'time_varying' if scheme in ('pbvc', 'apbvc') else 'switching'
    ks = f'{fam}.k_s'
    if ks in out:
        out[f'{fam}.phi_stop'] = cfg.values[f'{fam}.phi_stop'] * out[ks] / cfg.values[ks]
    return out


def run_scores(rows, duration: float, limit) -> np.ndarray:
    """Per run: t_conv, or PENALTY_FACTOR x duration if it failed (diverged, not converged,
    or asked for more than ``limit`` N m at a wheel)."""
    out = []
    for r in rows:
        over = limit is not None and r.get('peak_wheel_torque_nm') is not None and \
            r['peak_wheel_torque_nm'] > limit
        ok = r['converged'] and not r['diverged'] and not over and r['t_conv'] is not None
        out.append(float(r['t_conv']) if ok else PENALTY_FACTOR * duration)
    return np.array(out, dtype=float)


def robust_objective(rows, duration: float, limit) -> float:
    """p90 of :func:`run_scores` + duration x (number of failed runs), lower is better.

    Every failed run costs a whole duration, more than the p90 of any candidate without
    failures can gain (that p90 is below the duration): the search ranks by the number of
    failures first, then by the p90 (a per-run cost of duration / runs, as before, let one
    failure in 250 runs cost 0.12 s, cheaper than the p90 it bought, and the held-out seeds
    found the failures the search had accepted)."""
    scores = run_scores(rows, duration, limit)
    failed = int(np.sum(scores >= PENALTY_FACTOR * duration))
    return float(np.percentile(scores, 90)) + duration * failed


def _failures(rows, limit) -> dict:
    div = sum(bool(r['diverged']) for r in rows)
    over = sum(limit is not None and r.get('peak_wheel_torque_nm') is not None and
               r['peak_wheel_torque_nm'] > limit for r in rows)
    nconv = sum(not r['converged'] and not r['diverged'] for r in rows)
    return {'diverged': div, 'not_converged': nconv, 'over_torque_limit': over}


def _study(storage: str, name: str, seed, attrs: dict):
    import optuna
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    try:
        store = optuna.storages.RDBStorage(storage)
    except Exception as exc:    # noqa: B902 - SQLAlchemy and optuna raise many kinds
        raise ConfigError('--storage', storage, 'an RDB URL that opens, e.g. '
                          f'sqlite:///tune.db ({type(exc).__name__})') from None
    sampler = optuna.samplers.TPESampler(seed=seed, n_startup_trials=STARTUP_TRIALS)
    study = optuna.create_study(storage=store, study_name=name, direction='minimize',
                                sampler=sampler, load_if_exists=True)
    old = study.user_attrs
    if not old:
        for k, v in attrs.items():
            study.set_user_attr(k, v)
    else:
        for k, v in attrs.items():
            if old.get(k) != v:
                raise ConfigError('--study', name, f'a study of the same tuning problem '
                                  f'({k} differs in {storage}); use another --study')
    return study


def _best(study) -> float:
    """The best value of the study's complete trials, inf when there is none."""
    vals = [t.value for t in _complete(study) if t.value is not None]
    return min(vals) if vals else math.inf


def _complete(study) -> list:
    import optuna
    return [t for t in study.get_trials(deepcopy=False)
            if t.state == optuna.trial.TrialState.COMPLETE]


_FILE_LIMIT = object()
# the next trial and the held-out runs are planned at 1.15 x their measured time (the
# machine's load varies between trials)
BUDGET_MARGIN = 1.15


def next_trial_fits(now: float, deadline: float, slowest: float, run_s: float,
                    reserve_runs: int) -> bool:
    """Whether one more trial (``slowest`` s, the slowest so far) and then ``reserve_runs``
    runs (``run_s`` s each, measured) end before ``deadline``, both at
    :data:`BUDGET_MARGIN` x their estimate."""
    return now + BUDGET_MARGIN * (slowest + reserve_runs * run_s) <= deadline


def tune(cfg, scheme, us, seeds, trials, storage, study_name, seed=None, duration=None,
         jobs=1, client=None, progress=None, limit=_FILE_LIMIT, deadline=None,
         reserve_runs=0) -> dict:
    """Run the study up to ``trials`` complete trials (None: no count) or until ``deadline``;
    return {'params', 'value', ...}.

    ``limit``: the wheel torque [N m] a run may not ask for (default: the file's
    ``wheel_torque_limit``; None: no such failure). ``deadline`` (a :func:`time.monotonic`
    time, None: none): no trial is started that would not end before it with time left for
    ``reserve_runs`` more runs (the held-out evaluation), both estimated from this call's
    trials (the slowest trial; the runs/s of its largest sweeps) x :data:`BUDGET_MARGIN`;
    it is also Optuna's ``timeout``. At least one trial is run when the study has none."""
    if trials is None and deadline is None:
        raise ValueError('tune: a number of trials or a deadline')
    duration = float(duration or cfg.values['duration'])
    if limit is _FILE_LIMIT:
        limit = cfg.values.get('wheel_torque_limit')
    space = bounds(cfg, scheme)
    attrs = {'config_sha256': hashlib.sha256(json.dumps(cfg.values, sort_keys=True,
                                                        default=str).encode()).hexdigest(),
             'scheme': scheme, 'uncertainties': list(us), 'seeds': list(seeds),
             'duration': duration, 'torque_limit': limit}
    study = _study(storage, study_name, seed, attrs)
    before = len(_complete(study))
    if before == 0 and not study.get_trials(deepcopy=False):
        # the file's gains are the first trial: the search starts from what works
        base = {n: cfg.values[n] for n, lo, hi, _, _ in space if lo <= cfg.values[n] <= hi}
        study.enqueue_trial(base)
    runs = {'n': 0, 't': 0.0, 'slowest': 0.0, 'stopped_by': 'trials', 'ran': 0, 't0': 0.0,
            'big_n': 0, 'big': [0, 0.0]}

    first = seeds[:max(1, len(seeds) // SCREEN_DIVISOR)]
    rest = seeds[len(first):]

    def sweep(params, some):
        t0 = time.perf_counter()
        rows, _ = run_sweep(cfg, [scheme], us, some, duration, jobs,
                            overrides=_with_dependents(cfg, scheme, params), client=client)
        wall = time.perf_counter() - t0
        runs['t'] += wall
        runs['n'] += len(rows)
        # the rate of the largest sweeps: the held-out sweeps are large, and a small sweep
        # (a screening) runs slower per run (the batches are smaller, the pool's start costs)
        if len(rows) > runs['big_n']:
            runs['big_n'], runs['big'] = len(rows), [0, 0.0]
        if len(rows) == runs['big_n']:
            runs['big'][0] += len(rows)
            runs['big'][1] += wall
        return rows

    def objective(trial):
        runs['t0'] = time.perf_counter()
        params = {}
        for name, lo, hi, log, _ in space:
            params[name] = trial.suggest_float(name, lo, hi, log=log)
        rows = sweep(params, first)
        value = robust_objective(rows, duration, limit)
        failed = bool(np.any(run_scores(rows, duration, limit) >= PENALTY_FACTOR * duration))
        best = _best(trial.study)
        # screening on the first seeds (all U), while the best so far failed no run: a
        # candidate that failed one already cannot become the best (each failure costs a
        # duration, more than any p90), one whose p90 is SCREEN_P90 x the best is taken as
        # worse; the rest of its seeds are not run, its value is that of the first seeds
        screened = bool(rest) and best < duration and (failed or value > SCREEN_P90 * best)
        trial.set_user_attr('screened', screened)
        if rest and not screened:
            rows = rows + sweep(params, rest)
            value = robust_objective(rows, duration, limit)
        trial.set_user_attr('failures', _failures(rows, limit))
        trial.set_user_attr('runs', len(rows))
        return value

    def out_of_time() -> bool:
        if deadline is None or not runs['n']:
            return False
        return not next_trial_fits(time.monotonic(), deadline, runs['slowest'],
                                   runs['big'][1] / runs['big'][0], reserve_runs)

    def report(study_, trial):
        # the trial's whole time: sampling, its runs, the storage's commit
        runs['slowest'] = max(runs['slowest'], time.perf_counter() - runs['t0'])
        runs['ran'] += 1
        if progress:
            progress(len(_complete(study_)), trials, study_.best_value,
                     runs['n'] / max(runs['t'], 1e-9))
        if out_of_time():
            runs['stopped_by'] = 'budget'
            study_.stop()

    todo = None if trials is None else max(0, trials - before)
    if before == 0 and todo != 0:
        # the first trial runs whatever the budget: the study needs one to have a best
        study.optimize(objective, n_trials=1, callbacks=[report])
        todo = None if todo is None else todo - 1
    if todo is None or todo > 0:
        left = None if deadline is None else deadline - time.monotonic()
        if left is not None and (left <= 0 or out_of_time()):
            runs['stopped_by'] = 'budget'
        elif runs['stopped_by'] != 'budget':
            study.optimize(objective, n_trials=todo, timeout=left, callbacks=[report])
            if left is not None and time.monotonic() >= deadline:
                runs['stopped_by'] = 'budget'
    best = study.best_trial
    return {'params': _with_dependents(cfg, scheme, dict(best.params)),
            'value': float(best.value), 'trial': best.number,
            'failures': best.user_attrs.get('failures'), 'trials': len(_complete(study)),
            'ran_now': runs['ran'], 'runs': runs['n'], 'run_s': runs['t'],
            'slowest_trial_s': runs['slowest'], 'stopped_by': runs['stopped_by']}


def write_tuned_yaml(src, dst, scheme: str, params: dict, note: str) -> None:
    """A copy of the parameter file ``src`` with ``scheme`` and ``params`` set, every other
    entry kept (node sections too; a tuned key a node section sets is set there as well)."""
    import yaml
    doc = yaml.safe_load(Path(src).read_text())
    values = dict(params, scheme=scheme)
    for section, body in doc.items():
        tree = body['ros__parameters']
        for name, val in values.items():
            if section != '/**' and not _has(tree, name):
                continue
            _put(tree, name, val)
    text = ''.join(f'# {line}\n' for line in note.splitlines())
    Path(dst).parent.mkdir(parents=True, exist_ok=True)
    Path(dst).write_text(text + yaml.safe_dump(doc, sort_keys=False,
                                               default_flow_style=None))


def _has(tree: dict, name: str) -> bool:
    if name in tree:
        return True
    head, _, rest = name.partition('.')
    return bool(rest) and isinstance(tree.get(head), dict) and _has(tree[head], rest)


def _put(tree: dict, name: str, val) -> None:
    # a flat dotted key where the file has one, else the nested maps
    if name in tree or '.' not in name:
        tree[name] = val
        return
    head, _, rest = name.partition('.')
    if not isinstance(tree.get(head), dict):
        tree[head] = {}
    _put(tree[head], rest, val)


def _holdout_table(rows_by, us, duration, limit, file_limit=None) -> tuple:
    """Markdown lines and per-(gains, U) numbers of the held-out comparison; ``file_limit``:
    the file's wheel_torque_limit, whose violations are counted even when ``limit`` is None
    (--allow-saturation)."""
    lines = ['| gains | U | runs | failed (div / not conv / over limit) | t_conv median [s] | '
             't_conv p90 [s] | peak wheel torque asked, max [N m] | runs asking more than '
             'wheel_torque_limit |', '|---|---|---|---|---|---|---|---|']
    stats = {}
    for label, rows in rows_by.items():
        for u in list(us) + ['all']:
            rs = rows if u == 'all' else [r for r in rows if r['uncertainty'] == u]
            sc = run_scores(rs, duration, limit)
            f = _failures(rs, limit)
            ok = sc[sc < PENALTY_FACTOR * duration]
            p90 = float(np.percentile(sc, 90))
            med = float(np.median(ok)) if ok.size else None
            peaks = [r['peak_wheel_torque_nm'] for r in rs
                     if r.get('peak_wheel_torque_nm') is not None]
            peak = float(max(peaks)) if peaks else None
            stats[(label, u)] = {'runs': len(rs), **f, 'p90': p90, 'median': med,
                                 'failed': int(np.sum(sc >= PENALTY_FACTOR * duration)),
                                 'peak_torque_nm': peak,
                                 'asked_over_limit': None if file_limit is None else
                                 _failures(rs, file_limit)['over_torque_limit']}
            p90_txt = f'{p90:.2f}' if stats[(label, u)]['failed'] * 10 < len(rs) else \
                f'{p90:.2f} (penalty)'
            lines.append(f"| {label} | {u if u == 'all' else format(u, '+.2f')} | {len(rs)} "
                         f"| {stats[(label, u)]['failed']} ({f['diverged']} / "
                         f"{f['not_converged']} / {f['over_torque_limit']}) | "
                         f"{'-' if med is None else format(med, '.2f')} | {p90_txt} | "
                         f"{'-' if peak is None else format(peak, '.2f')} | "
                         f"{'-' if file_limit is None else stats[(label, u)]['asked_over_limit']}"
                         ' |')
    return lines, stats


def _plot(stats, us, labels, path) -> None:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    x = np.arange(len(us))
    w = 0.38
    for k, label in enumerate(labels):
        ax[0].bar(x + (k - 0.5) * w, [stats[(label, u)]['p90'] for u in us], w, label=label)
        ax[1].bar(x + (k - 0.5) * w, [stats[(label, u)]['failed'] for u in us], w,
                  label=label)
    for a in ax:
        a.set_xticks(x, [f'{u:+.2f}' for u in us])
        a.set_xlabel('uncertainty U')
        a.legend()
    ax[0].set_ylabel('p90 t_conv [s] (failed runs at the penalty)')
    ax[0].set_title('held-out seeds: p90 convergence time')
    ax[1].set_ylabel('failed runs')
    ax[1].set_title('held-out seeds: failed runs')
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _process_age() -> float:
    """Seconds since this process started (Linux: /proc; elsewhere 0), so that the budget
    counts the interpreter's start and imports too."""
    try:
        ticks = float(Path('/proc/self/stat').read_text().rsplit(')', 1)[1].split()[19])
        age = time.clock_gettime(time.CLOCK_BOOTTIME) - ticks / os.sysconf('SC_CLK_TCK')
    except (OSError, ValueError, IndexError, AttributeError):
        return 0.0
    return min(max(age, 0.0), 3600.0)


def command(args) -> int:
    """``pbc-formation tune`` (parser in :mod:`pbc_formation.cli`); the exit status."""
    start = time.monotonic() - _process_age()
    cfg = load_config(args.config)
    lo, hi = parse_range('--uncertainties', args.uncertainties)
    seeds = parse_seeds(args.seeds)
    holdout = parse_seeds(args.holdout_seeds) if args.holdout_seeds else \
        list(range(max(seeds) + 1, max(seeds) + 1 + len(seeds)))
    if set(holdout) & set(seeds):
        raise ConfigError('--holdout-seeds', args.holdout_seeds, 'seeds outside --seeds')
    if max(holdout) > 2**31 - 1:
        raise ConfigError('--seeds', args.seeds, 'room for as many held-out seeds above it')
    for name, val, least in (('--trials', args.trials, 1), ('--u-points', args.u_points, 2),
                             ('--jobs', args.jobs, 1)):
        if val is not None and val < least:
            raise ConfigError(name, val, f'an integer >= {least}')
    if not args.budget and args.trials is None:
        raise ConfigError('--budget', args.budget, 'a time budget > 0 s, or --trials N')
    us = uncertainty_grid(lo, hi, args.u_points)
    out = Path(args.out)
    if out.suffix not in ('.yaml', '.yml'):
        raise ConfigError('--out', args.out, 'a .yaml file name')
    storage = args.storage or f'sqlite:///{out.with_suffix(".optuna.db").resolve()}'
    if not args.storage:
        out.parent.mkdir(parents=True, exist_ok=True)   # the default study lives beside it
    study_name = args.study or f'{Path(args.config).stem}-{args.scheme}'
    duration = float(args.duration or cfg.values['duration'])
    # --allow-saturation: the drivers clip at the limit (as the simulation does); asking for
    # more is then not a failure
    limit = None if args.allow_saturation else cfg.values.get('wheel_torque_limit')
    client = connect(args.scheduler, args.connect_timeout) if args.scheduler else None
    tty = sys.stderr.isatty() and not args.json

    def progress(done, total, best, rate):
        if tty:
            count = f'{done}' if total is None else f'{done}/{total}'
            left = '' if not args.budget else \
                f'  {max(0.0, start + args.budget - time.monotonic()):.0f} s left'
            print(f'\rtrial {count}  best {best:.3f}  {rate:.1f} runs/s{left}   ', end='',
                  file=sys.stderr, flush=True)

    # the budget covers the whole command: the search stops in time for the held-out runs
    # (both gains on every (U, held-out seed)) and for writing the report
    deadline = start + args.budget - REPORT_S if args.budget else None
    try:
        res = tune(cfg, args.scheme, us, seeds, args.trials, storage, study_name, args.seed,
                   duration, args.jobs, client, progress, limit=limit, deadline=deadline,
                   reserve_runs=2 * len(us) * len(holdout))
        if tty and res['ran_now']:
            print(file=sys.stderr)
        search_s = time.monotonic() - start
        labels = ('file', 'tuned')
        rows_by = {}
        for label, over in zip(labels, ({}, res['params'])):
            rows_by[label], _ = run_sweep(cfg, [args.scheme], us, holdout, duration,
                                          args.jobs, overrides=over, client=client)
        holdout_s = time.monotonic() - start - search_s
    except KeyboardInterrupt:
        print(f'pbc-formation: interrupted; the study is in {storage} (rerun the same '
              'command to continue)', file=sys.stderr)
        return 130
    finally:
        if client is not None:
            client.close()
    note = (f'Tuned by `pbc-formation tune` from {Path(args.config).name}: scheme '
            f'{args.scheme}, U {lo:g}:{hi:g} ({args.u_points} points), seeds {args.seeds}, '
            f"{res['trials']} trials,\nobjective {res['value']:.4g} (p90 t_conv with "
            f'failures at {PENALTY_FACTOR:g} x {duration:g} s, + {duration:g} s x failed '
            'fraction). Report: ' + out.with_suffix('.report.md').name)
    write_tuned_yaml(args.config, out, args.scheme, res['params'], note)
    load_config(out)            # what simulate, run and the nodes will read
    lines, stats = _holdout_table(rows_by, us, duration, limit,
                                  cfg.values.get('wheel_torque_limit'))
    png = out.with_suffix('.report.png')
    _plot(stats, us, labels, png)
    md = out.with_suffix('.report.md')
    gains = ['| parameter | file | tuned | searched in |', '|---|---|---|---|']
    space = {n: (a, b) for n, a, b, _, _ in bounds(cfg, args.scheme)}
    for name, val in res['params'].items():
        rng = '[%.4g, %.4g]' % space[name] if name in space else 'scaled with k_s'
        gains.append(f'| `{name}` | {cfg.values[name]:.6g} | {val:.6g} | {rng} |')
    better = 1 - stats[('tuned', 'all')]['p90'] / stats[('file', 'all')]['p90']
    wall = time.monotonic() - start
    rate = res['runs'] / max(res['run_s'], 1e-9)
    timing = (f"Wall time {wall:.0f} s (budget {args.budget:g} s): search {search_s:.0f} s, "
              f"{res['ran_now']} trials now ({res['runs']} runs, {rate:.1f} runs/s, stopped "
              f"by the {'time budget' if res['stopped_by'] == 'budget' else 'trial count'}), "
              f'held-out {holdout_s:.0f} s ({2 * len(us) * len(holdout)} runs), '
              f'{args.jobs} jobs.')
    md.write_text('\n'.join([
        f'# Tuned {args.scheme} gains for {Path(args.config).name}', '',
        f"Search: U in {us} x seeds {args.seeds} ({len(us) * len(seeds)} runs of "
        f"{duration:g} s per trial), {res['trials']} trials, best trial {res['trial']}, "
        f"objective {res['value']:.4g}. Held-out: seeds {holdout[0]}-{holdout[-1]} "
        f'(never seen by the search) at the same U.', '', timing, '',
        'Failed run: diverged, not converged' + (
            ' (no torque rule: no wheel_torque_limit, or --allow-saturation)' if limit is None
            else
            f', or asking for more than {limit:g} N m at a wheel (wheel_torque_limit)') +
        f'; it counts as {PENALTY_FACTOR:g} x {duration:g} s in the p90.', '', *gains, '',
        *lines, '',
        f'Held-out p90 t_conv over all U: file {stats[("file", "all")]["p90"]:.2f} s, tuned '
        f'{stats[("tuned", "all")]["p90"]:.2f} s ({100 * better:+.1f} % lower).', '',
        f'![held-out comparison]({png.name})', '']))
    if args.json:
        print(json.dumps({'params': res['params'], 'objective': res['value'],
                          'trials': res['trials'], 'best_trial': res['trial'],
                          'out': str(out), 'report': str(md), 'plot': str(png),
                          'storage': storage, 'study': study_name, 'wall_s': wall,
                          'search_s': search_s, 'holdout_s': holdout_s,
                          'runs_per_s': rate, 'stopped_by': res['stopped_by'],
                          'trials_now': res['ran_now'],
                          'holdout': {f'{k[0]}:{k[1]}': v for k, v in stats.items()}}))
    else:
        print('\n'.join(gains + [''] + lines))
        print(f'held-out p90 t_conv: file {stats[("file", "all")]["p90"]:.2f} s, tuned '
              f'{stats[("tuned", "all")]["p90"]:.2f} s ({100 * better:+.1f} % lower)')
        print(timing)
        print(f'tuned parameters written to {out}; report {md}, plot {png}; study '
              f'{study_name!r} in {storage}')
    return 0
