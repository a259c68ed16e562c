"""Safe defaults (issues 6, 19): DDS stays on this host unless the user opts in, at every entry
point (``pbc-formation run``, ``record``, ``replay`` and each node executable), through the one
policy of :mod:`pbc_formation.nodes.dds`; `make demo` and `make test` use a ROS_DOMAIN_ID the
user can set, and the test session is host-only whatever the user set."""

from concurrent.futures import ThreadPoolExecutor
import json
import os
from pathlib import Path
import shutil
import subprocess
import sys

import pytest

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / 'config' / 'thesis_sim.yaml'
DDS_VARS = ('ROS_AUTOMATIC_DISCOVERY_RANGE', 'ROS_STATIC_PEERS', 'FASTRTPS_DEFAULT_PROFILES_FILE')
ROS_VARS = ('ROS_DOMAIN_ID',) + DDS_VARS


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
def test_make_test_and_demo_take_the_domain_and_leave_dds_to_the_policy():
    line = _make_line('test', '-m pytest')     # `<ROS_ENV> env; true -m pytest ...`
    run = line.split('; true', 1)[0]           # the ROS_ENV assignments, then `env`
    # no domain set: one from 1..100 (from the shell's pid)
    got = _values(subprocess.run(['bash', '-c', run], env=_env_without(*ROS_VARS),
                                 capture_output=True, text=True, timeout=10).stdout)
    assert 1 <= int(got['ROS_DOMAIN_ID']) <= 100
    # no DDS setting of its own: a forced LOCALHOST would count as the user's opt-in and
    # turn the host-only profile off (pbc-formation run applies the policy, the test session
    # forces it: test_the_test_session_is_host_only)
    assert not set(DDS_VARS) & set(got), got
    # the user's domain is kept
    got = _values(subprocess.run(['bash', '-c', run], env=_env_without(
        *ROS_VARS, ROS_DOMAIN_ID='57'), capture_output=True, text=True, timeout=10).stdout)
    assert got['ROS_DOMAIN_ID'] == '57'
    # make demo runs `pbc-formation run` with the same environment
    demo = _make_line('demo', 'pbc-formation run')
    assert demo.startswith(run.rsplit(' env', 1)[0] + ' ')


def test_the_test_session_is_host_only():
    from pbc_formation.nodes.dds import PROFILE
    assert os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
    assert os.environ['FASTRTPS_DEFAULT_PROFILES_FILE'] == str(PROFILE)
    assert 'ROS_STATIC_PEERS' not in os.environ


def test_the_profile_listens_on_loopback_only():
    """The shipped Fast DDS profile: the default participant profile, no built-in transports,
    one UDPv4 transport whitelisted to 127.0.0.1 (the netns test shows its effect)."""
    import xml.etree.ElementTree as ET
    from pbc_formation.nodes.dds import PROFILE
    ns = {'p': 'http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles'}
    root = ET.parse(PROFILE).getroot()
    parts = root.findall('p:participant', ns)
    assert len(parts) == 1 and parts[0].get('is_default_profile') == 'true'
    rtps = parts[0].find('p:rtps', ns)
    assert rtps.find('p:useBuiltinTransports', ns).text == 'false'
    used = [t.text for t in rtps.findall('p:userTransports/p:transport_id', ns)]
    described = {d.find('p:transport_id', ns).text: d
                 for d in root.findall('p:transport_descriptors/p:transport_descriptor', ns)}
    assert used and set(used) <= set(described)
    for tid in used:
        desc = described[tid]
        assert desc.find('p:type', ns).text == 'UDPv4'
        assert [a.text for a in desc.findall('p:interfaceWhiteList/p:address', ns)] == \
            ['127.0.0.1']


