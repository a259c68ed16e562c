"""Node-suite benchmark: lock-step real-time factor, real-time pose-to-torque latency, and
the controller node at N = 4..100 robots.

Rows:

* ``lockstep N=4``: ``pbc-formation run --lockstep`` on config/thesis_sim.yaml (APBVC,
  U = 0.8, seed 0, the file's 30 s), per executor and torque / velocity topics (auto = the
  fleet messages ``formation/wheel_torques`` and ``formation/wheel_states`` in this
  one-process run; per_robot = ``<robot>/wheel_torques`` and ``<robot>/odom``); real-time
  factor = simulated / wall time of
  the run (discovery and start-up excluded); CPU per cycle = process CPU time of the run
  (all threads) / frames, less sensitive to other load on the machine than wall time.
* ``lockstep N=16``: the same for 16 robots (:func:`fleet_config`), 10 s.
* ``realtime``: ``--realtime`` at the mocap rate (240 Hz, 4 robots, 10 s); latency = the
  controller's system-clock time when the wheel torques are published minus the stamp of
  the mocap frame they answer (the simulator stamps frames with the system clock in this
  mode), p50 / p99 / max over all frames; also the controller's compute time per frame
  (frame complete -> torques published).
* ``realtime, mocap process``: the simulator in its own process, as a mocap driver would
  be, and velocities differentiated from the poses (the thesis experiment's setting, no
  odometry); the controller and the drivers in the benchmark process.
* ``controller N=n``: the controller node alone in the benchmark process, fed whole mocap
  frames (PoseArray) at 240 Hz wall clock by a feeder process, its torques read by a sink
  process (:mod:`benchmarks.mocap_feeder`); late-cycle fraction, CPU per cycle, latency,
  and where the late and lost frames went (:func:`attribute_stalls`: lost at the start, in
  the middle or at the end; late through the feeder, the queue or the compute; garbage
  collections; the machine's CPU pressure during the row).
  Target (issue 5): N = 100 with under 0.1 % late cycles; issue 18: 0 frames never
  answered at N = 4 (per-robot and fleet topics) and N = 100 (fleet).

* ``stalls`` (only when asked: ``python -m benchmarks.bench_nodes stalls``, ~15 min): issue
  18's target, 10 consecutive 20 s controller runs each of N = 4 per-robot, N = 4 fleet and
  N = 100 fleet (:func:`stall_runs`).

Smoke mode (``main(smoke=True)`` or ``PBC_BENCH_SMOKE=1``) runs 1 s lock-step, 1 s real
time and 1 s of the controller with 16 robots on the fleet topic, for ``make test``.
"""

from __future__ import annotations

import os
from pathlib import Path
import time

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / 'config' / 'thesis_sim.yaml'


def _env_smoke() -> bool:
    return os.environ.get('PBC_BENCH_SMOKE', '').strip() not in ('', '0', 'false', 'no')


def _lockstep(executor: str, duration: float | None, config=CONFIG, torques=None,
              velocities=None) -> dict:
    from pbc_formation.nodes.bringup import run_suite
    s, _ = run_suite(config, lockstep=True, duration=duration, executor=executor,
                     torques=torques, velocities=velocities)
    frames = max(s['controller_steps'], 1)
    return {'mode': f'lockstep N={len(s["theta_true"])}', 'executor': executor,
            'torques': torques or 'auto', 'velocities': velocities or 'auto',
            'sim_s': s['duration'], 'wall_s': s['wall_s'],
            'real_time_factor': s['real_time_factor'],
            'cpu_per_cycle_ms': 1e3 * s['cpu_s'] / frames,
            'converged': s['converged'], 't_conv_s': s['t_conv'] or float('nan')}


def _realtime(executor: str, duration: float, torques: str | None = None) -> dict:
    import rclpy
    from rclpy.context import Context

    from pbc_formation.nodes.bringup import run_suite
    ctx = Context()
    rclpy.init(context=ctx, args=[])
    try:
        s, _, suite = run_suite(CONFIG, context=ctx, lockstep=False, duration=duration,
                                executor=executor, keep_suite=True, torques=torques)
        try:
            lat = np.asarray(suite.controller.latency_ns, float) * 1e-6
            comp = np.asarray(suite.controller.compute_s, float) * 1e3
        finally:
            suite.close()
    finally:
        rclpy.try_shutdown(context=ctx)
    lat = lat[5:] if lat.size > 10 else lat         # skip the first frames (warm-up)
    return {'mode': 'realtime', 'executor': executor, 'torques': torques or 'auto',
            'sim_s': s['duration'],
            'wall_s': s['wall_s'], 'real_time_factor': s['real_time_factor'],
            'frames': int(lat.size), 'latency_p50_ms': float(np.percentile(lat, 50)),
            'latency_p99_ms': float(np.percentile(lat, 99)),
            'latency_max_ms': float(lat.max()),
            'compute_p50_ms': float(np.percentile(comp, 50))}


