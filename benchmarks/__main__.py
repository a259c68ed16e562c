"""Run every ``benchmarks/bench_*.py`` module's ``main()`` and print its table.

Usage: ``python -m benchmarks [NAME ...]`` from the repository root, where NAME is
``bench_foo`` or ``foo``; with no NAME every benchmark runs, in name order. Exit status is 1
if a benchmark raised (the others still run), 2 if a NAME matches no module, else 0.
"""

from collections.abc import Mapping, Sequence
import importlib
from pathlib import Path
import sys
import time
import traceback

PREFIX = 'bench_'


def discover() -> list[str]:
    """Return the benchmark module names beside this file, sorted."""
    here = Path(__file__).resolve().parent
    return sorted(p.stem for p in here.glob(PREFIX + '*.py'))


def _cell(value: object) -> str:
    if isinstance(value, float):
        return f'{value:.4g}'
    return str(value)


def format_table(result: object) -> str | None:
    """Render a benchmark's return value as text; None when there is nothing to print."""
    if result is None:
        return None
    if isinstance(result, str):
        return result
    rows = list(result)
    if not rows:
        return '(empty table)'
    if all(isinstance(row, Mapping) for row in rows):
        header: list[str] = []
        for row in rows:
            header.extend(str(k) for k in row if str(k) not in header)
        body = [[_cell(row.get(k, '')) for k in header] for row in rows]
    elif all(isinstance(row, Sequence) and not isinstance(row, str) for row in rows):
        header = [str(k) for k in rows[0]]
        body = [[_cell(v) for v in row] for row in rows[1:]]
    else:
        raise TypeError(f'cannot format a table from {type(result).__name__}')
    widths = [max([len(h)] + [len(r[i]) for r in body if i < len(r)])
              for i, h in enumerate(header)]
    lines = ['  '.join(h.ljust(w) for h, w in zip(header, widths)),
             '  '.join('-' * w for w in widths)]
    lines += ['  '.join(c.rjust(w) for c, w in zip(row, widths)) for row in body]
    return '\n'.join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    from pbc_formation.nodes.dds import apply_policy
    apply_policy()     # the node benchmarks: DDS on this host only unless the user opted in
    args = list(sys.argv[1:] if argv is None else argv)
    names = discover()
    if args:
        wanted = [a if a.startswith(PREFIX) else PREFIX + a for a in args]
        unknown = [w for w in wanted if w not in names]
        if unknown:
            print(f'unknown benchmark(s): {", ".join(unknown)}; have: {", ".join(names)}',
                  file=sys.stderr)
            return 2
        names = wanted
    if not names:
        print('no benchmarks')
        return 0
    failed = []
    for name in names:
        print(f'== {name}', flush=True)
        start = time.perf_counter()
        try:
            module = importlib.import_module(f'{__package__ or "benchmarks"}.{name}')
            table = format_table(module.main())
        except Exception:  # noqa: BLE001 - report and go on with the other benchmarks
            traceback.print_exc()
            failed.append(name)
            continue
        if table is not None:
            print(table)
        print(f'-- {name}: {time.perf_counter() - start:.1f} s', flush=True)
    if failed:
        print(f'failed: {", ".join(failed)}', file=sys.stderr)
        return 1
    return 0


if __name__ == '__main__':
    sys.exit(main())
