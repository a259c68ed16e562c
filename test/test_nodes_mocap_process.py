"""Per-robot pose input from another process, as a real mocap driver publishes it
(acceptance 4): one geometry_msgs/PoseStamped topic per rigid body, sensor-data QoS, every
body of a frame with the frame's stamp. The controller assembles the frames by stamp and
answers each with wheel torques stamped like the frame. When the mocap process stalls for
longer than ``pose_timeout`` (on purpose in the first test; under load in any), the
controller holds the fleet with zero torques stamped with its own clock, then resumes: the
tests tell the two kinds of message apart and check each (issue 19).

The stale check ages the input from the last frame the controller processed: a stall
before its first frame (DDS discovery of another process can take seconds under load, one
SPDP announcement period) is no stall it can see. So the first test stalls the mocap
process on request (a line on its stdin) once the controller has answered frames, and
lets it resume once every robot got a zero-torque hold: a handshake, not a timing guess."""

import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter

from sensor_msgs.msg import JointState

from pbc_formation.core.config import load_config
from pbc_formation.core.controllers import make_controller
from pbc_formation.core.drive import wheel_torques
from pbc_formation.nodes.msgs.wheels import wheel_efforts
from pbc_formation.nodes import topics as tp
from pbc_formation.nodes.controller import ControllerNode

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / 'config' / 'thesis_sim.yaml'
STEP = {'switching.turn_time': 0.0}
X = [0.3, 1.4, 1.1, -0.2]
Y = [-0.1, 0.2, 1.3, 0.9]
TH = [0.1, -0.4, 2.0, -2.5]
STAMP0 = 1_700_000_000_000_000_000
PERIOD = 10_000_000            # the fake mocap runs at 100 Hz
STALL_MAX_S = 10.0             # ... stalls on request until told to resume, at most this long

MOCAP = textwrap.dedent(f'''
    import os, select, time
    import rclpy
    from rclpy.qos import qos_profile_sensor_data
    from geometry_msgs.msg import PoseStamped
    from pbc_formation.nodes.msgs.poses import pose_stamped_msg
    rclpy.init()
    node = rclpy.create_node('fake_mocap')
    robots = ['wmr1', 'wmr2', 'wmr3', 'wmr4']
    pubs = [node.create_publisher(PoseStamped, '/' + r + '/pose', qos_profile_sensor_data)
            for r in robots]
    k = 0
    try:
        while rclpy.ok() and k < 3000:
            stamp = {STAMP0} + k * {PERIOD}
            for i, pub in enumerate(pubs):
                pub.publish(pose_stamped_msg({X}[i], {Y}[i], {TH}[i], stamp))
            k += 1
            # 10 ms a frame; 'stall' on stdin: publish nothing until 'resume' (stale input)
            if select.select([0], [], [], 0.01)[0]:
                said = os.read(0, 64)
                if not said:
                    break                                   # the test is done
                if said.split()[-1:] == [b'stall']:
                    select.select([0], [], [], {STALL_MAX_S})
                    os.read(0, 64)
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
''')


def _expected():
    """Torques for the static frame: v = w = 0 (differentiated), PBSC set-point 0 as a
    step (turn_time 0: the same torque at every frame; shaped, it would follow the
    transition from the first frame's headings)."""
    cfg = load_config(SIM, scheme='pbsc', **STEP)
    est = cfg.estimates()
    ctrl = make_controller('pbsc', cfg.gains(), cfg.formation, est.theta, mass_hat=est.mass)
    zero = np.zeros(4)
    out = ctrl.step(0.0, np.array(X), np.array(Y), np.array(TH), zero, zero,
                    cfg.control_period)
    return wheel_torques(out.u_s, out.u_r, cfg.fleet.wheel_radius, cfg.fleet.half_track)


FRAMES_END = STAMP0 + 3001 * PERIOD      # past every stamp the fake mocap processes send