def _realtime_mocap_process(duration: float) -> dict:
    """Simulator in its own process (the mocap stand-in), controller and drivers here, with
    velocities differentiated from the poses as on the real robots (thesis Sec. 5.2)."""
    import subprocess
    import sys
    import time

    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter

    from pbc_formation.nodes.bringup import default_executor, make_executor
    from pbc_formation.nodes.controller import ControllerNode
    from pbc_formation.nodes.driver import DriverNode
    ctx = Context()
    rclpy.init(context=ctx, args=[])
    sim = subprocess.Popen([sys.executable, '-m', 'pbc_formation.nodes.simulator', '--ros-args',
                            '--params-file', str(CONFIG), '-p', f'duration:={duration}'],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    nodes = []
    try:
        common = [Parameter('config_file', value=str(CONFIG))]
        ctrl = ControllerNode(context=ctx, parameter_overrides=common + [
            Parameter('velocity.source', value='differentiate')])
        nodes = [ctrl] + [DriverNode(context=ctx, namespace=f'/{r}', parameter_overrides=common)
                          for r in ctrl.robots]
        executor = make_executor(default_executor(), ctx)
        for node in nodes:
            executor.add_node(node)
        deadline = time.monotonic() + duration + 60.0
        while sim.poll() is None and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.1)
        executor.shutdown()
        lat = np.asarray(ctrl.latency_ns, float) * 1e-6
        comp = np.asarray(ctrl.compute_s, float) * 1e3
    finally:
        if sim.poll() is None:
            sim.terminate()
            sim.wait(timeout=10)
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    lat = lat[5:] if lat.size > 10 else lat
    return {'mode': 'realtime, mocap process', 'executor': default_executor(),
            'sim_s': duration, 'frames': int(lat.size),
            'latency_p50_ms': float(np.percentile(lat, 50)),
            'latency_p99_ms': float(np.percentile(lat, 99)),
            'latency_max_ms': float(lat.max()),
            'compute_p50_ms': float(np.percentile(comp, 50))}


def fleet_config(n: int, directory) -> Path:
    """A parameter file for ``n`` robots: config/thesis_sim.yaml with the four thesis robots
    repeated in turn (masses, inertias, offsets), ring graph, regular n-gon of 1 m sides
    (the presets; no new core math); initial positions from the file's 3 m box (a box as
    wide as a 100-gon, 32 m, starts so far from the shape that k_s = 500 diverges in the
    headless core as well)."""
    import yaml
    raw = yaml.safe_load(CONFIG.read_text())
    prm = raw['/**']['ros__parameters']
    for key in ('mass', 'inertia', 'com_offset'):
        prm[key] = [prm[key][i % len(prm[key])] for i in range(n)]
    prm['robots'] = [f'r{i + 1:03d}' for i in range(n)]
    prm['graph'], prm['shape'], prm['shape_size'] = 'ring', 'polygon', 1.0
    path = Path(directory) / f'fleet_{n}.yaml'
    path.write_text(yaml.safe_dump(raw))
    return path


class _Helper:
    """A :mod:`benchmarks.mocap_feeder` process whose stdout lines a thread collects (the
    benchmark reads them while it spins the controller: ``ready``, ``end``, the result)."""

    def __init__(self, *args):
        import queue
        import subprocess
        import sys
        import threading
        self.proc = subprocess.Popen([sys.executable, '-m', 'benchmarks.mocap_feeder', *args],
                                     cwd=ROOT, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                     stderr=subprocess.DEVNULL, text=True)
        self.lines = queue.Queue()
        self.seen = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.proc.stdout:
            self.lines.put(line.strip())
        self.lines.put(None)

    def said(self, word: str) -> bool:
        """True once the helper printed the line ``word`` (non-blocking)."""
        import queue
        while True:
            try:
                line = self.lines.get_nowait()
            except queue.Empty:
                break
            self.seen.append(line)
        return word in self.seen

    def result(self, timeout: float) -> dict:
        """The helper's last line (JSON) once it exited; {} if there is none."""
        import json
        try:
            self.proc.wait(timeout=timeout)
        except Exception:  # noqa: BLE001 - a helper that hangs: killed below
            self.stop()
        deadline = time.monotonic() + 5.0
        while None not in self.seen and time.monotonic() < deadline:
            self.said('')
            time.sleep(0.01)
        for line in reversed([x for x in self.seen if x]):
            try:
                return json.loads(line)
            except ValueError:
                continue
        return {}

    def stop(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)


