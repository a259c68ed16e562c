"""The progress line of run, analyze and replay (shown on a terminal only) and the replay
lag warning (issue 14)."""

import io
import os
from pathlib import Path
import subprocess
import sys
import threading
import time

import pytest

from bag_fixtures import synthetic_bag
from pbc_formation.core.textfmt import Progress

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / 'config' / 'thesis_sim.yaml'


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_progress_line_is_rate_limited_rewritten_and_cleared():
    out = _Tty()
    p = Progress(stream=out, interval=60.0)
    assert p.enabled and p.due()
    p.show('first line')
    assert not p.due()
    p.show('not shown')           # within the interval
    p.show('short', force=True)
    p.close()
    text = out.getvalue()
    assert text == '\rfirst line' + '\rshort     ' + '\r' + ' ' * 5 + '\r'
    piped = io.StringIO()
    q = Progress(stream=piped)
    assert not q.enabled and not q.due()
    q.show('x', force=True)
    q.warn('replay: warning: late')      # a warning is shown piped as well
    q.close()
    assert piped.getvalue() == 'replay: warning: late\n'


def _cli(args, tty: bool, timeout=120.0):
    """(exit status, stdout, stderr) of ``pbc-formation ARGS``, stderr on a pseudo-terminal
    when ``tty``."""
    cmd = [sys.executable, '-m', 'pbc_formation.cli'] + [str(a) for a in args]
    if not tty:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT)
        return r.returncode, r.stdout, r.stderr
    master, slave = os.openpty()
    chunks = []

    def read():
        while True:
            try:
                data = os.read(master, 4096)
            except OSError:         # EIO: the child closed the terminal
                return
            if not data:
                return
            chunks.append(data)
    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        r = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=slave, text=True,
                           timeout=timeout, cwd=ROOT)
    finally:
        os.close(slave)
        reader.join(10.0)
        os.close(master)
    return r.returncode, r.stdout, b''.join(chunks).decode(errors='replace')


@pytest.fixture(scope='module')
def bag(tmp_path_factory):
    path, _ = synthetic_bag(tmp_path_factory.mktemp('progress') / 'run', seconds=2.0)
    return path


def test_run_shows_sim_time_real_time_factor_and_phi_on_a_terminal():
    code, out, err = _cli(['run', '--config', SIM, '--lockstep', '--duration', '2'], tty=True)
    assert 'run: t = ' in err and 'x real time, phi = ' in err and '/ 2 s sim' in err, err
    assert 'run: t = ' not in out
    code, out, err = _cli(['run', '--config', SIM, '--lockstep', '--duration', '2', '--json'],
                          tty=True)
    assert code == 0, err
    assert 'run: t = ' not in err and '"phi_final"' in out


def test_analyze_shows_its_bags_on_a_terminal_and_nothing_piped(bag):
    code, out, err = _cli(['analyze', bag], tty=True)
    assert code == 0, err
    assert f'analyze: bag 1/1 ({bag.name})' in err
    code, out, err = _cli(['analyze', bag, bag], tty=False)
    assert code == 0 and err == ''
    code, out, err = _cli(['analyze', bag, '--json'], tty=True)
    assert code == 0 and 'analyze:' not in err


def test_replay_shows_progress_on_a_terminal_only(bag):
    code, _, err = _cli(['replay', bag, '--duration', '0.6'], tty=True)
    assert code == 0, err
    assert 'replay: 0.0 / 0.6 s of bag time, 0 messages' in err
    assert 'replayed ' in err
    code, _, err = _cli(['replay', bag, '--duration', '0.6'], tty=False)
    assert code == 0
    assert 's of bag time,' not in err and '\r' not in err
    assert err.splitlines()[-1].startswith('replayed ')


def test_replay_warns_once_when_it_falls_behind_its_clock(bag, ctx):
    from pbc_formation.nodes.replay import LAG_WARNING, Replayer
    piped = io.StringIO()
    rep = Replayer(bag, duration=0.5, context=ctx, progress=Progress(stream=piped))
    try:
        publish, n = rep.senders['/mocap/poses'], [0]

        def slow(data):       # the 3rd pose message takes 2 x LAG_WARNING to publish
            n[0] += 1
            if n[0] == 3:
                time.sleep(2 * LAG_WARNING)
            publish(data)
        rep.senders['/mocap/poses'] = slow
        rep.play()
    finally:
        rep.destroy_node()
    lines = piped.getvalue().splitlines()
    assert len(lines) == 1, lines          # once (rate-limited), and not a progress line
    assert lines[0].startswith('replay: warning: ') and 'ms behind the bag' in lines[0]
    lag_ms = float(lines[0].split('warning: ')[1].split(' ms')[0])
    assert lag_ms > LAG_WARNING * 1e3