# the env policy: user settings -> what every entry point sets (None: removed)
HOST_ONLY = 'host-only'
POLICY_CASES = [
    ({}, HOST_ONLY),
    ({'ROS_AUTOMATIC_DISCOVERY_RANGE': ''}, HOST_ONLY),      # empty = not set (as rcl)
    ({'ROS_STATIC_PEERS': ''}, HOST_ONLY),
    ({'FASTRTPS_DEFAULT_PROFILES_FILE': ''}, HOST_ONLY),
    ({'FASTDDS_DEFAULT_PROFILES_FILE': '/x.xml'}, HOST_ONLY),  # not read by Fast DDS 2.14
    ({'ROS_DOMAIN_ID': '42', 'ROS_LOCALHOST_ONLY': '0'}, HOST_ONLY),
    ({'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SUBNET'}, {}),
    ({'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}, {}),
    ({'ROS_AUTOMATIC_DISCOVERY_RANGE': 'OFF'}, {}),
    ({'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SYSTEM_DEFAULT'}, {}),
    ({'ROS_STATIC_PEERS': '10.0.0.2'}, {}),
    ({'FASTRTPS_DEFAULT_PROFILES_FILE': '/etc/lab_fastdds.xml'}, {}),
    ({'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST', 'ROS_STATIC_PEERS': '10.0.0.2;10.0.0.3'},
     {}),
]


@pytest.mark.parametrize('user, expected', POLICY_CASES)
def test_policy_table(user, expected):
    from pbc_formation.nodes.dds import PROFILE, apply_policy
    env = dict(user)
    changes = apply_policy(env)
    if expected == HOST_ONLY:
        expected = {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
                    'FASTRTPS_DEFAULT_PROFILES_FILE': str(PROFILE)}
        if 'ROS_STATIC_PEERS' in user:
            expected['ROS_STATIC_PEERS'] = None
    assert changes == expected
    want = dict(user)
    for k, v in expected.items():
        if v is None:
            want.pop(k, None)
        else:
            want[k] = v
    assert env == want      # the user's opt-in is exactly what the process keeps


def test_forced_policy_overrides_the_user():
    from pbc_formation.nodes.dds import PROFILE, apply_policy
    env = {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SUBNET', 'ROS_STATIC_PEERS': '10.0.0.2',
           'FASTRTPS_DEFAULT_PROFILES_FILE': '/x.xml'}
    apply_policy(env, force=True)
    assert env == {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
                   'FASTRTPS_DEFAULT_PROFILES_FILE': str(PROFILE)}


# Runs a console script with rclpy's Context.init replaced: prints the DDS variables the
# middleware would read at the first context initialisation (or at exit, if the entry point
# stopped before one), then ends the process.
ENTRY = '''
import atexit, json, os, sys
from importlib.metadata import entry_points
import rclpy.context
VARS = %r
def report(where):
    print('ENV ' + json.dumps({'at': where, 'env': {k: os.environ.get(k) for k in VARS}}),
          flush=True)
def fake_init(self, *args, **kwargs):
    report('init')
    os._exit(0)
rclpy.context.Context.init = fake_init
atexit.register(report, 'exit')
name = sys.argv[1]
ep = next(e for e in entry_points(group='console_scripts') if e.name == name)
sys.argv = [name] + sys.argv[2:]
sys.exit(ep.load()())
''' % (DDS_VARS,)


def _entry_points(tmp):
    ros = ['--ros-args', '--params-file', str(SIM)]
    return {
        'pbc-formation run': ['pbc-formation', 'run', '--config', str(SIM)],
        'pbc-formation record': ['pbc-formation', 'record', '-o', str(tmp / 'bag'),
                                 '--duration', '0.1'],
        'pbc-formation replay': ['pbc-formation', 'replay', str(tmp / 'no_bag')],
        'simulator': ['simulator'] + ros,
        'controller': ['controller'] + ros,
        'driver': ['driver', '--ros-args', '-r', '__ns:=/wmr1', '--params-file', str(SIM)],
        'recorder': ['recorder', '-o', str(tmp / 'bag2'), '--duration', '0.1'],
        'replay': ['replay', str(tmp / 'no_bag')],
    }


def _setup_py_scripts() -> set:
    text = (ROOT / 'setup.py').read_text()
    return {ln.split('=')[0].strip().strip("'") for ln in text.splitlines()
            if '= pbc_formation.' in ln}


def _dds_env_at_init(argv, user: dict) -> dict:
    env = _env_without(*DDS_VARS, **user)
    proc = subprocess.run([sys.executable, '-c', ENTRY] + argv, env=env, capture_output=True,
                          text=True, timeout=60, cwd=ROOT)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith('ENV ')]
    assert lines, proc.stdout[-1000:] + proc.stderr[-2000:]
    return json.loads(lines[0][4:])


OPT_INS = [{'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SUBNET'}, {'ROS_STATIC_PEERS': '10.0.0.2'},
           {'FASTRTPS_DEFAULT_PROFILES_FILE': str(ROOT / 'lab_profiles.xml')}]


def test_every_entry_point_applies_the_policy_before_rclpy_init(tmp_path):
    from pbc_formation.nodes.dds import PROFILE
    entries = _entry_points(tmp_path)
    # every console script of setup.py is covered (pbc-formation by its DDS sub-commands)
    assert {argv[0] for argv in entries.values()} == _setup_py_scripts()
    cases = []
    for i, (label, argv) in enumerate(entries.items()):
        cases.append((label, argv, {}))
        cases.append((label, argv, OPT_INS[i % len(OPT_INS)]))  # one opt-in variable each
    with ThreadPoolExecutor(max_workers=3) as pool:
        results = list(pool.map(lambda c: _dds_env_at_init(c[1], c[2]), cases))
    for (label, argv, user), got in zip(cases, results):
        if not user:
            assert got['env'] == {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
                                  'ROS_STATIC_PEERS': None,
                                  'FASTRTPS_DEFAULT_PROFILES_FILE': str(PROFILE)}, (label, got)
            assert got['at'] == 'init' or label.endswith('replay'), (label, got)
        else:
            assert got['env'] == {k: user.get(k) for k in DDS_VARS}, (label, user, got)


@pytest.mark.parametrize('argv', [['pbc-formation', 'run', '--config', str(SIM)],
                                  ['controller', '--ros-args', '--params-file', str(SIM)]],
                         ids=['run', 'controller'])
def test_security_enabled_without_security_plugins_is_one_line(argv):
    """ROS_SECURITY_ENABLE=true: the PyPI Fast DDS has no security plugins (rcl would run
    unsecured with the permissive default, or fail with a traceback with Enforce)."""
    from pbc_formation.nodes.dds import _fastdds_libraries, _has_security
    libs = _fastdds_libraries(os.environ)
    if not libs or any(_has_security(p) for p in libs):
        pytest.skip(f'this Fast DDS has security plugins or was not found ({libs})')
    for strategy in ('', 'Enforce'):
        env = _env_without('ROS_SECURITY_STRATEGY', ROS_SECURITY_ENABLE='true')
        if strategy:
            env['ROS_SECURITY_STRATEGY'] = strategy
        proc = subprocess.run([sys.executable, '-c', ENTRY] + argv, env=env,
                              capture_output=True, text=True, timeout=60, cwd=ROOT)
        assert proc.returncode == 2, proc.stdout[-1000:] + proc.stderr[-2000:]
        err = proc.stderr.strip()
        assert len(err.splitlines()) == 1 and 'Traceback' not in err, err
        assert err.startswith(f'{argv[0]}: error: ROS_SECURITY_ENABLE=true') and \
            'no DDS security plugins' in err
        assert '"at": "init"' not in proc.stdout     # refused before rclpy is initialised
