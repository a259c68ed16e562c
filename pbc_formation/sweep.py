"""``pbc-formation sweep``: Monte-Carlo runs over schemes, uncertainties and seeds, in batches
of :func:`pbc_formation.core.scenario.simulate_batch` on worker processes or a Dask cluster,
streamed to a CSV that ``--resume`` completes (docs/sweeps.md).
"""

from __future__ import annotations

import csv
import functools
import hashlib
import io
import json
import os
import re
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np

from pbc_formation import PbcError
from pbc_formation.core.config import Config, load_config
from pbc_formation.core.controllers import SCHEMES
from pbc_formation.core.errors import ConfigError
from pbc_formation.core.scenario import simulate_batch, simulate_velocity_batch
from pbc_formation.core.textfmt import number, Progress

__all__ = ['ROW_FIELDS', 'parse_seeds', 'parse_floats', 'auto_batch', 'run_sweep', 'summarise',
           'plan_batches', 'connect', 'RowSink', 'read_csv_rows', 'command', 'ClusterError']


class ClusterError(PbcError):
    """The Dask cluster failed a batch (a worker killed too often, the scheduler gone)."""


ROW_FIELDS = ('scheme', 'uncertainty', 'seed', 'reached', 'converged', 't_conv',
              'terminal_error_m', 'mean_error_m', 'switches', 'energy_residual_rel',
              'max_leak_rel', 'theta_hat_error_rel', 'diverged', 't_diverged',
              'peak_wheel_torque_nm')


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
    for s in result.summaries:
        e = s['energy']
        v0 = e['V0'] if e['V0'] > 0 else float('nan')
        th_hat = np.asarray(s['theta_hat_final'])
        row = dict(s, terminal_error_m=s['formation_error_m'],
                   energy_residual_rel=e['residual'] / v0, max_leak_rel=e['max_leak'] / v0,
                   theta_hat_error_rel=float(np.max(np.abs(th_hat / theta_true - 1.0))),
                   peak_wheel_torque_nm=s.get('peak_wheel_torque'))
        rows.append({k: row[k] for k in ROW_FIELDS})
    return rows


def _run_chunk(values: dict, overrides: dict, scheme: str, pairs: list, duration):
    """One batch: the rows of ``pairs`` [(U, seed), ...] of ``scheme``, and its wall time.

    ``values``: a loaded :class:`~pbc_formation.core.config.Config`'s values (the file is
    read once, by the caller: a cluster's workers need not see it); ``overrides`` are
    validated like the file's values."""
    cfg = Config(dict(values))
    if overrides:
        cfg = cfg.with_overrides(**overrides)
    us = [p[0] for p in pairs]
    seeds = [p[1] for p in pairs]
    # driver.output: velocity -> the velocity-controlled base chain (issue 7)
    run = simulate_velocity_batch if cfg.values['driver.output'] == 'velocity' else \
        simulate_batch
    with np.errstate(all='ignore'):     # a diverged run says so in its row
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


def plan_batches(schemes, uncertainties, seeds, batch) -> list:
    """The sweep's batches [(scheme, [(U, seed), ...]), ...], in a fixed order: a batch's
    numbers depend on its members (the core advances them together), so local processes, a
    cluster and a resumed sweep all run these same batches."""
    pairs = [(float(u), int(s)) for u in uncertainties for s in seeds]
    return [(scheme, pairs[k:k + batch]) for scheme in schemes
            for k in range(0, len(pairs), batch)]


def row_key(row) -> tuple:
    """(scheme, U, seed): what identifies a run."""
    return row['scheme'], float(row['uncertainty']), int(row['seed'])


_ADDRESS = re.compile(r'(tcp|tls)://[A-Za-z0-9_.\-]+:[0-9]{1,5}|(tcp|tls)://\[[0-9A-Fa-f:]+\]'
                      r':[0-9]{1,5}')


