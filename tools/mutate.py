"""Mutation check of the core: every mutation of the laws must make the core tests fail.

``python tools/mutate.py [--list] [--only NAME[,NAME...]] [--markdown]`` (``make mutate``).

Each entry of :data:`MUTATIONS` replaces one exact piece of code in one file of
``pbc_formation/core`` (the pattern must occur exactly once there). For each mutation the
package, the tests and the configs are copied to a temporary directory, the mutation is
applied to the copy (the working files are never edited), and the core tests
(``test/test_core_*.py`` but the benchmark) run against the copy (``PYTHONPATH`` first, so the
copy shadows the editable install; checked before the first run). A mutation is caught when
pytest reports a failure (a run that times out is not caught). The table printed at the end
names the first failing test. The unmutated copy must pass first
(``--no-baseline`` skips that run).

Both implementations of a law are mutated where there are two (the vector controllers and the
scalar fast path of ``controllers/scalar.py``; the loop's array audit and its float fast
path): a mutation of one copy must be caught too. The plant's numpy reference
(``reduced_rhs``, which ``rk4_step`` and so ``integrate_hold_numpy`` use) is mutated; the C
kernel is tested equal to it.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CORE = 'pbc_formation/core/'


@dataclass(frozen=True)
class Mutation:
    """Replace ``pattern`` (found exactly once in ``path``) by ``replacement``."""

    name: str
    path: str
    pattern: str
    replacement: str


def _m(name, path, pattern, replacement):
    return Mutation(name, CORE + path, pattern, replacement)


MUTATIONS = [
    _m('adaptation sign (vector)', 'controllers/time_varying.py',
       'st.theta_hat + gn.gamma * dt * w * w * v', 'st.theta_hat - gn.gamma * dt * w * w * v'),
    _m('adaptation sign (scalar)', 'controllers/scalar.py',
       '[q + gd * wi * wi * vi for', '[q - gd * wi * wi * vi for'),
    _m('COM-offset term, plant', 'dynamics.py',
       'out[..., V, :] = (u_s + theta * w * w) / mass',
       'out[..., V, :] = (u_s - theta * w * w) / mass'),
    _m('COM-offset feedforward (vector)', 'controllers/time_varying.py',
       'u_s = -st.theta_hat * w * w - gn.b_s * v - g\n',
       'u_s = st.theta_hat * w * w - gn.b_s * v - g\n'),
    _m('COM-offset feedforward (scalar)', 'controllers/scalar.py',
       '\n        u_s = [-q * wi * wi - b_s * vi - gi for',
       '\n        u_s = [q * wi * wi - b_s * vi - gi for'),
    _m('cos/sin swapped in the gradient (vector)', 'formation.py',
       'return k_s * (c * ex + s * ey)', 'return k_s * (s * ex + c * ey)'),
    _m('cos/sin swapped in the gradient (scalar)', 'controllers/scalar.py',
       'g = [k_s * (cos(t) * a + sin(t) * b)', 'g = [k_s * (sin(t) * a + cos(t) * b)'),
    _m('dissipation integrand v^2 -> |v|', 'dynamics.py',
       'out[..., Z, :] = v * v', 'out[..., Z, :] = np.abs(v)'),
    _m('dissipation integral halved (ledger)', 'energy.py',
       'self.dissipated + b_s * dz_sum', 'self.dissipated + 0.5 * b_s * dz_sum'),
    _m('dissipation integral halved (float audit)', 'loop.py',
       'dis = led.dissipated[0] + self.b_s * dz',
       'dis = led.dissipated[0] + 0.5 * self.b_s * dz'),
    _m('sliding gain eta / 10 (vector)', 'controllers/switching.py',
       'force = gn.eta * wn', 'force = 0.1 * gn.eta * wn'),
    _m('sliding gain eta / 10 (scalar)', 'controllers/scalar.py',
       'force = [eta * a for a in wn]', 'force = [0.1 * eta * a for a in wn]'),
    _m('wheel map u_r / c -> u_r c', 'drive.py',
       'tau_r = 0.5 * wheel_radius * (u_s + u_r / half_track)',
       'tau_r = 0.5 * wheel_radius * (u_s + u_r * half_track)'),
    _m('Laplacian diagonal entry', 'formation.py',
       'lap[i, i] += 1.0', 'lap[i, i] += 1.5'),
    _m('supervisor delta_m x100 (vector)', 'controllers/switching.py',
       '(self._dist(ex, ey, sigma) <= gn.delta_m)',
       '(self._dist(ex, ey, sigma) <= 100.0 * gn.delta_m)'),
    _m('supervisor delta_m x100 (scalar)', 'controllers/scalar.py',
       'dist <= gn.delta_m:', 'dist <= 100.0 * gn.delta_m:'),
    _m('supervisor eps_v ignored (vector)', 'controllers/switching.py',
       '(speed <= gn.eps_v)', '(speed >= 0.0)'),
    _m('supervisor dwell ignored (vector)', 'controllers/switching.py',
       '(t - st.t_last_switch >= gn.min_dwell)', '(t - st.t_last_switch >= 0.0)'),
    _m('supervisor dwell x100 (scalar)', 'controllers/scalar.py',
       '>= gn.min_dwell', '>= 100.0 * gn.min_dwell'),
    _m('practical stop phi_stop x100', 'controllers/base.py',
       '(phi <= gn.phi_stop) & (speed <= gn.stop_speed)',
       '(phi <= 100.0 * gn.phi_stop) & (speed <= gn.stop_speed)'),
    _m('r-side sliding sign (vector)', 'controllers/switching.py',
       'return -gn.rho * y / np.maximum(norm, gn.eps_r)',
       'return gn.rho * y / np.maximum(norm, gn.eps_r)'),
    _m('r-side sliding sign (scalar)', 'controllers/scalar.py',
       'rho = -gn.rho', 'rho = gn.rho'),
    _m('decoupling term dropped (vector)', 'controllers/switching.py',
       'u_r = (v * w) * (st.theta_hat + self._sliding_r(v, w)) - gn.k_d * w ',
       'u_r = 0.0 * (v * w) * (st.theta_hat + self._sliding_r(v, w)) - gn.k_d * w '),
    _m('decoupling term dropped (scalar PBSC)', 'controllers/scalar.py',
       'cross = [(vi * wi) * q for', 'cross = [0.0 * (vi * wi) * q for'),
    _m('wheel friction sign', 'dynamics.py',
       'return -b_w * f_s, -b_w * f_r', 'return b_w * f_s, b_w * f_r'),
    _m('wheel friction work left out of the audit', 'energy.py',
       'self.residual = self.residual + self.friction', 'self.residual = self.residual'),
]

# the core tests, the benchmark left out (timing, not behaviour)
TEST_GLOB = 'test_core_*.py'
EXCLUDE = ('test_core_bench.py',)
DESELECT = ()


# run first (pytest -x stops at the first failure): the files that pin the laws and run in
# seconds; the closed-loop tables last
FIRST = ('test_core_supervisor.py', 'test_core_controllers.py', 'test_core_formation.py',
         'test_core_dynamics.py', 'test_core_friction.py', 'test_core_plant_kernel.py',
         'test_core_scalar.py')
LAST = ('test_core_thesis.py', 'test_core_experiment.py')


def core_tests(root: Path = ROOT) -> list:
    """Relative paths of the core test files, the fast law tests first."""
    names = sorted(p.name for p in (root / 'test').glob(TEST_GLOB) if p.name not in EXCLUDE)

    def rank(name):
        if name in FIRST:
            return (0, FIRST.index(name))
        return (2, LAST.index(name)) if name in LAST else (1, name)
    return [f'test/{n}' for n in sorted(names, key=rank)]


def apply(text: str, mut: Mutation) -> str:
    """``text`` with ``mut`` applied; ValueError unless the pattern occurs exactly once."""
    count = text.count(mut.pattern)
    if count != 1:
        raise ValueError(f'{mut.name}: pattern found {count} times in {mut.path}')
    return text.replace(mut.pattern, mut.replacement)


def _copy_tree(dst: Path) -> None:
    ignore = shutil.ignore_patterns('__pycache__', '*.pyc', '.pytest_cache')
    for name in ('pbc_formation', 'test', 'config'):
        shutil.copytree(ROOT / name, dst / name, ignore=ignore)
    for name in ('pytest.ini', 'setup.cfg'):
        if (ROOT / name).exists():
            shutil.copy2(ROOT / name, dst / name)


def _env(copy: Path) -> dict:
    env = dict(os.environ)
    env['PYTHONPATH'] = str(copy) + os.pathsep + env.get('PYTHONPATH', '')
    env['PYTHONDONTWRITEBYTECODE'] = '1'
    return env


def _check_shadowing(copy: Path) -> None:
    code = 'import pbc_formation; print(pbc_formation.__file__)'
    out = subprocess.run([sys.executable, '-c', code], cwd=copy, env=_env(copy),
                         capture_output=True, text=True, check=True)
    where = Path(out.stdout.strip()).resolve()
    if copy.resolve() not in where.parents:
        raise SystemExit(f'mutate: the copy does not shadow the installed package ({where})')


def run_tests(mut: Mutation | None, timeout: float) -> dict:
    """Copy, mutate (None: no mutation), run the core tests; the outcome as a dict."""
    with tempfile.TemporaryDirectory(prefix='pbc-mutate-') as tmp:
        copy = Path(tmp)
        _copy_tree(copy)
        if mut is not None:
            target = copy / mut.path
            target.write_text(apply(target.read_text(), mut))
        _check_shadowing(copy)
        t0 = time.perf_counter()
        cmd = [sys.executable, '-m', 'pytest', '-x', '-q', '-p', 'no:cacheprovider',
               '--no-header', '-rf'] + [f'--deselect={d}' for d in DESELECT] + core_tests(copy)
        try:
            proc = subprocess.run(cmd, cwd=copy, env=_env(copy), capture_output=True,
                                  text=True, timeout=timeout)
            rc, out = proc.returncode, proc.stdout + proc.stderr
        except subprocess.TimeoutExpired:
            rc, out = -1, ''
        wall = time.perf_counter() - t0
    failed = [ln.split(' ', 1)[1].split(' - ')[0] for ln in out.splitlines()
              if ln.startswith('FAILED ') or ln.startswith('ERROR ')]
    return {'rc': rc, 'wall_s': wall, 'first_failure': failed[0] if failed else
            ('timeout' if rc == -1 else ''), 'caught': rc > 0}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--list', action='store_true', help='check and list the mutations only')
    ap.add_argument('--only', help='comma-separated mutation names (substrings)')
    ap.add_argument('--no-baseline', action='store_true')
    ap.add_argument('--timeout', type=float, default=900.0, help='per run [s]')
    ap.add_argument('--jobs', type=int, default=1, help='mutations run at once')
    args = ap.parse_args(argv)
    muts = MUTATIONS
    if args.only:
        keys = [k.strip() for k in args.only.split(',') if k.strip()]
        muts = [m for m in MUTATIONS if any(k in m.name for k in keys)]
    for m in muts:
        apply((ROOT / m.path).read_text(), m)     # each pattern exactly once
    if args.list:
        for m in muts:
            print(f'{m.name}: {m.path}: {m.pattern.strip()!r} -> {m.replacement.strip()!r}')
        return 0
    if not args.no_baseline:
        base = run_tests(None, args.timeout)
        print(f'baseline (no mutation): rc {base["rc"]}, {base["wall_s"]:.0f} s', flush=True)
        if base['caught']:
            print(f'mutate: the unmutated core tests fail ({base["first_failure"]})',
                  file=sys.stderr)
            return 1
    from concurrent.futures import ThreadPoolExecutor
    rows = []
    with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        for m, r in zip(muts, pool.map(lambda m: run_tests(m, args.timeout), muts)):
            rows.append((m, r))
            print(f'{"caught" if r["caught"] else "MISSED"}  {r["wall_s"]:5.0f} s  {m.name}  '
                  f'{r["first_failure"]}', flush=True)
    print()
    print('| mutation | file | caught | first failing test | time [s] |')
    print('|---|---|---|---|---|')
    for m, r in rows:
        print(f'| {m.name} | `{m.path[len(CORE):]}` | {"yes" if r["caught"] else "**no**"} | '
              f'`{r["first_failure"]}` | {r["wall_s"]:.0f} |')
    missed = [m.name for m, r in rows if not r['caught']]
    print(f'\n{len(rows) - len(missed)} of {len(rows)} mutations caught')
    return 1 if missed else 0


if __name__ == '__main__':
    sys.exit(main())
