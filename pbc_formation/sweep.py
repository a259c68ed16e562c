"""Monte-Carlo sweeps over schemes, uncertainties and seeds with the batched core.

``pbc-formation sweep --config FILE --schemes apbvc,rpbsc --uncertainties 0.2,0.8,-0.8
--seeds 0-99 [--duration S] [--jobs J] [--batch B] [--out results.csv] [--plots DIR]
[--json]``

All (uncertainty, seed) pairs of one scheme are cut into batches of at most ``B`` scenarios
(default :func:`auto_batch`: the largest batches that still give every worker a task);
each batch is one call of :func:`pbc_formation.core.scenario.simulate_batch` (the scenarios
advance together as arrays, each with its own supervisor, stop flag and energy ledger), and
batches are spread over ``J`` worker processes. A diverging scenario is reported in its row
(``diverged``) and never stops the others. Output: one CSV row per run and a summary per
(scheme, uncertainty): convergence rate (``converged``: phi reached phi_stop and the
practical stop holds; ``reached``: phi crossed phi_stop once), t_conv median and 90th
percentile, terminal error median and max, and the median of ``mean_error_m`` (the
formation error averaged over the last 10 s, the thesis' metric for runs that float).
"""

from __future__ import annotations

import csv
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np

from pbc_formation.core.errors import ConfigError
from pbc_formation.core.textfmt import number

__all__ = ['ROW_FIELDS', 'parse_seeds', 'parse_floats', 'auto_batch', 'run_sweep', 'summarise',
           'register']

ROW_FIELDS = ('scheme', 'uncertainty', 'seed', 'reached', 'converged', 't_conv',
              'terminal_error_m', 'mean_error_m', 'switches', 'energy_residual_rel',
              'max_leak_rel', 'theta_hat_error_rel', 'diverged', 't_diverged')


def parse_seeds(text: str) -> list:
    """'0-99' or '1,5,7' or '0-9,20' -> sorted unique seeds."""
    seeds = set()
    try:
        for part in text.split(','):
            part = part.strip()
            if '-' in part:
                lo, hi = (int(p) for p in part.split('-', 1))
                if hi < lo:
                    raise ValueError
                seeds.update(range(lo, hi + 1))
            else:
                seeds.add(int(part))
    except ValueError:
        raise ConfigError('--seeds', text, "ranges and lists of integers, e.g. '0-99' or "
                          "'1,5,9'") from None
    if not seeds or min(seeds) < 0 or max(seeds) > 2**31 - 1:
        raise ConfigError('--seeds', text, 'integers in [0, 2147483647]')
    return sorted(seeds)


def parse_floats(name: str, text: str, lo=-9.0, hi=1.0) -> list:
    """'0.2,0.8,-0.8' -> floats in [lo, hi)."""
    try:
        vals = [float(p) for p in text.split(',') if p.strip()]
    except ValueError:
        raise ConfigError(name, text, 'a comma-separated list of numbers') from None
    if not vals or not all(np.isfinite(v) and lo <= v < hi for v in vals):
        raise ConfigError(name, text, f'numbers in [{lo:g}, {hi:g})')
    return vals


def _rows(result, theta_true) -> list:
    rows = []
    for i, s in enumerate(result.summaries):
        th_hat = np.asarray(s['theta_hat_final'])
        e = s['energy']
        v0 = e['V0'] if e['V0'] > 0 else float('nan')
        rows.append({
            'scheme': s['scheme'], 'uncertainty': s['uncertainty'], 'seed': s['seed'],
            'reached': s['reached'], 'converged': s['converged'], 't_conv': s['t_conv'],
            'terminal_error_m': s['formation_error_m'], 'mean_error_m': s['mean_error_m'],
            'switches': s['switches'],
            'energy_residual_rel': e['residual'] / v0, 'max_leak_rel': e['max_leak'] / v0,
            'theta_hat_error_rel': float(np.max(np.abs(th_hat / theta_true - 1.0))),
            'diverged': s['diverged'], 't_diverged': s['t_diverged'],
        })
    return rows


def _run_chunk(config_path: str, overrides: dict, scheme: str, pairs: list, duration):
    from pbc_formation.core.config import load_config
    from pbc_formation.core.scenario import simulate_batch
    from pbc_formation.core.velocity_base import simulate_velocity_batch
    cfg = load_config(config_path, **overrides)
    us = [p[0] for p in pairs]
    seeds = [p[1] for p in pairs]
    # driver.output: velocity -> the velocity-controlled base chain (issue 7)
    run = simulate_velocity_batch if cfg.values['driver.output'] == 'velocity' else \
        simulate_batch
    res = run(cfg, scheme, us, seeds, duration, record=False)
    return _rows(res, cfg.fleet.theta), res.wall_s


MAX_AUTO_BATCH = 1024