def attribute_stalls(feed, stamps, queue, latency, period_ns: int, gc_pauses=(),
                     skip: int = 0) -> dict:
    """Where the late and lost frames of a controller row went.

    ``feed``: (stamp, publish returned) of every frame the feeder sent [ns, system clock];
    ``stamps`` / ``queue`` / ``latency``: per frame the controller processed, its stamp,
    stamp -> processing started and stamp -> torques published [ns]; ``gc_pauses``: (start,
    end) [ns, system clock] of the controller process's garbage collections; the first
    ``skip`` frames sent are not counted (warm-up).

    Lost frames (sent, never processed) are counted at the start (before the first frame
    processed), the end (after the last) and in between (``lost_mid``: the controller fell
    more than the subscription's depth behind and the oldest were dropped). A late frame
    (latency over one period) is blamed on the first part of its way that alone took over
    a period: ``feeder`` (its own ``publish``), ``queue`` (delivery and waiting for the
    executor: the process was not running, or busy with earlier frames), ``compute`` (the
    controller's frame path), else ``sum`` (several parts together); ``gc``: late frames
    during which a collection ran. ``stalls``: runs of late or lost frames (gaps of at most
    one frame joined), as (start [s from the first frame], frames, worst latency [ms], what
    made the worst frame late: one of the parts above, or ``lost`` if none was answered).
    """
    import numpy as np
    feed = np.asarray(feed, np.int64).reshape(-1, 2)[skip:]
    stamps = np.asarray(stamps, np.int64)
    queue = np.asarray(queue, np.int64)
    latency = np.asarray(latency, np.int64)
    out = {'lost_start': 0, 'lost_mid': 0, 'lost_end': 0, 'late': 0, 'feeder': 0,
           'queue': 0, 'compute': 0, 'sum': 0, 'gc': 0, 'stalls': []}
    if not len(feed):
        return out
    t0 = feed[0, 0]
    where = {int(s): i for i, s in enumerate(stamps)}
    done = np.array([int(s) in where for s in feed[:, 0]])
    if done.any():
        first, last = np.argmax(done), len(done) - 1 - np.argmax(done[::-1])
        out['lost_start'] = int(first)
        out['lost_end'] = int(len(done) - 1 - last)
        out['lost_mid'] = int(np.sum(~done[first:last + 1]))
    else:
        out['lost_start'] = len(done)
    bad = ~done
    cause = np.where(done, '', 'lost').astype(object)
    pauses = np.asarray(list(gc_pauses), np.int64).reshape(-1, 2)
    for k in np.flatnonzero(done):
        i = where[int(feed[k, 0])]
        if latency[i] <= period_ns:
            continue
        bad[k] = True
        out['late'] += 1
        own = feed[k, 1] - feed[k, 0]
        parts = (('feeder', own), ('queue', queue[i] - own), ('compute', latency[i] - queue[i]))
        cause[k] = next((name for name, t in parts if t > period_ns), 'sum')
        out[cause[k]] += 1
        end = feed[k, 0] + latency[i]
        if len(pauses) and np.any((pauses[:, 0] < end) & (pauses[:, 1] > feed[k, 0])):
            out['gc'] += 1
    worst = np.zeros(len(done))
    worst[done] = [latency[where[int(s)]] * 1e-6 for s in feed[done, 0]]
    k, n = 0, len(bad)
    while k < n:
        if not bad[k]:
            k += 1
            continue
        j = k
        while j + 1 < n and (bad[j + 1] or (j + 2 < n and bad[j + 2])):
            j += 1
        w = k + int(np.argmax(worst[k:j + 1]))
        out['stalls'].append((round(float(feed[k, 0] - t0) * 1e-9, 3), int(j - k + 1),
                              round(float(worst[w]), 1), cause[w] or 'lost'))
        k = j + 1
    return out