def connect(address: str, timeout: float = 10.0):
    """A :class:`distributed.Client` of the Dask scheduler at ``address`` (tcp://HOST:PORT);
    ConfigError (``--scheduler``) if the address is malformed or nothing answers within
    ``timeout`` seconds."""
    if not isinstance(address, str) or not _ADDRESS.fullmatch(address) or \
            not 0 < int(address.rsplit(':', 1)[1]) < 65536:
        raise ConfigError('--scheduler', address, 'a Dask scheduler address tcp://HOST:PORT')
    import logging
    from distributed import Client
    # the client logs its failed attempts; the one line below says it
    logging.getLogger('distributed').setLevel(logging.CRITICAL)
    try:
        return Client(address, timeout=f'{timeout}s', set_as_default=False)
    except (OSError, TimeoutError, ValueError):
        raise ConfigError('--scheduler', address, f'a Dask scheduler answering within '
                          f'{timeout:g} s (start one: dask scheduler --host 127.0.0.1)') \
            from None


def cluster_threads(client) -> int:
    """Worker threads of the cluster (its parallelism, for :func:`auto_batch`)."""
    return max(1, sum(client.nthreads().values()))


def _execute(tasks, values, overrides, duration, jobs, client):
    """Yield (task index, rows) as each batch completes: inline (jobs 1), on a process
    pool, or on the Dask cluster of ``client``."""
    if client is None and jobs <= 1:
        for i, (scheme, pairs) in enumerate(tasks):
            yield i, _run_chunk(values, overrides, scheme, pairs, duration)[0]
        return
    if client is None:
        pool = ProcessPoolExecutor(max_workers=jobs)
        submit, completed, lost = pool.submit, as_completed, ()
    else:
        import asyncio
        import concurrent.futures

        from distributed import as_completed as dask_completed
        from distributed.comm import CommClosedError
        from distributed.scheduler import KilledWorker
        # what the cluster raises when it cannot run a batch (its workers died too often,
        # the scheduler or the connection to it went away), not errors of the batch itself
        lost = (KilledWorker, CommClosedError, asyncio.CancelledError,
                concurrent.futures.CancelledError, TimeoutError, OSError)
        submit = functools.partial(client.submit, pure=False)
        completed = functools.partial(dask_completed, loop=client.loop)
    futs = {}
    try:
        for i, (scheme, pairs) in enumerate(tasks):
            futs[submit(_run_chunk, values, overrides, scheme, pairs, duration)] = i
        for fut in completed(list(futs)):
            try:
                rows = fut.result()[0]
            except lost as exc:
                text = ' '.join(str(exc).split())[:200]
                raise ClusterError(f'--scheduler {client.scheduler.address}: the cluster '
                                   f'failed a batch ({type(exc).__name__}: {text})') from None
            yield futs[fut], rows
    finally:
        if client is None:
            # on an interrupt: drop the batches not started, wait only for the running ones
            pool.shutdown(wait=True, cancel_futures=True)
        else:
            try:
                client.cancel(list(futs))
            except Exception:       # noqa: B902 - the scheduler may be gone already
                pass


def run_sweep(config, schemes, uncertainties, seeds, duration=None, jobs=1, batch=None,
              progress=None, overrides=None, client=None, sink=None, done=None) -> tuple:
    """Run every (scheme, U, seed); return (rows sorted by scheme, U, seed; wall seconds).

    ``config``: a parameter file or a loaded Config. ``batch``: scenarios per core call
    (None: :func:`auto_batch` for ``jobs``, or for the cluster's threads with ``client``, a
    :func:`connect` client). ``sink(rows)`` receives each batch's rows as it completes;
    ``done``: rows already computed (a resumed sweep): the batches all of whose runs are
    among them are not run again, and they are part of the result."""
    values = (config if isinstance(config, Config) else load_config(config)).values
    overrides = dict(overrides or {})
    n_pairs = len(uncertainties) * len(seeds)
    if batch is None:
        batch = auto_batch(n_pairs, len(schemes),
                           cluster_threads(client) if client is not None else jobs)
    tasks = plan_batches(schemes, uncertainties, seeds, batch)
    have = {row_key(r): r for r in (done or [])}
    rows = []
    todo = []
    for scheme, pairs in tasks:
        kept = [have.get((scheme, u, s)) for u, s in pairs]
        if all(r is not None for r in kept):
            rows.extend(kept)
        else:
            todo.append((scheme, pairs))
    total = sum(len(p) for _, p in tasks)
    wall0 = time.perf_counter()
    if progress and rows:
        progress(len(rows), total)
    batches = _execute(todo, values, overrides, duration, jobs, client)
    try:
        for _, r in batches:
            if sink is not None:
                sink(r)
            rows.extend(r)
            if progress:
                progress(len(rows), total)
    finally:
        batches.close()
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