def _answers(ctrl, got, wall0, wall1):
    """{robot: [(stamp, tau_l, tau_r)]} of the answers to mocap frames, after checking the
    rest: what the design promises under a stall of the mocap process (no complete frame
    for ``pose_timeout``, e.g. 52.8 ms under load): zero torque to every robot, stamped
    with the controller's own clock (system time, within this test's run, increasing),
    exactly as many per robot as the fault check published (``zero_published``), and only
    after the input went stale (``stale_events``)."""
    answers = {}
    for r, msgs in got.items():
        holds = [m for m in msgs if m[0] >= FRAMES_END]
        answers[r] = [m for m in msgs if m[0] < FRAMES_END]
        assert all(tl == 0.0 and tr == 0.0 for _, tl, tr in holds), \
            [m for m in holds if m[1:] != (0.0, 0.0)][:3]
        stamps = [st for st, _, _ in holds]
        assert all(wall0 <= st <= wall1 for st in stamps), \
            ([st for st in stamps if not wall0 <= st <= wall1][:3], wall0, wall1)
        assert stamps == sorted(stamps)
        # (keep-last 10: a busy probe may miss some)
        assert len(holds) <= ctrl.zero_published, (r, len(holds), ctrl.zero_published)
    assert (ctrl.zero_published > 0) == (ctrl.stale_events > 0)
    if ctrl.stale_events:
        print(f'\nmocap stalls: {ctrl.stale_events}, zero-torque holds '
              f'{ctrl.zero_published} per robot')
    return answers


def _held(got, since=FRAMES_END) -> bool:
    """Every robot got a zero-torque hold stamped at or after ``since`` (controller clock)."""
    return all(any(m[0] >= max(since, FRAMES_END) for m in msgs) for msgs in got.values())


def _resumed(got, since=FRAMES_END) -> bool:
    """Every robot got a zero-torque hold (stamped at or after ``since``) and, after it, an
    answer to a frame again."""
    since = max(since, FRAMES_END)
    for msgs in got.values():
        first = next((j for j, m in enumerate(msgs) if m[0] >= since), None)
        if first is None or not any(m[0] < FRAMES_END for m in msgs[first:]):
            return False
    return True


def _enough(ctrl, got, n) -> bool:
    return min(sum(1 for m in msgs if m[0] < FRAMES_END) for msgs in got.values()) >= n


def _summary(ctrl, got) -> str:
    """A failure message of bounded size: per robot the counts of answers and holds and the
    first and last two messages; the controller's fault counters."""
    lines = [f'steps {ctrl.backend.steps}, stale_events {ctrl.stale_events}, '
             f'zero_published {ctrl.zero_published}, rejected {ctrl.rejected}, '
             f'stale frames {ctrl.assembler.stale}']
    for r, msgs in got.items():
        holds = sum(1 for m in msgs if m[0] >= FRAMES_END)
        lines.append(f'{r}: {len(msgs) - holds} answers, {holds} holds, first {msgs[:2]}, '
                     f'last {msgs[-2:]}')
    return '\n'.join(lines)


def _output(proc) -> str:
    return proc.stdout.read().decode(errors='replace')[-2000:]


def _torque_probe(ctx, ctrl):
    """A node that collects every robot's torques, and an executor spinning it with ctrl."""
    probe = rclpy.create_node('torque_probe', context=ctx)
    got = {r: [] for r in ctrl.robots}
    for r in ctrl.robots:
        probe.create_subscription(JointState, f'/{r}/wheel_torques',
                                  lambda m, r=r: got[r].append(wheel_efforts(m)),
                                  tp.RELIABLE)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(ctrl)
    executor.add_node(probe)
    return probe, got, executor


def _stop(mocap, executor, probe) -> None:
    mocap.terminate()
    try:
        mocap.wait(timeout=10)
    except subprocess.TimeoutExpired:
        mocap.kill()
    executor.shutdown()
    probe.destroy_node()