def _cpu_pressure_us() -> int | None:
    """The kernel's total time [us] in which some runnable task waited for a CPU (PSI), or
    None where /proc/pressure is not there."""
    try:
        with open('/proc/pressure/cpu') as f:
            first = f.readline().split()
    except OSError:
        return None
    return int(first[-1].split('=')[1])


def _controller_fleet(n: int, output: str, frames: int, directory, priority: int = 0) -> dict:
    """The controller node alone in this process (events executor), ``n`` robots, fed whole
    mocap frames at 240 Hz wall clock by a feeder process, its torques read by a sink
    process (the drivers' stand-in), velocities differentiated from the poses.

    The feed starts once both ends of every link have matched (the controller's
    subscription has the feeder's publisher, the sink's subscriptions the controller's
    publishers) and each of the three processes had its :class:`~benchmarks.mocap_feeder.
    Hello` acknowledged by the other two (every shared-memory port between them open: the
    first packet to a port can stall its sender for 333 ms, docs/performance.md): the
    benchmark then publishes the start message and the feeder's first frame follows its
    arrival; after the feeder's last frame the controller's stale-input watchdog is
    stopped (the stream ends by design).
    Per frame: latency = system time when the torques are published - the frame's stamp
    (the feeder stamps at publication); late = latency > one period, or never answered;
    the first ``WARMUP_FRAMES`` (0.1 s) are not counted. Where the late and lost frames
    went: :func:`attribute_stalls` (``lost_*``, ``late_*`` and the ``stalls`` list).
    CPU per cycle = this process's CPU time (all threads: executor, DDS) over the run /
    frames answered. Compute = frame complete -> torques published (controller node code).
    ``cpu_wait_pct``: share of the row's wall time in which some task on the machine waited
    for a CPU (/proc/pressure/cpu; other load on a shared machine shows here).
    ``priority`` > 0: the controller's ``realtime.priority`` and the helpers' SCHED_FIFO
    priority (the mocap and the robots' drivers have machines of their own in the lab).
    ``feeder_slow``: frames whose stamp -> publish in the feeder alone took over a period.
    """
    import gc
    import signal

    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter

    from std_msgs.msg import Empty

    from benchmarks.mocap_feeder import START_TOPIC, Hello
    from pbc_formation.nodes import topics as tp
    from pbc_formation.nodes.bringup import make_executor
    from pbc_formation.nodes.controller import ControllerNode
    path = fleet_config(n, directory)
    trace = Path(directory) / f'feed_{n}_{output}.npy'
    per_robot, _ = tp.torque_mode(output, n)
    ctx = Context()
    rclpy.init(context=ctx, args=[])
    prio = ['--priority', str(priority)]
    # both helpers start at once (their imports overlap); the feed starts when told below
    sink = _Helper('sink', '--config', str(path), '--topics',
                   'per_robot' if per_robot else 'fleet', '--hello', *prio)
    feeder = _Helper('feed', '--config', str(path), '--frames', str(frames), '--trace',
                     str(trace), '--hello', *prio)
    ctrl = None
    pauses, gc_t0 = [], [0]

    def on_gc(phase, _info):
        if phase == 'start':
            gc_t0[0] = time.time_ns()
        else:
            pauses.append((gc_t0[0], time.time_ns()))
    try:
        ctrl = ControllerNode(context=ctx, parameter_overrides=[
            Parameter('config_file', value=str(path)),
            Parameter('velocity.source', value='differentiate'),
            Parameter('torque_output', value=output),
            Parameter('realtime.priority', value=int(priority))])
        period_ns = int(round(1e9 / ctrl.cfg.values['control_rate']))
        executor = make_executor('events', ctx)
        executor.add_node(ctrl)
        deadline = time.monotonic() + 60.0
        pubs = ctrl.torque_publishers()
        start = ctrl.create_publisher(Empty, START_TOPIC, tp.LATCHED)
        hello = Hello(ctrl)
        while not (all(p.get_subscription_count() > 0 for p in pubs + [start])
                   and sink.said('ready') and ctrl.sub_pose[0].get_publisher_count() > 0
                   and feeder.said('ready') and hello.acked()):
            if time.monotonic() > deadline:
                raise RuntimeError('controller bench: the helpers did not match')
            executor.spin_once(timeout_sec=0.02)
        gc.callbacks.append(on_gc)
        psi0, wall0 = _cpu_pressure_us(), time.monotonic()
        start.publish(Empty())      # the feeder's first frame follows its arrival
        cpu = {}

        def watch():
            steps = ctrl.backend.steps
            if steps and 'cpu0' not in cpu:
                cpu['cpu0'], cpu['steps0'] = time.process_time(), steps
            if (feeder.said('end') or feeder.proc.poll() is not None) and not done.done():
                ctrl.check_timer.cancel()     # the stream ended by design: not a fault
                done.set_result(True)
        from rclpy.task import Future
        done = Future()
        timer = ctrl.create_timer(0.01, watch)
        executor.spin_until_future_complete(done, timeout_sec=frames / 240.0 + 90.0)
        cpu['cpu1'], cpu['steps1'] = time.process_time(), ctrl.backend.steps
        psi1, wall1 = _cpu_pressure_us(), time.monotonic()
        gc.callbacks.remove(on_gc)
        ctrl.destroy_timer(timer)
        # the last answers in flight
        end = time.monotonic() + 0.3
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
        executor.shutdown()
        fed = feeder.result(timeout=30)
    finally:
        if on_gc in gc.callbacks:
            gc.callbacks.remove(on_gc)
        if sink.proc.poll() is None:
            sink.proc.send_signal(signal.SIGINT)
        got = sink.result(timeout=30) or {'received': -1, 'cpu_s': float('nan')}
        for helper in (feeder, sink):
            helper.stop()
        if ctrl is not None:
            ctrl.destroy_node()
        rclpy.try_shutdown(context=ctx)
        if priority:        # the benchmark process's threads back to normal scheduling
            for tid in os.listdir('/proc/self/task'):
                try:
                    os.sched_setscheduler(int(tid), os.SCHED_OTHER, os.sched_param(0))
                except OSError:
                    pass
    lat = np.asarray(ctrl.latency_ns, float)[WARMUP_FRAMES:]
    comp = np.asarray(ctrl.compute_s, float)[WARMUP_FRAMES:] * 1e3
    answered = int(lat.size) + WARMUP_FRAMES
    late = int(np.sum(lat > period_ns)) + max(fed['frames'] - answered, 0)
    steps = max(cpu['steps1'] - cpu.get('steps0', 0), 1)
    lat_ms = lat * 1e-6
    why = attribute_stalls(np.load(trace), ctrl.stamps_ns, ctrl.queue_ns, ctrl.latency_ns,
                           period_ns, pauses, skip=WARMUP_FRAMES)
    psi = None if psi0 is None or psi1 is None else \
        100.0 * (psi1 - psi0) * 1e-6 / max(wall1 - wall0, 1e-9)
    return {'mode': f'controller N={n}' + (f', FIFO {priority}' if priority else ''),
            'executor': 'events',
            'torques': 'per_robot' if per_robot else 'fleet', 'frames': fed['frames'],
            'answered': answered,
            'late_pct': 100.0 * late / max(fed['frames'] - WARMUP_FRAMES, 1),
            'cpu_per_cycle_ms': 1e3 * (cpu['cpu1'] - cpu.get('cpu0', cpu['cpu1'])) / steps,
            'latency_p50_ms': float(np.percentile(lat_ms, 50)),
            'latency_p99_ms': float(np.percentile(lat_ms, 99)),
            'latency_max_ms': float(lat_ms.max()),
            'compute_p50_ms': float(np.percentile(comp, 50)),
            'sink_received': got['received'],
            'sink_cpu_s': got.get('cpu_s', float('nan')),
            'feeder_late_p99_ms': fed['feeder_late_p99_ms'],
            'feeder_own_p99_ms': fed['feeder_own_p99_ms'], 'feeder_slow': fed['feeder_slow'],
            'stale_events': ctrl.stale_events, 'gc_max_ms': max(
                [(b - a) * 1e-6 for a, b in pauses] or [0.0]),
            'cpu_wait_pct': float('nan') if psi is None else psi,
            **{k: v for k, v in why.items() if k != 'stalls'},
            'stalls': _worst_stalls(why['stalls'])}