def _csv_text(rows, header: bool) -> str:
    buf = io.StringIO()
    wr = csv.DictWriter(buf, fieldnames=ROW_FIELDS)
    if header:
        wr.writeheader()
    for r in rows:
        wr.writerow({k: ('' if r[k] is None else r[k]) for k in ROW_FIELDS})
    return buf.getvalue()


def write_csv(rows, path) -> None:
    """One row per run, columns :data:`ROW_FIELDS`; empty cells for None. Written to a
    temporary file first, then renamed over ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + '.tmp')
    with tmp.open('w', newline='') as fh:
        fh.write(_csv_text(rows, True))
    os.replace(tmp, path)


class RowSink:
    """Appends each batch's rows to a CSV as they arrive: one write and flush per batch,
    so an interrupted sweep leaves whole rows (a cut last line is dropped on resume)."""

    def __init__(self, path, fresh: bool = True):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if fresh or not self.path.exists():
            self.path.write_text(_csv_text([], True), newline='')
        self.fh = self.path.open('a', newline='')

    def __call__(self, rows) -> None:
        self.fh.write(_csv_text(rows, False))
        self.fh.flush()

    def close(self) -> None:
        self.fh.close()


def _cell(text: str):
    # the inverse of the CSV writer's str(): '' None, booleans, integers, floats, text
    if text == '':
        return None
    if text in ('True', 'False'):
        return text == 'True'
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    return text


def read_csv_rows(path) -> list:
    """The rows of a sweep CSV (typed as the sweep wrote them); a last line without its line
    end (cut by an interrupt) is left out."""
    path = Path(path)
    try:
        with path.open(newline='') as fh:
            text = fh.read()
    except (OSError, UnicodeDecodeError):
        raise ConfigError('--resume', str(path), 'a readable sweep CSV') from None
    if text and not text.endswith('\n'):
        text = text[:text.rfind('\n') + 1]
    reader = csv.DictReader(io.StringIO(text, newline=''))
    if tuple(reader.fieldnames or ()) != ROW_FIELDS:
        raise ConfigError('--resume', str(path), 'a CSV of this sweep version (columns '
                          + ', '.join(ROW_FIELDS) + ')')
    try:
        return [{k: _cell(v) for k, v in r.items()} for r in reader
                if None not in r and None not in r.values()]
    except csv.Error:
        raise ConfigError('--resume', str(path), 'a sweep CSV') from None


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
    ax[0].set(ylabel='t_conv [s]', title='convergence time (converged runs)')
    ax[1].bar(range(len(labels)), [100 * s['convergence_rate'] for s in summary])
    ax[1].set_xticks(range(len(labels)), labels, fontsize=8)
    ax[1].set(ylabel='runs with phi <= phi_stop [%]', ylim=(0, 105), title='convergence rate')
    fig.tight_layout()
    path = d / 'sweep.png'
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return [path]


def _definition(cfg, schemes, us, seeds, duration, batch) -> dict:
    digest = hashlib.sha256(json.dumps(cfg.values, sort_keys=True, default=str).encode())
    return {'config_sha256': digest.hexdigest(), 'schemes': list(schemes),
            'uncertainties': [float(u) for u in us], 'seeds': list(seeds),
            'duration': duration, 'batch': batch}


def _resume_state(out, definition, batch_given):
    """(batch, rows already written) of the sweep ``out`` to resume; ConfigError if it is
    not the same sweep."""
    meta = Path(str(out) + '.sweep.json')
    if not meta.is_file():
        raise ConfigError('--resume', str(out), f'a sweep output with its {meta.name}')
    try:
        old = json.loads(meta.read_text())
    except (OSError, ValueError):
        raise ConfigError('--resume', str(meta), 'the JSON this sweep wrote') from None
    for key, val in definition.items():
        if key == 'batch' and not batch_given:
            continue
        if not isinstance(old, dict) or old.get(key) != val:
            shown = 'the config file\'s values' if key == 'config_sha256' else key
            raise ConfigError('--resume', str(out), f'the same sweep as before ({shown} '
                              'differs)')
    return old['batch'], read_csv_rows(out)


def command(args) -> int:
    """``pbc-formation sweep`` (parser in :mod:`pbc_formation.cli`); the exit status."""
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
    if args.resume and not args.out:
        raise ConfigError('--resume', True, 'with --out (the CSV to resume)')
    client = connect(args.scheduler, args.connect_timeout) if args.scheduler else None
    sink = None
    try:
        batch = args.batch or auto_batch(len(us) * len(seeds), len(schemes),
                                         cluster_threads(client) if client else args.jobs)
        definition = _definition(cfg, schemes, us, seeds, args.duration, batch)
        done = []
        if args.out:
            if args.resume and Path(args.out).exists():
                batch, done = _resume_state(args.out, definition, args.batch is not None)
                definition['batch'] = batch
            sink = RowSink(args.out, fresh=not done)
            Path(args.out + '.sweep.json').write_text(json.dumps(definition) + '\n')
        return _sweep_and_report(args, cfg, schemes, us, seeds, batch, client, sink, done)
    except KeyboardInterrupt:
        if args.out:
            print(f'pbc-formation: interrupted; rows so far in {args.out} (rerun with '
                  '--resume to finish)', file=sys.stderr)
        return 130
    except ClusterError as exc:
        kept = (f'rows so far in {args.out} (rerun with --resume to finish)' if args.out
                else 'no rows kept (--out keeps them for --resume)')
        raise ClusterError(f'{exc}; {kept}') from None
    finally:
        if sink is not None:
            sink.close()
        if client is not None:
            client.close()


def _sweep_and_report(args, cfg, schemes, us, seeds, batch, client, sink, done) -> int:
    line = Progress(enabled=False if args.json else None)
    t0 = time.perf_counter()
    fresh = []

    def take(rows):     # the rows run now (not taken from a resumed file)
        fresh.extend(rows)
        if sink is not None:
            sink(rows)

    def progress(n, total):
        if line.due():
            width = 30
            k = int(width * n / total)
            rate = len(fresh) / max(time.perf_counter() - t0, 1e-9)
            line.show(f'[{"#" * k}{"." * (width - k)}] {n}/{total} runs  {rate:.1f} runs/s')

    try:
        rows, wall = run_sweep(cfg, schemes, us, seeds, args.duration, args.jobs, batch,
                               progress, client=client, sink=take, done=done)
    finally:
        line.close()
    summary = summarise(rows)
    if args.out:
        sink.close()
        write_csv(rows, args.out)
    plots = write_plots(rows, summary, args.plots) if args.plots else []
    duration = args.duration or cfg.values['duration']
    ran = len(fresh)
    wall = max(wall, 1e-9)
    where = f'Dask cluster {args.scheduler}' if client else f'{args.jobs} job(s)'
    if args.json:
        print(json.dumps({'summary': summary, 'runs': len(rows), 'ran': ran, 'wall_s': wall,
                          'runs_per_s': ran / wall,
                          'real_time_factor': ran * duration / wall, 'batch': batch,
                          'scheduler': args.scheduler,
                          'csv': args.out, 'plots': [str(p) for p in plots]}))
    else:
        print(summary_table(summary))
        resumed = f', {len(rows) - ran} from the file' if len(rows) > ran else ''
        print(f'{ran} runs of {duration:g} s in {wall:.1f} s wall '
              f'({ran / wall:.1f} runs/s, {ran * duration / wall:.0f}x real time, '
              f'{where}, batches of {batch}{resumed})')
        if args.out:
            print(f'rows written to {args.out}')
        for p in plots:
            print(f'plot written to {p}')
    return 0