def test_per_robot_pose_topics_from_another_process(ctx):
    ctrl = ControllerNode(context=ctx, parameter_overrides=[
        Parameter('config_file', value=str(SIM)), Parameter('scheme', value='pbsc'),
        Parameter('switching.turn_time', value=STEP['switching.turn_time']),
        Parameter('pose_input', value='per_robot'),
        Parameter('velocity.source', value='differentiate')])
    probe, got, executor = _torque_probe(ctx, ctrl)
    wall0 = time.time_ns()
    mocap = subprocess.Popen([sys.executable, '-c', MOCAP], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT)

    def tell(line):
        mocap.stdin.write(line.encode() + b'\n')
        mocap.stdin.flush()

    stall_ns = None         # controller clock when the stall was requested
    resume_sent = False
    try:
        deadline = time.monotonic() + 30.0
        while not _enough(ctrl, got, 20) or stall_ns is None or not _resumed(got, stall_ns):
            assert mocap.poll() is None, _output(mocap)
            assert time.monotonic() < deadline, _summary(ctrl, got) + \
                f'\nstall requested: {stall_ns is not None}, resume sent: {resume_sent}'
            if stall_ns is None and _enough(ctrl, got, 5):
                stall_ns = ctrl.get_clock().now().nanoseconds
                tell('stall')
            elif stall_ns is not None and not resume_sent and _held(got, stall_ns):
                resume_sent = True
                tell('resume')
            executor.spin_once(timeout_sec=0.05)
    finally:
        mocap.stdin.close()
        _stop(mocap, executor, probe)
    try:
        answers = _answers(ctrl, got, wall0, time.time_ns())
    finally:
        ctrl.destroy_node()
    # the stall: the fleet was held at rest, then control resumed with the next frames
    assert ctrl.stale_events >= 1 and _resumed(got, stall_ns)
    tau_l, tau_r = _expected()
    for i, r in enumerate(ctrl.robots):
        stamps = [s for s, _, _ in answers[r]]
        # each answer carries the stamp of a frame the mocap process published
        assert all((s - STAMP0) % PERIOD == 0 for s in stamps)
        assert stamps == sorted(stamps)
        _, tl, tr = answers[r][-1]
        assert (tl, tr) == pytest.approx((tau_l[i], tau_r[i]), rel=1e-9, abs=1e-12)
    assert ctrl.rejected == 0
    assert ctrl.backend.steps >= 20


# -- issue 7: vrpn_mocap-style names, configurable bodies, the missing/late report ----------
BODIES = ['rb_alpha', 'rb_beta', 'rb_gamma', 'rb_delta']
BODY_OFFSETS = {100_000 * i for i in range(len(BODIES))}   # the bodies' stamps in a frame
VRPN = textwrap.dedent(f'''
    import time
    import rclpy
    from rclpy.qos import qos_profile_sensor_data
    from geometry_msgs.msg import PoseStamped
    from pbc_formation.nodes.msgs.poses import pose_stamped_msg
    rclpy.init()
    node = rclpy.create_node('vrpn_mocap_client')
    bodies = {BODIES}
    pubs = [node.create_publisher(PoseStamped, '/vrpn_mocap/' + b + '/pose',
                                  qos_profile_sensor_data) for b in bodies]
    k = 0
    try:
        while rclpy.ok() and k < 3000:
            stamp = {STAMP0} + k * {PERIOD}
            for i, pub in enumerate(pubs):
                if i == 2 and k % 5 == 4:
                    continue                        # rb_gamma occluded in every 5th frame
                # bodies of one frame a little apart, as a VRPN client stamps them
                pub.publish(pose_stamped_msg({X}[i], {Y}[i], {TH}[i], stamp + 100_000 * i))
            if k % 7 == 6:                          # rb_delta once more, one frame late
                pubs[3].publish(pose_stamped_msg({X}[3], {Y}[3], {TH}[3], stamp - {PERIOD}))
            k += 1
            time.sleep(0.01)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
''')


