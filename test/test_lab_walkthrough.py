"""The lab walk-through of docs/real-robots.md, followed as a new user would.

The command lines come from the page's two code blocks (marked ``lab-walkthrough``), so
the documentation cannot drift from what is tested: the simulator stands in for the robots
and vrpn_mocap, and the controller, three drivers and the recorder run as separate
processes with exactly the documented arguments. Substitutions, all stated on the page:
``ros2 run pbc_formation <exe>`` / ``pbc-formation`` -> ``python -m`` of the same module,
the bag directory -> a temporary one, ``-p use_sim_time:=true`` on the drivers (rehearsal),
``-p duration:=8.0`` on the simulator (bounded test). Then the documented ``analyze`` runs
on the bag. Bounded: every process has a deadline and is stopped in ``finally``.
"""

import json
import os
import re
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from pbc_formation.core.config import load_config
from pbc_formation.core.scenario import simulate

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / 'docs' / 'real-robots.md'
DURATION = 8.0
PHI_DROP = 0.02
DISCOVERY = 1.0      # [s] the recorder receives from this frame on at the latest
# what `ros2 run pbc_formation NAME` runs (the console scripts of setup.py)
EXECUTABLES = {'simulator': [sys.executable, '-m', 'pbc_formation.nodes.simulator'],
               'controller': [sys.executable, '-m', 'pbc_formation.nodes.controller'],
               'driver': [sys.executable, '-m', 'pbc_formation.nodes.driver'],
               'recorder': [sys.executable, '-c', 'import sys; from pbc_formation.cli import '
                            'recorder_main; sys.exit(recorder_main())']}


def _block(marker: str) -> list:
    text = PAGE.read_text()
    m = re.search(re.escape(f'<!-- lab-walkthrough: {marker} -->') + r'\n```sh\n(.*?)```',
                  text, re.S)
    assert m, f'docs/real-robots.md: no code block after <!-- lab-walkthrough: {marker} -->'
    return [ln.strip() for ln in m.group(1).splitlines()
            if ln.strip() and not ln.strip().startswith('#')]


def _argv(line: str, bag: Path) -> list:
    words = [bag.as_posix() if w == 'bags/session1' else w for w in shlex.split(line)]
    if words[:3] == ['ros2', 'run', 'pbc_formation']:
        return EXECUTABLES[words[3]] + words[4:]
    assert words[0] == 'pbc-formation', line
    return [sys.executable, '-m', 'pbc_formation.cli'] + words[1:]