def auto_batch(n_pairs: int, n_schemes: int, jobs: int) -> int:
    """Scenarios per core call when ``--batch`` is not given: as large as possible (the
    per-scenario cost of a batched step falls with the batch: numpy call overhead is
    shared) while giving every worker a task: ceil(n_pairs / ceil(jobs / n_schemes)),
    at most :data:`MAX_AUTO_BATCH`."""
    per_scheme = -(-max(jobs, 1) // max(n_schemes, 1))
    return max(1, min(MAX_AUTO_BATCH, -(-n_pairs // per_scheme)))


def run_sweep(config_path, schemes, uncertainties, seeds, duration=None, jobs=1, batch=None,
              progress=None, overrides=None) -> tuple:
    """Run every (scheme, U, seed); return (rows sorted by scheme, U, seed; wall seconds).

    ``batch``: scenarios per core call (None: :func:`auto_batch`)."""
    overrides = dict(overrides or {})
    tasks = []
    pairs = [(u, s) for u in uncertainties for s in seeds]
    if batch is None:
        batch = auto_batch(len(pairs), len(schemes), jobs)
    for scheme in schemes:
        for k in range(0, len(pairs), batch):
            tasks.append((scheme, pairs[k:k + batch]))
    total = sum(len(p) for _, p in tasks)
    rows = []
    wall0 = time.perf_counter()
    done = 0
    if jobs <= 1:
        for scheme, pairs in tasks:
            r, _ = _run_chunk(str(config_path), overrides, scheme, pairs, duration)
            rows.extend(r)
            done += len(pairs)
            if progress:
                progress(done, total)
    else:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            futs = [pool.submit(_run_chunk, str(config_path), overrides, scheme, pairs,
                                duration) for scheme, pairs in tasks]
            for fut in as_completed(futs):
                r, _ = fut.result()
                rows.extend(r)
                done += len(r)
                if progress:
                    progress(done, total)
    order = {s: i for i, s in enumerate(schemes)}
    rows.sort(key=lambda r: (order[r['scheme']], r['uncertainty'], r['seed']))
    return rows, time.perf_counter() - wall0


def summarise(rows) -> list:
    """One dict per (scheme, uncertainty)."""
    groups = {}
    for r in rows:
        groups.setdefault((r['scheme'], r['uncertainty']), []).append(r)
    out = []
    for (scheme, u), rs in groups.items():
        tc = np.array([r['t_conv'] for r in rs if r['converged']], dtype=float)
        err = np.array([r['terminal_error_m'] for r in rs if not r['diverged']], dtype=float)
        mean = np.array([r['mean_error_m'] for r in rs if r['mean_error_m'] is not None],
                        dtype=float)
        out.append({
            'scheme': scheme, 'uncertainty': u, 'runs': len(rs),
            'reached': int(sum(r['reached'] for r in rs)),
            'converged': int(sum(r['converged'] for r in rs)),
            'convergence_rate': float(np.mean([r['converged'] for r in rs])),
            'diverged': int(sum(r['diverged'] for r in rs)),
            't_conv_median': float(np.median(tc)) if tc.size else None,
            't_conv_p90': float(np.percentile(tc, 90)) if tc.size else None,
            'error_median_m': float(np.median(err)) if err.size else None,
            'error_max_m': float(np.max(err)) if err.size else None,
            'mean_error_median_m': float(np.median(mean)) if mean.size else None,
        })
    return out


def _fmt(v, scale=1.0, fmt='.2f'):
    return number(v, fmt, missing='-', scale=scale)


def summary_table(summary) -> str:
    """The thesis comparison as a text table."""
    lines = ['scheme  U      runs  reach  conv   rate   div  t_conv med  t_conv p90  '
             'err med [mm]  err max [mm]  mean err med [mm]']
    for s in summary:
        lines.append(f"{s['scheme']:<7} {s['uncertainty']:+.2f}  {s['runs']:>4}  "
                     f"{s['reached']:>5}  {s['converged']:>4}  "
                     f"{100 * s['convergence_rate']:5.1f}%  "
                     f"{s['diverged']:>3}  {_fmt(s['t_conv_median']):>10}  "
                     f"{_fmt(s['t_conv_p90']):>10}  {_fmt(s['error_median_m'], 1e3, '.3f'):>12}"
                     f"  {_fmt(s['error_max_m'], 1e3, '.3f'):>12}"
                     f"  {_fmt(s['mean_error_median_m'], 1e3, '.3f'):>17}")
    return '\n'.join(lines)


def write_csv(rows, path) -> None:
    """One row per run, columns :data:`ROW_FIELDS`; empty cells for None."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open('w', newline='') as fh:
        wr = csv.DictWriter(fh, fieldnames=ROW_FIELDS)
        wr.writeheader()
        for r in rows:
            wr.writerow({k: ('' if r[k] is None else r[k]) for k in ROW_FIELDS})


def write_plots(rows, summary, directory) -> list:
    """t_conv distributions and convergence rates per scheme and uncertainty (PNG)."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    labels = [f"{s['scheme']}\nU={s['uncertainty']:+g}" for s in summary]
    fig, ax = plt.subplots(1, 2, figsize=(max(8, 1.3 * len(labels)), 4.5))
    data = [[r['t_conv'] for r in rows if r['scheme'] == s['scheme'] and
             r['uncertainty'] == s['uncertainty'] and r['converged']] or [np.nan]
            for s in summary]
    ax[0].boxplot(data, showfliers=True)
    ax[0].set_xticks(range(1, len(labels) + 1), labels, fontsize=8)
    ax[0].set_ylabel('t_conv [s]')
    ax[0].set_title('convergence time (converged runs)')
    ax[1].bar(range(len(labels)), [100 * s['convergence_rate'] for s in summary])
    ax[1].set_xticks(range(len(labels)), labels, fontsize=8)
    ax[1].set_ylabel('runs with phi <= phi_stop [%]')
    ax[1].set_ylim(0, 105)
    ax[1].set_title('convergence rate')
    fig.tight_layout()
    path = d / 'sweep.png'
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return [path]


def _cmd(args) -> int:
    from pbc_formation.core.config import load_config
    from pbc_formation.core.controllers import SCHEMES
    cfg = load_config(args.config)      # validates the file before any worker starts
    schemes = [s.strip() for s in args.schemes.split(',') if s.strip()]
    for s in schemes:
        if s not in SCHEMES:
            raise ConfigError('--schemes', args.schemes, ', '.join(SCHEMES))
    us = parse_floats('--uncertainties', args.uncertainties) if args.uncertainties \
        else [cfg.values['uncertainty']]
    seeds = parse_seeds(args.seeds)
    if args.jobs < 1 or (args.batch is not None and args.batch < 1):
        raise ConfigError('--jobs' if args.jobs < 1 else '--batch',
                          args.jobs if args.jobs < 1 else args.batch, 'an integer >= 1')
    tty = sys.stderr.isatty()

    def progress(done, total):
        if tty:
            width = 30
            k = int(width * done / total)
            print(f'\r[{"#" * k}{"." * (width - k)}] {done}/{total} runs', end='',
                  file=sys.stderr, flush=True)

    rows, wall = run_sweep(args.config, schemes, us, seeds, args.duration, args.jobs,
                           args.batch, progress)
    if tty:
        print(file=sys.stderr)
    summary = summarise(rows)
    if args.out:
        write_csv(rows, args.out)
    plots = write_plots(rows, summary, args.plots) if args.plots else []
    duration = args.duration or cfg.values['duration']
    if args.json:
        print(json.dumps({'summary': summary, 'runs': len(rows), 'wall_s': wall,
                          'runs_per_s': len(rows) / wall,
                          'real_time_factor': len(rows) * duration / wall,
                          'csv': args.out, 'plots': [str(p) for p in plots]}))
    else:
        print(summary_table(summary))
        print(f'{len(rows)} runs of {duration:g} s in {wall:.1f} s wall '
              f'({len(rows) / wall:.1f} runs/s, {len(rows) * duration / wall:.0f}x real time, '
              f'{args.jobs} job(s))')
        if args.out:
            print(f'rows written to {args.out}')
        for p in plots:
            print(f'plot written to {p}')
    return 0


def register(sub) -> None:
    """Add the ``sweep`` sub-command."""
    from pbc_formation.cli import _finite
    p = sub.add_parser('sweep', help='Monte-Carlo sweep over schemes, uncertainties, seeds')
    p.add_argument('--config', required=True, metavar='FILE',
                   help='ROS 2 parameter YAML file (e.g. config/thesis_sim.yaml)')
    p.add_argument('--schemes', default='apbvc,rpbsc', help='comma-separated schemes')
    p.add_argument('--uncertainties', metavar='U,U,...', help='default: the file\'s U')
    p.add_argument('--seeds', default='0-9', help="e.g. '0-99' or '1,5,7'")
    p.add_argument('--duration', type=_finite('--duration', 0.0, 86400.0, lo_open=True),
                   metavar='S', help='simulated time of every run [s] (default: the file\'s '
                   'duration)')
    p.add_argument('--jobs', type=int, default=os.cpu_count() or 1, metavar='J',
                   help='worker processes (default: CPU count)')
    p.add_argument('--batch', type=int, default=None, metavar='B',
                   help='scenarios advanced together per core call (default: as many as '
                   'give every worker one task, at most %d)' % MAX_AUTO_BATCH)
    p.add_argument('--out', metavar='results.csv', help='write one CSV row per run')
    p.add_argument('--plots', metavar='DIR',
                   help='write t_conv distributions and convergence rates (sweep.png) to DIR')
    p.add_argument('--json', action='store_true',
                   help='print one JSON object (summary, runs, wall time)')
    p.set_defaults(func=_cmd)