def _worst_stalls(stalls, keep: int = 4) -> str:
    """The ``keep`` longest stalls of :func:`attribute_stalls` as text, in time order:
    ``start s: frames fr / worst ms cause``, and how many more there were."""
    worst = sorted(sorted(stalls, key=lambda s: (-s[1], -s[2]))[:keep])
    text = ' '.join(f'{t:g}s:{k}fr/{m:g}ms {c}' for t, k, m, c in worst)
    return text + (f' (+{len(stalls) - keep})' if len(stalls) > keep else '')


def main(smoke: bool | None = None, parts=('lockstep', 'realtime', 'controller')):
    """Return the benchmark table (list of row dicts); ``parts`` selects row groups."""
    import tempfile

    from pbc_formation.nodes.bringup import default_executor
    smoke = _env_smoke() if smoke is None else smoke
    ev = default_executor()
    executors = [ev] if smoke else list(dict.fromkeys([ev, 'single']))
    rows = []
    with tempfile.TemporaryDirectory(prefix='pbc_bench_') as tmp:
        if 'lockstep' in parts:
            if smoke:
                rows.append(_lockstep(ev, 1.0))
            else:
                rows.append(_lockstep(ev, None))            # auto: the fleet messages
                rows.append(_lockstep(ev, None, torques='per_robot', velocities='per_robot'))
                rows.append(_lockstep('single', None))
                cfg16 = fleet_config(16, tmp)
                for torques in ('per_robot', 'fleet'):
                    rows.append(_lockstep(ev, LOCKSTEP_16_S, cfg16, torques=torques))
        if 'realtime' in parts:
            for ex in executors:
                try:
                    rows.append(_realtime(ex, 1.0 if smoke else 10.0))
                except (FloatingPointError, ValueError) as exc:
                    if smoke:
                        raise
                    # the loop is only stable while the controller keeps up: on a machine
                    # loaded by other work a slow executor can fall frames behind
                    rows.append({'mode': 'realtime', 'executor': ex,
                                 'error': f'plant diverged ({exc})'})
            if not smoke:
                rows.append(_realtime(ev, 10.0, torques='fleet'))
                rows.append(_realtime_mocap_process(10.0))
        if 'controller' in parts:
            specs = [(16, 'fleet', 1)] if smoke else FLEET_ROWS
            for n, output, seconds, *prio in specs:
                rows.append(_controller_fleet(n, output, int(240 * seconds), tmp, *prio))
        if 'stalls' in parts:
            rows.extend(stall_runs(tmp, runs=1 if smoke else STALL_RUNS))
    return rows


