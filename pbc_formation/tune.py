"""Robust gain tuning over the inertial uncertainty: ``pbc-formation tune``.

``pbc-formation tune --config FILE --scheme apbvc|rpbsc --uncertainties -0.8:0.8
--seeds 0-49 --trials N [--u-points 5] [--holdout-seeds 50-99] [--duration S]
[--scheduler tcp://HOST:PORT] [--storage URL] [--study NAME] [--seed K] [--jobs J]
[--json] --out tuned.yaml``

Optuna searches the gains of :data:`SEARCH_SPACE` for the scheme. Each trial runs every
(U, seed) of the search set through the batched sweep (:func:`pbc_formation.sweep.run_sweep`,
on local processes or on the Dask cluster of ``--scheduler``) and scores the gains with
:func:`robust_objective`: the 90th percentile of t_conv over all runs, a failed run (diverged,
not converged, or asking for more than the file's ``wheel_torque_limit``) counting as
:data:`PENALTY_FACTOR` x duration, plus duration x the fraction of failed runs. The study lives
in an RDB storage (default: SQLite beside ``--out``), so rerunning the same command continues
it up to ``--trials`` complete trials. The best gains are written into a copy of the parameter
file (``--out``, accepted as is by ``simulate``, ``run`` and the nodes) and compared with the
file's gains on held-out seeds the search never saw: ``<out>.report.md`` (tables) and
``<out>.report.png`` (plot).
"""

from __future__ import annotations

import hashlib
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from pbc_formation.core.config import PARAMETERS, load_config
from pbc_formation.core.errors import ConfigError
from pbc_formation.sweep import connect, parse_seeds, run_sweep

__all__ = ['SEARCH_SPACE', 'PENALTY_FACTOR', 'parse_range', 'uncertainty_grid', 'bounds',
           'robust_objective', 'run_scores', 'tune', 'write_tuned_yaml', 'command']

# The gains searched per scheme: (parameter, how its range is given, lo, hi, log scale,
# reason). 'factor': lo and hi multiply the file's value (the gains scale with the robots'
# masses and the configuration's k_s, so a range relative to the file fits every fleet);
# 'abs': absolute bounds. Changing k_s scales the family's phi_stop with it (see
# _with_dependents): phi <= phi_stop is the formation-error test sqrt(2 phi_stop / k_s) up to
# the Laplacian, so a tuned k_s cannot make "converged" easier or harder to reach.
SEARCH_SPACE = {
    'apbvc': (
        ('time_varying.k_s', 'factor', 0.25, 4.0, True,
         'formation stiffness (5.3): speed of the position loop and the peak force '
         'k_s x initial error, hence the torque asked for; phi_stop follows it'),
        ('time_varying.b_s', 'factor', 0.1, 10.0, True,
         'translational damping: too little oscillates, too much creeps (time constant '
         '~ b_s / (k_s lambda_2)); dissipation rate of V'),
        ('time_varying.k_p', 'abs', 0.5, 50.0, True,
         'heading stiffness: the robots push along their headings, so the heading must '
         'track th_o(t) faster than the position loop moves'),
        ('time_varying.k_d', 'abs', 0.1, 20.0, True,
         'heading damping, against robot inertias of 0.03-0.4 kg m^2 (critical damping '
         'near 2 sqrt(k_p I))'),
        ('time_varying.gamma', 'abs', 0.1, 100.0, True,
         'adaptation gain (3.10): faster Theta_hat learning, but a stiffer estimate '
         'excited by w^2 v (and by noise through v)'),
        ('time_varying.omega_o', 'abs', 0.5, 8.0, False,
         'heading reference rate: the rotation that makes every direction reachable for '
         'the underactuated robots; faster sweeps more often but costs Theta w^2 force'),
    ),
    'rpbsc': (
        ('switching.k_s', 'factor', 0.25, 4.0, True,
         'formation stiffness (5.3); phi_stop follows it (see above)'),
        ('switching.b_s', 'factor', 0.1, 10.0, True,
         'translational damping: between switches the robots move along fixed headings, '
         'damping decides how fast each leg settles so that ||v|| <= eps_v allows a switch'),
        ('switching.k_p', 'abs', 0.5, 100.0, True,
         'heading stiffness towards th_sigma: the supervisor waits for |th - th_sigma| <= '
         'heading_tol before the next switch'),
        ('switching.k_d', 'abs', 0.1, 30.0, True,
         'heading damping: settles |w| <= rate_tol after each turn'),
        ('robust.eta', 'factor', 0.1, 10.0, True,
         'sliding gain (4.5): must exceed |Theta_tilde| |w| to absorb the leak (4.7); larger '
         'is more robust but brakes the robots while they turn'),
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
        ('switching.delta_m', 'factor', 0.1, 10.0, True,
         'supervisor: half-width of the strip around G_sigma that counts as reached'),
        ('switching.min_dwell', 'abs', 0.1, 2.0, False,
         'supervisor: min time between switches (guards against chattering switches)'),
    ),
}

