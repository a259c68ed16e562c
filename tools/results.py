"""The comparison with the thesis (docs/results.md), regenerated: ``make results``.

``python tools/results.py [--section experiment|simulation|both] [--seeds 0-9] [--jobs J]``

Runs every (scheme, uncertainty, seed) of a section through the batched sweep
(:func:`pbc_formation.sweep.run_sweep`) and prints markdown tables: per cell the thesis'
figure, ours (median and range over the seeds) and the ratio ours / thesis.

Experiment (thesis Sec. 5.2, ``config/thesis_experiment_lab.yaml``): the nominal schemes'
average formation error (``mean_error_m``: the last 10 s) and convergence (none in the
thesis), the adaptive and robust schemes' terminal error and t_conv, from the lab's marked
start poses with a placement error per seed (``initial_jitter``). Simulation (Sec. 5.1,
``config/thesis_sim.yaml``): convergence and t_conv (APBVC ~17 s, RPBSC ~15 s; the nominal
schemes keep a steady-state error). Low / high uncertainty: U = 0.3 and 0.7, the inner edges
of the thesis' bands (15-30 %, 70-85 %); on the lab model U applies to m, I and d
(``uncertainty_scope: parameters``), on the simulation to m, I and Theta = m d.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pbc_formation.sweep import parse_seeds, run_sweep  # noqa: E402

LOW, HIGH = 0.3, 0.7
LEVELS = {LOW: 'low', HIGH: 'high'}

# thesis Sec. 5.2: (scheme, level) -> (error metric, error [cm], convergence, t_conv [s])
EXPERIMENT = {
    ('pbvc', 'low'): ('mean', 3.58, False, None),
    ('pbvc', 'high'): ('mean', 4.60, False, None),
    ('apbvc', 'low'): ('terminal', 0.96, True, 8.0),
    ('apbvc', 'high'): ('terminal', 0.84, True, 8.0),
    ('pbsc', 'low'): ('mean', 3.44, False, None),
    ('pbsc', 'high'): ('mean', 4.75, False, None),
    ('rpbsc', 'low'): ('terminal', 0.89, True, 17.0),
    ('rpbsc', 'high'): ('terminal', 0.90, True, 17.0),
}
# thesis Sec. 5.1: (scheme, level) -> (convergence, t_conv [s])
SIMULATION = {
    ('pbvc', 'low'): (False, None), ('pbvc', 'high'): (False, None),
    ('apbvc', 'low'): (True, 17.0), ('apbvc', 'high'): (True, 17.0),
    ('pbsc', 'low'): (False, None), ('pbsc', 'high'): (False, None),
    ('rpbsc', 'low'): (True, 15.0), ('rpbsc', 'high'): (True, 15.0),
}
SCHEMES = ('pbvc', 'apbvc', 'pbsc', 'rpbsc')
CONFIGS = {'experiment': ROOT / 'config' / 'thesis_experiment_lab.yaml',
           'simulation': ROOT / 'config' / 'thesis_sim.yaml'}
DURATION = {'experiment': 40.0, 'simulation': 40.0}


def _stat(values, scale=1.0, fmt='.2f'):
    """'median [min, max]' of the finite values, '-' if none."""
    vals = np.array([v for v in values if v is not None], dtype=float) * scale
    vals = vals[np.isfinite(vals)]
    if not vals.size:
        return '-', None
    med = float(np.median(vals))
    return f'{med:{fmt}} [{vals.min():{fmt}}, {vals.max():{fmt}}]', med


def _ratio(ours, thesis):
    return '-' if ours is None or thesis is None else f'{ours / thesis:.2f}'


def cells(rows, scheme, u):
    """The rows of one (scheme, uncertainty) cell."""
    return [r for r in rows if r['scheme'] == scheme and r['uncertainty'] == u]


def experiment_table(rows) -> str:
    """Markdown: the eight (scheme, level) cells, each with its error and convergence."""
    out = ['| scheme | uncertainty | metric | thesis | ours: median [range] | ratio |',
           '|---|---|---|---|---|---|']
    for scheme in SCHEMES:
        for u, level in LEVELS.items():
            rs = cells(rows, scheme, u)
            kind, err, conv, t_conv = EXPERIMENT[(scheme, level)]
            key = 'mean_error_m' if kind == 'mean' else 'terminal_error_m'
            text, med = _stat([r[key] for r in rs], 100.0)
            label = 'average error [cm]' if kind == 'mean' else 'terminal error [cm]'
            out.append(f'| {scheme.upper()} | {level} (U = {u:g}) | {label} | {err:.2f} | '
                       f'{text} | {_ratio(med, err)} |')
            n_conv = sum(r['converged'] for r in rs)
            n_reach = sum(r['reached'] for r in rs)
            if conv:
                text, med = _stat([r['t_conv'] for r in rs if r['converged']])
                out.append(f'| {scheme.upper()} | {level} (U = {u:g}) | t_conv [s] '
                           f'(converged {n_conv}/{len(rs)}) | ~{t_conv:g} | {text} | '
                           f'{_ratio(med, t_conv)} |')
            else:
                out.append(f'| {scheme.upper()} | {level} (U = {u:g}) | converged runs | '
                           f'none | {n_conv}/{len(rs)} (reached {n_reach}) | - |')
    return '\n'.join(out)


def simulation_table(rows) -> str:
    """Markdown: convergence and t_conv of the eight cells of Sec. 5.1."""
    out = ['| scheme | uncertainty | thesis | converged | t_conv [s]: median [range] | '
           'ratio | terminal / average error [mm] |', '|---|---|---|---|---|---|---|']
    for scheme in SCHEMES:
        for u, level in LEVELS.items():
            rs = cells(rows, scheme, u)
            conv, t_conv = SIMULATION[(scheme, level)]
            n_conv = sum(r['converged'] for r in rs)
            text, med = _stat([r['t_conv'] for r in rs if r['converged']])
            err, _ = _stat([r['terminal_error_m'] for r in rs], 1e3, '.3f')
            mean, _ = _stat([r['mean_error_m'] for r in rs], 1e3, '.3f')
            thesis = f'converges, ~{t_conv:g} s' if conv else 'steady-state error'
            out.append(f'| {scheme.upper()} | {level} (U = {u:g}) | {thesis} | '
                       f'{n_conv}/{len(rs)} | {text} | {_ratio(med, t_conv)} | '
                       f'{err} / {mean} |')
    return '\n'.join(out)


# each lab disturbance of the experiment model switched off alone (overrides of the file),
# the start: the earlier model's poses drawn in the box instead of the marked ones, and the
# plant's wheel friction switched on
DISTURBANCES = [
    ('all (the lab model)', {}),
    ('no mocap noise', {'mocap.position_noise': 0.0, 'mocap.yaw_noise': 0.0}),
    ('velocities from the plant (no differentiation)', {'velocity.source': 'plant'}),
    ('no wheel torque limit', {'wheel_torque_limit': None}),
    ('RPBSC sliding: the literal sgn (not the equivalent control)', {'robust.sliding': 'sgn'}),
    ('the 3 m box start (poses drawn per seed, not the marked ones)',
     {'initial_x': None, 'initial_y': None, 'initial_yaw': None, 'initial_jitter': None}),
    # switched on: viscous wheel friction (chosen, not measured: a 51:1 gearbox behind a
    # motor of 1e-6 N m s/rad gives G^2 b_m = 2.6e-3 at the wheel)
    ('viscous wheel friction 2e-3 N m s/rad per wheel', {'wheel_friction': 0.002}),
]

# the radio link between the mocap and the controller switched on (the lab model otherwise):
# single runs of the one loop (simulate's path, B = 1), as the simulator node runs it in
# lock-step (core.loop.Loop.run: a late or dropped frame leaves the last command held)
PERIOD = 1 / 240
RADIO = [
    ('radio: 1 frame latency (4.2 ms)', {'latency_frames': 1}),
    ('radio: 2 frames latency (8.3 ms)', {'latency_frames': 2}),
    ('radio: 5 % of the frames dropped', {'drop_rate': 0.05}),
    ('radio: 20 % of the frames dropped', {'drop_rate': 0.2}),
    ('radio: jitter up to one period (4.2 ms)', {'jitter': PERIOD}),
    ('radio: all (2 frames, 20 % dropped, one period of jitter)',
     {'latency_frames': 2, 'drop_rate': 0.2, 'jitter': PERIOD}),
]


def run(section, seeds, jobs, config=None, overrides=None, levels=(LOW, HIGH)):
    """The sweep rows of one section."""
    rows, wall = run_sweep(config or CONFIGS[section], list(SCHEMES), list(levels), seeds,
                           DURATION[section], jobs, overrides=overrides)
    return rows, wall


def run_disturbance(overrides, seeds, jobs):
    """The experiment section with ``overrides`` (a None value removes the parameter: a
    temporary copy of the file without it)."""
    import tempfile
    import yaml
    drop = [k for k, v in overrides.items() if v is None]
    keep = {k: v for k, v in overrides.items() if v is not None}
    if not drop:
        return run('experiment', seeds, jobs, overrides=keep, levels=(HIGH,))
    doc = yaml.safe_load(CONFIGS['experiment'].read_text())
    params = doc['/**']['ros__parameters']
    for k in drop:
        params.pop(k)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / 'lab.yaml'
        path.write_text(yaml.safe_dump(doc))
        return run('experiment', seeds, jobs, config=path, overrides=keep, levels=(HIGH,))


def _link_run(scheme, seed, faults):
    from pbc_formation.core.config import load_config
    from pbc_formation.core.scenario import simulate_batch
    from pbc_formation.sweep import _rows
    cfg = load_config(CONFIGS['experiment'])
    with np.errstate(all='ignore'):
        res = simulate_batch(cfg, scheme, [HIGH], [seed], DURATION['experiment'],
                             record=False, **faults)
    return _rows(res, cfg.fleet.theta)[0]


def run_link(faults, seeds, jobs):
    """The experiment section at U = 0.7 with the radio link ``faults`` (keywords of
    :func:`~pbc_formation.core.scenario.simulate_batch`), one run per (scheme, seed)."""
    from concurrent.futures import ProcessPoolExecutor
    tasks = [(scheme, seed) for scheme in SCHEMES for seed in seeds]
    with ProcessPoolExecutor(max(1, jobs)) as pool:
        futs = [pool.submit(_link_run, scheme, seed, faults) for scheme, seed in tasks]
        return [f.result() for f in futs]


def disturbance_table(results) -> str:
    """Markdown: per disturbance variant and scheme (high uncertainty): converged runs,
    t_conv median, average (nominal) or terminal error median."""
    out = ['| variant | ' + ' | '.join(s.upper() for s in SCHEMES) + ' |',
           '|---|' + '---|' * len(SCHEMES)]
    for name, rows in results:
        cols = []
        for scheme in SCHEMES:
            rs = cells(rows, scheme, HIGH)
            nominal = scheme in ('pbvc', 'pbsc')
            key = 'mean_error_m' if nominal else 'terminal_error_m'
            err = _stat([r[key] for r in rs], 100.0)[1]
            tc = _stat([r['t_conv'] for r in rs if r['converged']])[1]
            conv = sum(r['converged'] for r in rs)
            cols.append(f"{conv}/{len(rs)} conv, {'-' if tc is None else f'{tc:.1f} s'}, "
                        f"{'avg' if nominal else 'term'} {err:.2f} cm")
        out.append(f'| {name} | ' + ' | '.join(cols) + ' |')
    return '\n'.join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--section', choices=('experiment', 'simulation', 'both', 'disturbances'),
                    default='both')
    ap.add_argument('--seeds', default='0-9')
    ap.add_argument('--jobs', type=int, default=2)
    ap.add_argument('--config', help='another configuration for the section')
    ap.add_argument('--only', default='',
                    help='disturbances: only the rows whose name contains this text')
    args = ap.parse_args(argv)
    seeds = parse_seeds(args.seeds)
    if args.section == 'disturbances':
        results = []
        for name, ov in (d for d in DISTURBANCES if args.only in d[0]):
            # None removes a value: the sweep's overrides only replace, so load it here
            rows, _ = run_disturbance(ov, seeds, args.jobs)
            results.append((name, rows))
        for name, faults in (d for d in RADIO if args.only in d[0]):
            results.append((name, run_link(faults, seeds, args.jobs)))
        print(f'### disturbances (U = {HIGH:g}, seeds {args.seeds})\n')
        print(disturbance_table(results))
        return 0
    sections = ('experiment', 'simulation') if args.section == 'both' else (args.section,)
    for section in sections:
        rows, wall = run(section, seeds, args.jobs, args.config)
        path = Path(args.config or CONFIGS[section])
        name = path.relative_to(ROOT) if path.is_relative_to(ROOT) else path
        print(f'### {section} ({name}, seeds {args.seeds}, {DURATION[section]:g} s; '
              f'{len(rows)} runs in {wall:.0f} s)\n')
        print(experiment_table(rows) if section == 'experiment' else simulation_table(rows))
        print()
    return 0


if __name__ == '__main__':
    sys.exit(main())