def test_documented_lab_session_in_rehearsal(tmp_path):
    bag = tmp_path / 'session1'
    lines = _block('commands')
    # what the walk-through tells the user to set
    assert any(ln.startswith('export ROS_DOMAIN_ID=') for ln in lines)
    assert any('ROS_AUTOMATIC_DISCOVERY_RANGE' in ln for ln in lines)
    ours = [ln for ln in lines if ln.startswith(('ros2 run pbc_formation', 'pbc-formation'))]
    nodes = [ln for ln in ours if ln.startswith('ros2 run')]
    analyze = [ln for ln in ours if ln.startswith('pbc-formation analyze')]
    drivers = [ln for ln in nodes if ' driver ' in ln]
    assert len(drivers) == 3 and len(analyze) == 1
    assert {re.search(r'__ns:=/(\w+)', d).group(1) for d in drivers} == \
        {'large', 'small1', 'small2'}
    sim_line, = _block('rehearsal')
    path = os.pathsep.join(p for p in (str(ROOT), os.environ.get('PYTHONPATH')) if p)
    env = dict(os.environ, PYTHONPATH=path)
    procs = {}
    logs = {}

    def start(name, argv):
        logs[name] = open(tmp_path / f'{name}.log', 'w+')
        procs[name] = subprocess.Popen(argv, cwd=ROOT, env=env, stdout=logs[name],
                                       stderr=subprocess.STDOUT)

    def log(name):
        logs[name].flush()
        return (tmp_path / f'{name}.log').read_text()[-3000:]

    try:
        for ln in nodes:
            argv = _argv(ln, bag)
            name = shlex.split(ln)[3]
            if name == 'driver':
                name = 'driver_' + re.search(r'__ns:=/(\w+)', ln).group(1)
                argv += ['-p', 'use_sim_time:=true']
            start(name, argv)
        start('simulator', _argv(sim_line, bag) + ['-p', f'duration:={DURATION}'])
        deadline = time.monotonic() + 150.0
        while procs['simulator'].poll() is None:
            for name, p in procs.items():
                assert p.poll() is None or name == 'simulator', f'{name} exited: {log(name)}'
            assert time.monotonic() < deadline, f'simulator not done: {log("simulator")}'
            time.sleep(0.2)
        assert procs['simulator'].returncode == 0, log('simulator')
        sim_log = log('simulator')
        assert 'done: t = 8.000 s' in sim_log, sim_log
        time.sleep(0.5)                       # the last commands reach the recorder
        procs['recorder'].send_signal(signal.SIGINT)
        procs['recorder'].wait(timeout=20)
        assert procs['recorder'].returncode == 0, log('recorder')
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in procs.values():
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for fh in logs.values():
            fh.close()
    plots = tmp_path / 'plots'
    argv = _argv(analyze[0], bag)
    argv = [plots.as_posix() if a == 'out/session1' else a for a in argv] + ['--json']
    out = subprocess.run(argv, cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    summary = summary[0] if isinstance(summary, list) else summary
    # the run info came from the documented --run-info; the vrpn_mocap-named pose topics
    # were recorded, one message per frame of each body
    assert summary['robots'] == ['large', 'small1', 'small2'], summary
    assert summary['scheme'] == 'apbvc' and summary['uncertainty'] == 0.8
    # one message per frame of each body from the moment the recorder, a process of its own
    # that the simulator does not wait for (vrpn_mocap does not either), had discovered the
    # publisher: under load that was frame 61-63 (0.25 s) and the frames before it were the
    # only ones missing, so the test reads the frame numbers (header stamps, 240 Hz) with
    # rosbags and asks for no gap after the first one and a first one within DISCOVERY
    frames = int(DURATION * 240) + 1
    first_frames = []
    with AnyReader([bag]) as reader:
        for body in ('large', 'small1', 'small2'):
            topic = f'/vrpn_mocap/{body}/pose'
            conns = [c for c in reader.connections if c.topic == topic]
            stamps = [reader.deserialize(raw, c.msgtype).header.stamp
                      for c, _, raw in reader.messages(connections=conns)]
            k = np.round([(s.sec + 1e-9 * s.nanosec) * 240 for s in stamps]).astype(int)
            assert summary['topics'][topic]['count'] == len(k)
            assert len(k) and k[-1] == frames - 1, (topic, k[-3:])
            assert np.all(np.diff(k) == 1), (topic, np.flatnonzero(np.diff(k) != 1)[:10])
            first_frames.append(int(k[0]))
    assert max(first_frames) <= DISCOVERY * 240, first_frames
    # the formation closes as the headless loop says (lock-step: the same run; phi from
    # the noisy mocap frames): from rest phi(0) = V(0) of the true audit, and in 8 s of
    # the ~23 s run phi falls ~125x
    ref = simulate(load_config(ROOT / 'config' / 'thesis_experiment.yaml', duration=DURATION))
    phi_ref = float(ref.series['phi'][-1, 0])
    assert summary['phi_final'] == pytest.approx(phi_ref, rel=0.05), (summary, phi_ref)
    # V0 of the bag is the first sim/energy message recorded: exactly the true V of the
    # frame at which the recorder, a process of its own that the simulator does not wait
    # for, started to receive; that was frame 0 in most runs, a later one in 1 of 5 on the
    # idle machine (V0 1001.21 J against frame 0's 1003.57 J): any frame before DISCOVERY
    v_ref = np.asarray(ref.series['V'])[:int(DISCOVERY * 240) + 1, 0]
    rel = np.abs(v_ref - summary['energy']['V0']) / v_ref
    assert np.min(rel) <= 1e-9, (summary['energy'], v_ref)
    assert summary['phi_final'] < PHI_DROP * summary['energy']['V0'], summary
    assert (plots / 'session1.png').is_file()
