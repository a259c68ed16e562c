"""Safe defaults (issue 6): `make demo`, `make test` and `pbc-formation run` keep DDS discovery
on this host unless the user asks otherwise, and use a ROS_DOMAIN_ID the user can set."""

import json
import os
from pathlib import Path
import shutil
import subprocess
import sys

import pytest

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / 'config' / 'thesis_sim.yaml'
ROS_VARS = ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE', 'ROS_STATIC_PEERS')


def _env_without(*names, **values):
    env = {k: v for k, v in os.environ.items() if k not in names}
    env.update(values)
    return env


def _make_line(target: str, marker: str) -> str:
    out = subprocess.run(['make', '-n', target, "VPY=env; true"], cwd=ROOT, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    lines = [ln for ln in out.stdout.splitlines() if marker in ln]
    assert len(lines) == 1, out.stdout
    return lines[0]


def _values(env_text: str) -> dict:
    return dict(ln.split('=', 1) for ln in env_text.splitlines() if '=' in ln)


@pytest.mark.skipif(shutil.which('make') is None, reason='no make')
def test_make_test_and_demo_keep_discovery_local_and_the_domain_settable():
    line = _make_line('test', '-m pytest')     # `<ROS_ENV> env; true -m pytest ...`
    run = line.split('; true', 1)[0]           # the ROS_ENV assignments, then `env`
    # no domain set: one from 1..100 (from the shell's pid); discovery on localhost
    got = _values(subprocess.run(['bash', '-c', run], env=_env_without(*ROS_VARS),
                                 capture_output=True, text=True, timeout=10).stdout)
    assert 1 <= int(got['ROS_DOMAIN_ID']) <= 100
    assert got['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
    # the user's domain is kept
    got = _values(subprocess.run(['bash', '-c', run], env=_env_without(
        *ROS_VARS, ROS_DOMAIN_ID='57'), capture_output=True, text=True, timeout=10).stdout)
    assert got['ROS_DOMAIN_ID'] == '57'
    # make demo runs `pbc-formation run` with the same environment
    demo = _make_line('demo', 'pbc-formation run')
    assert demo.startswith(run.rsplit(' env', 1)[0] + ' ')


PROBE = '''
import json, os, sys
from pbc_formation.cli import main
rc = main(['run', '--config', sys.argv[1], '--duration', '0.05', '--json'])
print('ENV ' + json.dumps({k: os.environ.get(k) for k in
                           ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE')}))
sys.exit(rc)
'''


def test_pbc_formation_run_defaults_to_localhost_discovery():
    env = _env_without('ROS_AUTOMATIC_DISCOVERY_RANGE', 'ROS_STATIC_PEERS',
                       PYTHONPATH=os.pathsep.join(
                           [str(ROOT)] + [p for p in os.environ.get('PYTHONPATH', '').split(
                               os.pathsep) if p]))
    proc = subprocess.run([sys.executable, '-c', PROBE, str(SIM)], env=env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    used = json.loads(next(ln for ln in proc.stdout.splitlines()
                           if ln.startswith('ENV '))[4:])
    assert used['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
    assert used['ROS_DOMAIN_ID'] == os.environ['ROS_DOMAIN_ID']   # the user's, untouched


def test_pbc_formation_run_keeps_the_users_discovery_range(monkeypatch):
    from pbc_formation import cli
    from pbc_formation.nodes import bringup
    seen = {}

    def fake_run_suite(*args, **kwargs):     # no DDS: only what the process would use
        seen['range'] = os.environ.get('ROS_AUTOMATIC_DISCOVERY_RANGE')
        return {'mode': 'lockstep'}, None
    monkeypatch.setattr(bringup, 'run_suite', fake_run_suite)
    monkeypatch.setattr(cli, '_summary_text', lambda s: '', raising=False)
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'SUBNET')
    args = cli.build_parser().parse_args(['run', '--config', str(SIM), '--json'])
    assert args.func(args) == 0
    assert seen['range'] == 'SUBNET'
    monkeypatch.delenv('ROS_AUTOMATIC_DISCOVERY_RANGE')
    assert args.func(args) == 0
    assert seen['range'] == 'LOCALHOST'
