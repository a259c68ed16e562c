"""``make bench`` of this checkout side by side with another commit's, in one run.

Usage (from the repository root)::

    python -m benchmarks.against REF [NAME ...] [--rounds K]

REF is any git commit (e.g. the main before a change). Its tree is exported with
``git archive`` into a temporary folder, its C plant kernel built there in place, and then,
``K`` times (default 2), each NAME (default: every benchmark of this checkout that REF has
too) runs once in REF's tree and once in this one, alternately, each as
``python -m benchmarks NAME`` in a process of its own with ``PYTHONPATH`` set to its tree:
both see the same machine load, and each tree runs its own benchmark code against its own
package (the figures are those of each release's ``make bench``). The tables are printed
labelled ``[REF]`` and ``[HEAD]``; the ratios are read from them.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
import subprocess
import sys
import tempfile

from benchmarks.__main__ import PREFIX, discover
from pbc_formation.nodes import dds

ROOT = Path(__file__).resolve().parents[1]


def export(ref: str, directory: Path) -> Path:
    """REF's tree in ``directory`` with its C extension built in place."""
    archive = subprocess.run(['git', '-C', str(ROOT), 'archive', '--format=tar', ref],
                             check=True, capture_output=True).stdout
    subprocess.run(['tar', '-x', '-C', str(directory)], input=archive, check=True)
    subprocess.run([sys.executable, 'setup.py', '-q', 'build_ext', '--inplace'],
                   cwd=directory, check=True, capture_output=True)
    return directory


def run_in(tree: Path, name: str) -> str:
    # both trees on this checkout's host-only DDS (an older tree's benchmarks used Fast DDS's
    # built-in transports: its node figures would measure another transport set-up)
    env = dict(os.environ, PYTHONPATH=str(tree))
    for variable, value in dds.policy(os.environ).items():
        if value is None:
            env.pop(variable, None)
        else:
            env[variable] = value
    out = subprocess.run([sys.executable, '-m', 'benchmarks', name], cwd=tree, env=env,
                         capture_output=True, text=True)
    text = out.stdout.strip()
    if out.returncode:
        text += f'\n(exit {out.returncode}) ' + out.stderr.strip()[-2000:]
    return text


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog='python -m benchmarks.against',
                                     description=__doc__.split('\n\n')[0])
    parser.add_argument('ref', help='the commit to compare with (e.g. main~10)')
    parser.add_argument('names', nargs='*', help='benchmarks (default: those both have)')
    parser.add_argument('--rounds', type=int, default=2, help='alternating rounds (default 2)')
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix='pbc-bench-ref-') as tmp:
        ref_tree = export(args.ref, Path(tmp))
        theirs = {p.stem for p in (ref_tree / 'benchmarks').glob(PREFIX + '*.py')}
        names = [n if n.startswith(PREFIX) else PREFIX + n for n in args.names]
        names = names or [n for n in discover() if n in theirs]
        for round_ in range(1, args.rounds + 1):
            for name in names:
                for label, tree in ((args.ref, ref_tree), ('HEAD', ROOT)):
                    print(f'== round {round_}, {name} [{label}]', flush=True)
                    print(run_in(tree, name), flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