PENALTY_FACTOR = 2.0      # a failed run scores 2 x duration (above any t_conv <= duration)
HOLDOUT_U = 5             # default uncertainty points of the grid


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
    """p90 of :func:`run_scores` + duration x (failed runs / runs): lower is better; any
    failure costs, and more than 10 % failures put the p90 itself at the penalty."""
    scores = run_scores(rows, duration, limit)
    failed = float(np.mean(scores >= PENALTY_FACTOR * duration))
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
    sampler = optuna.samplers.TPESampler(seed=seed)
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


def _complete(study) -> list:
    import optuna
    return [t for t in study.get_trials(deepcopy=False)
            if t.state == optuna.trial.TrialState.COMPLETE]


_FILE_LIMIT = object()


def tune(cfg, scheme, us, seeds, trials, storage, study_name, seed=None, duration=None,
         jobs=1, client=None, progress=None, limit=_FILE_LIMIT) -> dict:
    """Run the study up to ``trials`` complete trials; return {'params', 'value', ...}.

    ``limit``: the wheel torque [N m] a run may not ask for (default: the file's
    ``wheel_torque_limit``; None: no such failure)."""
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
    runs = {'n': 0, 't': 0.0}

    def objective(trial):
        params = {}
        for name, lo, hi, log, _ in space:
            params[name] = trial.suggest_float(name, lo, hi, log=log)
        t0 = time.perf_counter()
        rows, _ = run_sweep(cfg, [scheme], us, seeds, duration, jobs,
                            overrides=_with_dependents(cfg, scheme, params), client=client)
        runs['t'] += time.perf_counter() - t0
        runs['n'] += len(rows)
        trial.set_user_attr('failures', _failures(rows, limit))
        return robust_objective(rows, duration, limit)

    def report(study_, trial):
        if progress:
            progress(len(_complete(study_)), trials, study_.best_value,
                     runs['n'] / max(runs['t'], 1e-9))

    todo = max(0, trials - before)
    if todo:
        study.optimize(objective, n_trials=todo, callbacks=[report])
    best = study.best_trial
    return {'params': _with_dependents(cfg, scheme, dict(best.params)),
            'value': float(best.value), 'trial': best.number,
            'failures': best.user_attrs.get('failures'), 'trials': len(_complete(study)),
            'ran_now': todo, 'runs': runs['n'], 'run_s': runs['t']}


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


def _holdout_table(rows_by, us, duration, limit) -> tuple:
    """Markdown lines and per-(gains, U) numbers of the held-out comparison."""
    lines = ['| gains | U | runs | failed (div / not conv / over limit) | t_conv median [s] | '
             't_conv p90 [s] |', '|---|---|---|---|---|---|']
    stats = {}
    for label, rows in rows_by.items():
        for u in list(us) + ['all']:
            rs = rows if u == 'all' else [r for r in rows if r['uncertainty'] == u]
            sc = run_scores(rs, duration, limit)
            f = _failures(rs, limit)
            ok = sc[sc < PENALTY_FACTOR * duration]
            p90 = float(np.percentile(sc, 90))
            med = float(np.median(ok)) if ok.size else None
            stats[(label, u)] = {'runs': len(rs), **f, 'p90': p90, 'median': med,
                                 'failed': int(np.sum(sc >= PENALTY_FACTOR * duration))}
            p90_txt = f'{p90:.2f}' if stats[(label, u)]['failed'] * 10 < len(rs) else \
                f'{p90:.2f} (penalty)'
            lines.append(f"| {label} | {u if u == 'all' else format(u, '+.2f')} | {len(rs)} "
                         f"| {stats[(label, u)]['failed']} ({f['diverged']} / "
                         f"{f['not_converged']} / {f['over_torque_limit']}) | "
                         f"{'-' if med is None else format(med, '.2f')} | {p90_txt} |")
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