def stall_runs(directory, runs: int = 10, seconds: float = 20.0) -> list[dict]:
    """Issue 18's target: ``runs`` consecutive runs of ``seconds`` each of N = 4 per-robot
    torques, N = 4 fleet and N = 100 fleet, default scheduling; one row per run, then per
    configuration the runs with no frame never answered."""
    rows, clean = [], {}
    for n, output in STALL_CONFIGS:
        for k in range(runs):
            row = _controller_fleet(n, output, int(240 * seconds), directory)
            row['run'] = k + 1
            rows.append(row)
            key = f'{row["mode"]} {row["torques"]}'
            clean[key] = clean.get(key, 0) + (row['frames'] == row['answered'])
    rows += [{'mode': f'{key}: runs with 0 never answered', 'run': f'{c} of {runs}'}
             for key, c in clean.items()]
    return rows


#: (robots, torque_output, seconds at 240 Hz[, SCHED_FIFO priority]) of the controller rows
FLEET_ROWS = [(4, 'per_robot', 10), (4, 'fleet', 10), (16, 'per_robot', 10), (16, 'fleet', 10),
              (64, 'per_robot', 10), (64, 'fleet', 10), (100, 'fleet', 20),
              (100, 'fleet', 20, 50)]   # the last: realtime.priority 50 (helpers too)
#: issue 18: (robots, torque_output) of the repeated runs (``stalls`` part, not in the default)
STALL_CONFIGS = [(4, 'per_robot'), (4, 'fleet'), (100, 'fleet')]
STALL_RUNS = 10
LOCKSTEP_16_S = 10.0      # simulated seconds of the 16-robot lock-step rows
WARMUP_FRAMES = 24        # the controller rows skip the first 0.1 s (imports, first calls)


if __name__ == '__main__':
    import sys

    from benchmarks.__main__ import format_table
    parts = tuple(sys.argv[1:]) or ('lockstep', 'realtime', 'controller')
    print(format_table(main(parts=parts)))
