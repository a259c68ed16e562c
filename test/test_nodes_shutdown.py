"""Ctrl-C on a stand-alone node executable (issue 19): a controller process fed with mocap
frames and odometry by this process; the frames stop, so that the controller holds the fleet
with zero torques at every fault check (stale input), or go on (240 Hz, torques for each).
SIGINT then must end the controller cleanly (exit status 0, no traceback, no "publisher's
context is invalid") every time: the executable stops spinning, destroys the node (its
timers and publishers) and only then shuts the context down. SIGTERM likewise. Bounded: a
few tries, each with deadlines.
"""

import os
from pathlib import Path
import random
import signal
import subprocess
import sys
import threading
import time

import pytest

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / 'config' / 'thesis_sim.yaml'
TRIES = 4
START_TIMEOUT_S = 30.0
STOP_TIMEOUT_S = 10.0
DISCOVERY_TIMEOUT_S = 10.0
READY = 'input mocap/poses'       # the controller's start-up log line


def _exe(name, *args):
    return [sys.executable, '-c', f'import sys; from pbc_formation.nodes.{name} import main; '
            'sys.exit(main())', '--ros-args', '--params-file', str(SIM), *args]


def _wait_for(log, text, timeout_s, proc):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        log.seek(0)
        if text in log.read():
            return True
        time.sleep(0.02)
    return False


def _end(proc, log) -> str:
    """Kill ``proc`` if it still runs; the text of its log (closed)."""
    if proc.poll() is None:
        proc.kill()
        proc.wait()
    log.seek(0)
    text = log.read()
    log.close()
    return text


@pytest.fixture
def mocap(ctx):
    """A mocap stand-in in this process: ``send(seconds)`` publishes PoseArray frames of the
    thesis fleet at 240 Hz, stamped with the system clock, for that long (bounded)."""
    import rclpy
    from geometry_msgs.msg import PoseArray
    from nav_msgs.msg import Odometry

    from pbc_formation.nodes.msgs.odometry import odometry_msg
    from pbc_formation.nodes.msgs.poses import pose_array_msg
    from pbc_formation.nodes import topics as tp
    node = rclpy.create_node('mocap_stand_in', context=ctx)
    pub = node.create_publisher(PoseArray, tp.POSE_ARRAY, tp.RELIABLE)
    robots = ['wmr1', 'wmr2', 'wmr3', 'wmr4']
    odom = [node.create_publisher(Odometry, tp.robot_topic(r, tp.ODOM), tp.RELIABLE)
            for r in robots]
    x, y, th = [0.0, 1.0, 1.2, -0.1], [0.0, 0.1, 1.0, 1.1], [0.0, 0.5, 1.0, 1.5]

    def send(seconds: float, proc=None) -> int:
        match = time.monotonic() + DISCOVERY_TIMEOUT_S
        while pub.get_subscription_count() == 0 and time.monotonic() < match:
            time.sleep(0.02)
        end = time.monotonic() + seconds
        sent = 0
        while time.monotonic() < end and (proc is None or proc.poll() is None):
            if pub.get_subscription_count() > 0:
                stamp = time.time_ns()
                pub.publish(pose_array_msg(x, y, th, stamp))
                for i, r in enumerate(robots):   # the plant's velocities, same stamp
                    odom[i].publish(odometry_msg(r, x[i], y[i], th[i], 0.0, 0.0, stamp))
                sent += 1
            time.sleep(1 / 240)
        return sent
    try:
        yield send
    finally:
        node.destroy_node()


def _signal_while(send, proc, sig, seconds):
    """Send ``sig`` to ``proc`` from a thread after ``seconds`` while ``send`` publishes."""
    timer = threading.Timer(seconds, lambda: proc.poll() is None and os.kill(proc.pid, sig))
    timer.start()
    try:
        send(seconds + 0.5, proc)
    finally:
        timer.cancel()


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
def test_signal_on_a_standalone_controller(tmp_path, mocap, sig):
    rng = random.Random(19)
    tries = TRIES if sig == signal.SIGINT else 2
    for i in range(tries):
        log = open(tmp_path / f'controller_{sig.name}_{i}.log', 'w+')
        proc = subprocess.Popen(_exe('controller'),
                                stdout=log, stderr=subprocess.STDOUT, cwd=ROOT)
        stale = i % 2 == 0     # even tries: holding the fleet; odd: controlling at 240 Hz
        holding = False
        try:
            assert _wait_for(log, READY, START_TIMEOUT_S, proc), 'controller did not start'
            assert mocap(1.0, proc) > 0                 # frames, control, torques
            if stale:
                holding = _wait_for(log, 'zero torque', 5.0, proc)   # no frames: zero torque
                time.sleep(rng.uniform(0.0, 0.2))       # ... at every fault check
                os.kill(proc.pid, sig)
            else:
                _signal_while(mocap, proc, sig, rng.uniform(0.0, 0.2))
            rc = proc.wait(timeout=STOP_TIMEOUT_S)
        finally:
            text = _end(proc, log)
        assert holding or not stale, f'try {i}: the controller never held the fleet: ' \
            f'{text[-2000:]}'
        assert 'Traceback' not in text and 'context is invalid' not in text, \
            f'try {i}: {text[-3000:]}'
        assert rc == 0, f'try {i}: exit status {rc}: {text[-2000:]}'


@pytest.mark.parametrize('mode', ['--lockstep', '--realtime'])
def test_signal_on_a_recorded_run(tmp_path, mode):
    """Ctrl-C of ``pbc-formation run --record``: status 130, nothing logged as a failure
    (rclpy's own handler raised KeyboardInterrupt inside whichever callback ran: "[FATAL]
    Exception in 'timers' callback" and its location), and the bag finished and readable."""
    from pbc_formation.bag.reader import BagReader
    bag = tmp_path / 'bag'
    log = open(tmp_path / 'run.log', 'w+')
    proc = subprocess.Popen(
        [sys.executable, '-m', 'pbc_formation.cli', 'run', '--config', str(SIM), mode,
         '--duration', '60', '--record', str(bag)],
        stdout=log, stderr=subprocess.STDOUT, cwd=ROOT)
    try:
        assert _wait_for(log, READY, START_TIMEOUT_S, proc), 'the run did not start'
        time.sleep(1.5)          # running: frames, control, recording
        assert proc.poll() is None
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(timeout=STOP_TIMEOUT_S + 10)
    finally:
        text = _end(proc, log)
    for bad in ('Traceback', 'FATAL', 'Error occurred', 'context is invalid'):
        assert bad not in text, text[-3000:]
    assert rc == 130, f'exit status {rc}: {text[-2000:]}'
    with BagReader(bag) as reader:      # finished: its summary, CRCs and counts agree
        reader.validate()
        assert reader.message_count > 1000 and '/mocap/poses' in reader.topics


def test_lockstep_run_ends_at_its_wall_clock_limit(ctx):
    """A busy lock-step spin still ends at ``Suite.run``'s wall-clock limit (rclpy's
    EventsExecutor returns from its own timeout only when idle, never between the lock-step
    callbacks): a 600 s run given 1 s stops within a few seconds, with the one-line error."""
    from pbc_formation import PbcError
    from pbc_formation.nodes.bringup import Suite
    suite = Suite(str(SIM), ctx, lockstep=True, overrides={'duration': 600.0})
    try:
        t0 = time.monotonic()
        with pytest.raises(PbcError, match='did not finish within 1 s wall'):
            suite.run(timeout_s=1.0)
        assert time.monotonic() - t0 < 1.0 + START_TIMEOUT_S
        assert 0.0 < suite.simulator.backend.t < 600.0
    finally:
        suite.close()
