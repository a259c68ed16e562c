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
  process (:mod:`benchmarks.mocap_feeder`); late-cycle fraction, CPU per cycle, latency.
  Target (issue 5): N = 100 with under 0.1 % late cycles.

Smoke mode (``main(smoke=True)`` or ``PBC_BENCH_SMOKE=1``) runs 1 s lock-step, 1 s real
time and 1 s of the controller with 16 robots on the fleet topic, for ``make test``.
"""

from __future__ import annotations

import os
from pathlib import Path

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


def _helper(*args):
    import subprocess
    import sys
    return subprocess.Popen([sys.executable, '-m', 'benchmarks.mocap_feeder', *args],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                            text=True)


def _controller_fleet(n: int, output: str, frames: int, directory, priority: int = 0) -> dict:
    """The controller node alone in this process (events executor), ``n`` robots, fed whole
    mocap frames at 240 Hz wall clock by a feeder process, its torques read by a sink
    process (the drivers' stand-in), velocities differentiated from the poses.

    Per frame: latency = system time when the torques are published - the frame's stamp
    (the feeder stamps at publication); late = latency > one period, or never answered;
    the first ``WARMUP_FRAMES`` (0.1 s) are not counted.
    CPU per cycle = this process's CPU time (all threads: executor, DDS) over the run /
    frames answered. Compute = frame complete -> torques published (controller node code).
    ``priority`` > 0: the controller's ``realtime.priority`` and the helpers' SCHED_FIFO
    priority (the mocap and the robots' drivers have machines of their own in the lab).
    ``feeder_slow``: frames whose stamp -> publish in the feeder alone took over a period.
    """
    import json
    import signal
    import time

    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter

    from pbc_formation.nodes import topics as tp
    from pbc_formation.nodes.bringup import make_executor
    from pbc_formation.nodes.controller import ControllerNode
    path = fleet_config(n, directory)
    per_robot, _ = tp.torque_mode(output, n)
    ctx = Context()
    rclpy.init(context=ctx, args=[])
    # both helpers start at once (their imports overlap); the feeder waits for the
    # controller's subscription and the sink's match is awaited below before frame 0 matters
    prio = ['--priority', str(priority)]
    sink = _helper('sink', '--config', str(path), '--topics',
                   'per_robot' if per_robot else 'fleet', *prio)
    feeder = _helper('feed', '--config', str(path), '--frames', str(frames), *prio)
    ctrl = None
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
        while not all(p.get_subscription_count() > 0 for p in pubs):
            if time.monotonic() > deadline:
                raise RuntimeError('controller bench: the sink did not subscribe')
            executor.spin_once(timeout_sec=0.05)
        cpu = {}

        def watch():
            steps = ctrl.backend.steps
            if steps and 'cpu0' not in cpu:
                cpu['cpu0'], cpu['steps0'] = time.process_time(), steps
            if feeder.poll() is not None and not done.done():
                done.set_result(True)
        from rclpy.task import Future
        done = Future()
        timer = ctrl.create_timer(0.05, watch)
        executor.spin_until_future_complete(done, timeout_sec=frames / 240.0 + 90.0)
        cpu['cpu1'], cpu['steps1'] = time.process_time(), ctrl.backend.steps
        ctrl.destroy_timer(timer)
        # the last answers in flight
        end = time.monotonic() + 0.3
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
        executor.shutdown()
        fed = json.loads(feeder.communicate(timeout=30)[0].strip().splitlines()[-1])
    finally:
        sink.send_signal(signal.SIGINT)
        try:
            got = json.loads(sink.communicate(timeout=30)[0].strip().splitlines()[-1])
        except (ValueError, IndexError):
            got = {'received': -1}
        for proc in (feeder, sink):
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.wait(timeout=10)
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
            'feeder_late_p99_ms': fed['feeder_late_p99_ms'],
            'feeder_own_p99_ms': fed['feeder_own_p99_ms'], 'feeder_slow': fed['feeder_slow']}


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
    return rows


#: (robots, torque_output, seconds at 240 Hz[, SCHED_FIFO priority]) of the controller rows
FLEET_ROWS = [(4, 'per_robot', 10), (4, 'fleet', 10), (16, 'per_robot', 10), (16, 'fleet', 10),
              (64, 'per_robot', 10), (64, 'fleet', 10), (100, 'fleet', 20),
              (100, 'fleet', 20, 50)]   # the last: realtime.priority 50 (helpers too)
LOCKSTEP_16_S = 10.0      # simulated seconds of the 16-robot lock-step rows
WARMUP_FRAMES = 24        # the controller rows skip the first 0.1 s (imports, first calls)


if __name__ == '__main__':
    import sys

    from benchmarks.__main__ import format_table
    parts = tuple(sys.argv[1:]) or ('lockstep', 'realtime', 'controller')
    print(format_table(main(parts=parts)))