def test_vrpn_mocap_topics_from_another_process_drive_the_controller(ctx):
    ctrl = ControllerNode(context=ctx, parameter_overrides=[
        Parameter('config_file', value=str(SIM)), Parameter('scheme', value='pbsc'),
        Parameter('switching.turn_time', value=STEP['switching.turn_time']),
        Parameter('pose_input', value='per_robot'),
        Parameter('velocity.source', value='differentiate'),
        Parameter('sync_tolerance', value=0.001),
        Parameter('mocap.topic_pattern', value='/vrpn_mocap/{body}/pose'),
        Parameter('mocap.bodies', value=BODIES)])
    assert ctrl.pose_topics == [f'/vrpn_mocap/{b}/pose' for b in BODIES]
    probe, got, executor = _torque_probe(ctx, ctrl)
    wall0 = time.time_ns()
    mocap = subprocess.Popen([sys.executable, '-c', VRPN], stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 30.0
        while not _enough(ctrl, got, 40) or ctrl.mocap.missing[2] < 3 or \
                ctrl.mocap.late[3] < 3:
            assert mocap.poll() is None, _output(mocap)
            assert time.monotonic() < deadline, \
                f'{_summary(ctrl, got)}\ndiag {ctrl.diagnostics()}'
            executor.spin_once(timeout_sec=0.05)
    finally:
        _stop(mocap, executor, probe)
    try:
        answers = _answers(ctrl, got, wall0, time.time_ns())
        tau_l, tau_r = _expected()
        for i, r in enumerate(ctrl.robots):
            stamps = [s for s, _, _ in answers[r]]
            # the source stamp of the frame's first body to arrive is kept (topics are not
            # ordered with each other: under load another body can come first); no frame
            # without rb_gamma
            assert all((s - STAMP0) % PERIOD in BODY_OFFSETS for s in stamps), \
                [((s - STAMP0) // PERIOD, (s - STAMP0) % PERIOD) for s in stamps
                 if (s - STAMP0) % PERIOD not in BODY_OFFSETS]
            assert all((s - STAMP0) // PERIOD % 5 != 4 for s in stamps)
            _, tl, tr = answers[r][-1]
            assert (tl, tr) == pytest.approx((tau_l[i], tau_r[i]), rel=1e-9, abs=1e-12)
        d = ctrl.diagnostics()
        # only the occluded body is reported missing, only the repeated one late; when poses
        # are lost (sensor-data QoS, depth 5: after a stall of this process, the input went
        # stale, or when this busy executor falls behind the 100 Hz x 4 topics without a
        # stall, which shows as a frame left unanswered) their frames are reported missing
        # those bodies as well; so are the partial frames dropped before the first answer,
        # while the topics are discovered one by one (more dropped frames than the occluded
        # ones between the first and the last answer)
        missing = dict(item.split(':') for item in d['mocap_missing'].split(','))
        assert int(missing.get('rb_gamma', 0)) >= 3
        done = {(s - STAMP0) // PERIOD for r in ctrl.robots for s, _, _ in answers[r]}
        gaps = [k for k in range(min(done), max(done)) if k % 5 != 4 and k not in done]
        occluded = sum(1 for k in range(min(done), max(done)) if k % 5 == 4)
        if ctrl.stale_events == 0 and not gaps and ctrl.assembler.stale <= occluded:
            assert set(missing) == {'rb_gamma'}, (d['mocap_missing'], min(done), max(done))
        assert d['mocap_late'].startswith('rb_delta:') and ',' not in d['mocap_late']
        assert d['mocap_late_total'] >= 3 and d['mocap_missing_total'] >= 3
        # the late poses are the input check's out-of-order rejections, nothing else
        assert ctrl.rejected == d['mocap_late_total']
        assert {k for k, n in ctrl.rejected_by.items() if n} == {'out_of_order'}
    finally:
        ctrl.destroy_node()


def test_pose_topic_names_are_validated():
    from pbc_formation.core.errors import ConfigError
    from pbc_formation.nodes.mocap import pose_topics
    robots = ['wmr1', 'wmr2']
    assert pose_topics('{robot}/pose', robots) == ['wmr1/pose', 'wmr2/pose']
    assert pose_topics('/vrpn_mocap/{body}/pose', robots, ['a', 'b']) == \
        ['/vrpn_mocap/a/pose', '/vrpn_mocap/b/pose']
    for pattern, bodies, name in [('/vrpn_mocap/pose', None, 'mocap.topic_pattern'),
                                  ('/{body}/pose', ['a'], 'mocap.bodies'),
                                  ('/{body}/pose', ['a', 'a'], 'mocap.topic_pattern'),
                                  ('/{body}/pose', ['a', '9x'], 'mocap.bodies'),
                                  ('/{body}//pose', ['a', 'b'], 'mocap.topic_pattern'),
                                  ('/{rigid}/pose', ['a', 'b'], 'mocap.topic_pattern')]:
        with pytest.raises(ConfigError, match=name.replace('.', r'\.')):
            pose_topics(pattern, robots, bodies)
