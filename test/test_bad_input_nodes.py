"""Node executables validate like the CLI (issue 19): a params file with a mistyped key or a
bad value, a missing params file, an unknown ``-p`` override or an unparsable ROS argument
stops every node executable before any node starts, with the CLI's one-line message (the
same validation, :func:`pbc_formation.core.config.parse_parameters`, as
``pbc-formation simulate --config``), exit status 2, no traceback, in bounded time and
memory (measured on the child process by ``wait4``).
"""

from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
import sys

import pytest
import yaml

from pbc_formation.cli import main

from bad_input_cases import apply_change, run_measured

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / 'config' / 'thesis_sim.yaml'
TIME_LIMIT_S = 30.0
RSS_LIMIT_KB = 400_000

# executable -> its arguments before the ROS arguments' params file
TABLE_NODES = {
    'simulator': [],
    'controller': [],
    'driver': ['-r', '__ns:=/wmr1'],
    'recorder': [],
}

CHANGES = {
    'mistyped key': {'time_varying': {'gama': 3.0}},     # for time_varying.gamma
    'bad value': {'control_rate': -240.0},
    'bad list item': {'mass': [6.7, -3.4, 3.4, 4.2]},
    'bad choice': {'scheme': 'lqr'},
}


def run_bounded(argv, env=None):
    """(exit status, stdout, stderr, wall s, max RSS kB) of a child, killed after the limit."""
    m = run_measured(argv, timeout=TIME_LIMIT_S, env=env, cwd=ROOT)
    return m.returncode, m.stdout, m.stderr, m.wall_s, m.peak_rss_mb * 1024.0


def _exe(name):
    # recorder and replay: their flags' parser is the face's (pbc_formation.cli)
    where, main = (('cli', f'{name}_main') if name in ('recorder', 'replay') else
                   (f'nodes.{name}', 'main'))
    return [sys.executable, '-c', f'import sys; from pbc_formation.{where} import {main}; '
            f'sys.exit({main}())']


def _assert_one_line(name, rc, out, err, wall, rss):
    assert rc == 2, (rc, out[-500:], err[-2000:])
    assert 'Traceback' not in err and len(err.splitlines()) == 1, err[-2000:]
    assert err.startswith(f'{name}: error: '), err
    assert '[INFO]' not in out + err          # no node started
    assert wall < TIME_LIMIT_S and rss < RSS_LIMIT_KB, (wall, rss)


def _cli_message(path, capsys) -> str:
    capsys.readouterr()
    assert main(['simulate', '--config', str(path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith('pbc-formation: error: ')
    return err[len('pbc-formation: error: '):]


def _bad_file(tmp_path, label) -> Path:
    params = apply_change(yaml.safe_load(SIM.read_text())['/**']['ros__parameters'],
                          CHANGES[label])
    path = tmp_path / f'{label.replace(" ", "_")}.yaml'
    path.write_text(yaml.safe_dump({'/**': {'ros__parameters': params}}))
    return path


def _run_all(cases):
    """run_bounded for each (key, argv), three children at a time: {key: result}."""
    with ThreadPoolExecutor(max_workers=3) as pool:
        futures = {key: pool.submit(run_bounded, argv) for key, argv in cases}
        return {key: f.result() for key, f in futures.items()}


@pytest.mark.parametrize('name', list(TABLE_NODES))
def test_params_file_rejected_as_by_the_cli(name, tmp_path, capsys):
    """Every change for the controller (the issue's case), the mistyped key and the bad
    value for the others; the message is the CLI's for the same file."""
    labels = list(CHANGES) if name == 'controller' else ['mistyped key', 'bad value']
    paths = {label: _bad_file(tmp_path, label) for label in labels}
    expected = {label: _cli_message(path, capsys) for label, path in paths.items()}
    results = _run_all([(label, _exe(name) + ['--ros-args', *TABLE_NODES[name],
                                              '--params-file', str(path)])
                        for label, path in paths.items()])
    for label, (rc, out, err, wall, rss) in results.items():
        _assert_one_line(name, rc, out, err, wall, rss)
        assert err == f'{name}: error: {expected[label]}', label


def test_missing_params_file(tmp_path):
    missing = tmp_path / 'missing.yaml'
    names = list(TABLE_NODES) + ['replay']
    results = _run_all([(name, _exe(name) + ([str(tmp_path / 'bag')] if name == 'replay'
                                             else []) +
                         ['--ros-args', '--params-file', str(missing)]) for name in names])
    for name, (rc, out, err, wall, rss) in results.items():
        _assert_one_line(name, rc, out, err, wall, rss)
        assert err == (f"{name}: error: --params-file: invalid value '{missing}'; allowed: an "
                       'existing YAML parameter file\n')


def test_unknown_override_and_bad_ros_arguments():
    results = _run_all([
        ('override', _exe('controller') + ['--ros-args', '--params-file', str(SIM), '-p',
                                           'time_varying.gama:=3.0']),
        ('syntax', _exe('driver') + ['--ros-args', '-p', 'foo'])])
    rc, out, err, wall, rss = results['override']
    _assert_one_line('controller', rc, out, err, wall, rss)
    assert err == ("controller: error: time_varying.gama: invalid value 3.0; allowed: a known "
                   "parameter (did you mean 'time_varying.gamma'?)\n")
    rc, out, err, wall, rss = results['syntax']
    _assert_one_line('driver', rc, out, err, wall, rss)
    assert 'valid ROS arguments' in err and '-p foo' in err
