"""``pbc-formation`` sub-commands on bag files: ``analyze`` and ``bag recover`` (their parsers
are in :mod:`pbc_formation.cli`; ``record`` and ``replay`` are nodes).

Each handler returns the exit status; bad input raises :class:`BagError` (one line, exit 2).
"""

from __future__ import annotations

import json
from pathlib import Path
import sys
import time

from pbc_formation.bag.analysis import analyze_bag, BagRun, summary_table, summary_text
from pbc_formation.bag.recover import recover_bag
from pbc_formation.core.textfmt import Progress

__all__ = ['analyze', 'recover']


def analyze(args) -> int:
    """``pbc-formation analyze``: the summaries (and plots) of the bags."""
    runs, summaries = [], []
    t0 = time.monotonic()

    def text():
        i = min(len(runs) + 1, len(args.bags))
        return (f'analyze: bag {i}/{len(args.bags)} ({Path(args.bags[i - 1]).name}), '
                f'{time.monotonic() - t0:.1f} s')
    with Progress(enabled=False if args.json else None).ticking(text):
        for bag in args.bags:
            run = BagRun(bag, args.max_decompressed)
            runs.append(run)
            summaries.append(analyze_bag(bag, run))
    plots, incomplete = [], []
    if args.plots:
        from pbc_formation.bag.plots import missing_panels, plot_compare, plot_run
        out = Path(args.plots)
        traces = [run.trace() for run in runs]   # every bag first: no half-written set
        names = _unique_names(runs)
        for trace, name, summary in zip(traces, names, summaries):
            path = plot_run(trace, out / f'{name}.png')
            summary['plot'] = str(path)
            missing = missing_panels(trace)
            summary['plot_missing'] = missing
            if missing:
                incomplete.append(f'{path} (no {", ".join(missing)})')
            plots.append(path)
        if len(traces) > 1:
            plots.append(plot_compare(traces, out / 'compare.png'))
    if args.json:
        print(json.dumps(summaries[0] if len(summaries) == 1 else summaries))
    else:
        for s in summaries:
            print(summary_text(s))
            print()
        if len(summaries) > 1:
            print(summary_table(summaries))
        for path in plots:
            print(f'plot written to {path}')
    for item in incomplete:
        print(f'pbc-formation: warning: incomplete plot {item}', file=sys.stderr)
    return 0


def _unique_names(runs) -> list[str]:
    names, seen = [], {}
    for run in runs:
        name = run.path.name or 'bag'
        if name.endswith('.mcap'):
            name = name[:-5]
        seen[name] = seen.get(name, 0) + 1
        names.append(name if seen[name] == 1 else f'{name}_{seen[name]}')
    return names


def recover(args) -> int:
    """``pbc-formation bag recover``: a readable bag from a truncated or damaged one."""
    report = recover_bag(args.bag, args.output, args.max_decompressed)
    total = sum(report.counts.values())
    span = ((report.end_ns - report.start_ns) / 1e9) if total else 0.0
    damage = report.damage
    if args.json:
        print(json.dumps({'output': str(report.output), 'counts': report.counts,
                          'messages': total, 'messages_in_summary': report.expected,
                          'seconds': span,
                          'bytes_kept': report.bytes_scanned,
                          'bytes_total': report.bytes_total,
                          'was_complete': report.complete,
                          'damage': [{'offset': d.offset, 'reason': d.reason,
                                      'bytes_skipped': d.skipped} for d in damage]}))
    else:
        of = f' of {report.expected}' if report.expected is not None else ''
        skipped = ''
        if damage:
            where = '; '.join(str(d) for d in damage[:3])
            more = f'; {len(damage) - 3} more' if len(damage) > 3 else ''
            skipped = (f'; skipped {len(damage)} damaged region(s) '
                       f'({sum(d.skipped for d in damage)} bytes: {where}{more})')
        tail = ('the data section was complete' if report.complete else
                f'{report.bytes_total - report.bytes_scanned} bytes after the last complete '
                'record dropped')
        print(f'recovered {total}{of} messages on {len(report.counts)} topics ({span:.3f} s) '
              f'into {report.output}{skipped}; {tail}')
    return 0
