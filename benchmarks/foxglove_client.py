"""The Foxglove test client (test/foxglove_js/client.js) from Python: tests and benchmarks.

The npm packages pinned by ``test/foxglove_js/package-lock.json`` (and, for the bag reader
test, ``test/interop_js/``) are installed with ``npm ci`` into a cache folder outside the
checkout, ``${XDG_CACHE_HOME:-~/.cache}/pbc_formation/npm-<first 16 hex of the sha256 of
package.json and the lock>``, once; later runs reuse it. :func:`npm_modules` raises
:class:`ClientUnavailable` when ``node`` or ``npm`` is missing or the install fails or times
out (the tests fail with that message, never skip).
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


def npm_modules(js_dir: Path = JS_DIR) -> Path:
    """The ``node_modules`` folder of ``js_dir``'s pinned packages (installed on first use)."""
    files = ('package.json', 'package-lock.json')
    digest = hashlib.sha256(b''.join((js_dir / f).read_bytes() for f in files)).hexdigest()
    target = _cache_root() / f'npm-{digest[:16]}'
    modules = target / 'node_modules'
    if (target / '.complete').is_file():
        return modules
    for tool in ('node', 'npm'):
        if shutil.which(tool) is None:
            raise ClientUnavailable(f'{tool} not found on PATH (the Foxglove test clients run '
                                    'on node 20 with packages from npm)')
    target.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix='npm-install-', dir=target.parent))
    try:
        for name in files:
            shutil.copy(js_dir / name, work / name)
        try:
            proc = subprocess.run(['npm', 'ci', '--no-audit', '--no-fund', '--ignore-scripts',
                                   '--loglevel=error'], cwd=work, capture_output=True,
                                  text=True, timeout=NPM_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            raise ClientUnavailable(f'npm ci of {js_dir / "package-lock.json"} took over '
                                    f'{NPM_TIMEOUT_S} s') from None
        if proc.returncode != 0:
            last = (proc.stderr.strip().splitlines() or ['no output'])[-1]
            raise ClientUnavailable(f'npm ci of {js_dir / "package-lock.json"} failed '
                                    f'(exit {proc.returncode}): {last}')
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
