"""The Foxglove test client (test/foxglove_js/client.js) from Python: tests and benchmarks.

The npm packages pinned by ``test/foxglove_js/package-lock.json`` are installed with
``npm ci`` into a cache folder outside the checkout,
``${XDG_CACHE_HOME:-~/.cache}/pbc_formation/npm-<first 16 hex of the lock's sha256>``, once;
later runs reuse it. :func:`npm_modules` raises :class:`ClientUnavailable` when ``node`` or
``npm`` is missing or the install fails (the tests fail with that message, never skip).
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
import shutil
import subprocess
import tempfile

__all__ = ['JS_DIR', 'ClientUnavailable', 'npm_modules', 'run_client', 'start_client']

JS_DIR = Path(__file__).resolve().parents[1] / 'test' / 'foxglove_js'
NPM_TIMEOUT_S = 300


class ClientUnavailable(RuntimeError):
    """node/npm missing, or ``npm ci`` failed."""


def _cache_root() -> Path:
    base = os.environ.get('XDG_CACHE_HOME') or os.path.join(os.path.expanduser('~'), '.cache')
    return Path(base) / 'pbc_formation'


def npm_modules() -> Path:
    """The ``node_modules`` folder of the pinned packages (installed on first use)."""
    lock = (JS_DIR / 'package-lock.json').read_bytes()
    target = _cache_root() / f'npm-{hashlib.sha256(lock).hexdigest()[:16]}'
    modules = target / 'node_modules'
    if (target / '.complete').is_file():
        return modules
    for tool in ('node', 'npm'):
        if shutil.which(tool) is None:
            raise ClientUnavailable(f'{tool} not found on PATH (the Foxglove test client runs '
                                    'on node 20 with packages from npm)')
    target.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix='npm-install-', dir=target.parent))
    try:
        for name in ('package.json', 'package-lock.json'):
            shutil.copy(JS_DIR / name, work / name)
        proc = subprocess.run(['npm', 'ci', '--no-audit', '--no-fund', '--ignore-scripts'],
                              cwd=work, capture_output=True, text=True, timeout=NPM_TIMEOUT_S)
        if proc.returncode != 0:
            raise ClientUnavailable(f'npm ci failed ({proc.returncode}): '
                                    f'{proc.stderr.strip()[-500:]}')
        (work / '.complete').write_text('npm ci of package-lock.json done\n')
        try:
            work.rename(target)       # atomic; a concurrent install that won is kept
        except OSError:
            if not (target / '.complete').is_file():
                raise
    finally:
        if work.exists():
            shutil.rmtree(work, ignore_errors=True)
    return modules


def _command(plan: dict) -> tuple[list[str], dict]:
    env = dict(os.environ, NODE_PATH=str(npm_modules()))
    return ['node', str(JS_DIR / 'client.js'), json.dumps(plan)], env


def run_client(plan: dict, timeout_s: float = 60.0) -> dict:
    """Run the client on ``plan`` (see client.js) and return its JSON report; the report's
    ``error`` is set when a wait failed; ``returncode`` and ``stderr`` are added."""
    cmd, env = _command(plan)
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout_s)
    try:
        report = json.loads(proc.stdout.strip().splitlines()[-1])
    except (IndexError, ValueError):
        report = {'error': f'no report (exit {proc.returncode})'}
    report['returncode'] = proc.returncode
    report['stderr'] = proc.stderr[-2000:]
    return report


def start_client(plan: dict) -> subprocess.Popen:
    """The client as a background process (stdout: the report when it ends)."""
    cmd, env = _command(plan)
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