def command(args) -> int:
    """``pbc-formation tune`` (parser in :mod:`pbc_formation.cli`); the exit status."""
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
        if val < least:
            raise ConfigError(name, val, f'an integer >= {least}')
    us = uncertainty_grid(lo, hi, args.u_points)
    out = Path(args.out)
    if out.suffix not in ('.yaml', '.yml'):
        raise ConfigError('--out', args.out, 'a .yaml file name')
    storage = args.storage or f'sqlite:///{out.with_suffix(".optuna.db").resolve()}'
    study_name = args.study or f'{Path(args.config).stem}-{args.scheme}'
    duration = float(args.duration or cfg.values['duration'])
    # --allow-saturation: the drivers clip at the limit (as the simulation does); asking for
    # more is then not a failure
    limit = None if args.allow_saturation else cfg.values.get('wheel_torque_limit')
    client = connect(args.scheduler, args.connect_timeout) if args.scheduler else None
    tty = sys.stderr.isatty() and not args.json

    def progress(done, total, best, rate):
        if tty:
            print(f'\rtrial {done}/{total}  best {best:.3f}  {rate:.1f} runs/s   ', end='',
                  file=sys.stderr, flush=True)

    try:
        res = tune(cfg, args.scheme, us, seeds, args.trials, storage, study_name, args.seed,
                   duration, args.jobs, client, progress, limit=limit)
        if tty and res['ran_now']:
            print(file=sys.stderr)
        labels = ('file', 'tuned')
        rows_by = {}
        for label, over in zip(labels, ({}, res['params'])):
            rows_by[label], _ = run_sweep(cfg, [args.scheme], us, holdout, duration,
                                          args.jobs, overrides=over, client=client)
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
    lines, stats = _holdout_table(rows_by, us, duration, limit)
    png = out.with_suffix('.report.png')
    _plot(stats, us, labels, png)
    md = out.with_suffix('.report.md')
    gains = ['| parameter | file | tuned | searched in |', '|---|---|---|---|']
    space = {n: (a, b) for n, a, b, _, _ in bounds(cfg, args.scheme)}
    for name, val in res['params'].items():
        rng = '[%.4g, %.4g]' % space[name] if name in space else 'scaled with k_s'
        gains.append(f'| `{name}` | {cfg.values[name]:.6g} | {val:.6g} | {rng} |')
    better = 1 - stats[('tuned', 'all')]['p90'] / stats[('file', 'all')]['p90']
    md.write_text('\n'.join([
        f'# Tuned {args.scheme} gains for {Path(args.config).name}', '',
        f"Search: U in {us} x seeds {args.seeds} ({len(us) * len(seeds)} runs of "
        f"{duration:g} s per trial), {res['trials']} trials, best trial {res['trial']}, "
        f"objective {res['value']:.4g}. Held-out: seeds {holdout[0]}-{holdout[-1]} "
        f'(never seen by the search) at the same U.', '',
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
                          'storage': storage, 'study': study_name,
                          'holdout': {f'{k[0]}:{k[1]}': v for k, v in stats.items()}}))
    else:
        print('\n'.join(gains + [''] + lines))
        print(f'held-out p90 t_conv: file {stats[("file", "all")]["p90"]:.2f} s, tuned '
              f'{stats[("tuned", "all")]["p90"]:.2f} s ({100 * better:+.1f} % lower)')
        print(f'tuned parameters written to {out}; report {md}, plot {png}; study '
              f'{study_name!r} in {storage}')
    return 0
