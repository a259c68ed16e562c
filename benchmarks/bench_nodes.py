"""Node-suite benchmark: lock-step real-time factor and real-time pose-to-torque latency.

Rows:

* ``lockstep``: ``pbc-formation run --lockstep`` on config/thesis_sim.yaml (APBVC, U = 0.8,
  seed 0, the file's 30 s), per executor; real-time factor = simulated / wall time of the run
  (discovery and start-up excluded).
* ``realtime``: ``--realtime`` at the mocap rate (240 Hz, 4 robots, 10 s); latency = the
  controller's system-clock time when the wheel torques are published minus the stamp of
  the mocap frame they answer (the simulator stamps frames with the system clock in this
  mode), p50 / p99 / max over all frames; also the controller's compute time per frame
  (frame complete -> torques published).
* ``realtime, mocap process``: the simulator in its own process, as a mocap driver would
  be, and velocities differentiated from the poses (the thesis experiment's setting, no
  odometry); the controller and the drivers in the benchmark process.

Smoke mode (``main(smoke=True)`` or ``PBC_BENCH_SMOKE=1``) runs 1 s lock-step and 1 s real
time, for ``make test``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / 'config' / 'thesis_sim.yaml'


def _env_smoke() -> bool:
    return os.environ.get('PBC_BENCH_SMOKE', '').strip() not in ('', '0', 'false', 'no')


def _lockstep(executor: str, duration: float | None) -> dict:
    from pbc_formation.nodes.bringup import run_suite
    s, _ = run_suite(CONFIG, lockstep=True, duration=duration, executor=executor)
    return {'mode': 'lockstep', 'executor': executor, 'sim_s': s['duration'],
            'wall_s': s['wall_s'], 'real_time_factor': s['real_time_factor'],
            'converged': s['converged'], 't_conv_s': s['t_conv'] or float('nan')}


def _realtime(executor: str, duration: float) -> dict:
    import rclpy
    from rclpy.context import Context

    from pbc_formation.nodes.bringup import run_suite
    ctx = Context()
    rclpy.init(context=ctx, args=[])
    try:
        s, _, suite = run_suite(CONFIG, context=ctx, lockstep=False, duration=duration,
                                executor=executor, keep_suite=True)
        try:
            lat = np.asarray(suite.controller.latency_ns, float) * 1e-6
            comp = np.asarray(suite.controller.compute_s, float) * 1e3
        finally:
            suite.close()
    finally:
        rclpy.try_shutdown(context=ctx)
    lat = lat[5:] if lat.size > 10 else lat         # skip the first frames (warm-up)
    return {'mode': 'realtime', 'executor': executor, 'sim_s': s['duration'],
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


def main(smoke: bool | None = None):
    """Return the benchmark table (list of row dicts)."""
    from pbc_formation.nodes.bringup import default_executor
    smoke = _env_smoke() if smoke is None else smoke
    executors = [default_executor()] if smoke else list(dict.fromkeys(
        [default_executor(), 'single']))
    rows = []
    for ex in executors:
        rows.append(_lockstep(ex, 1.0 if smoke else None))
    for ex in executors:
        rows.append(_realtime(ex, 1.0 if smoke else 10.0))
    if not smoke:
        rows.append(_realtime_mocap_process(10.0))
    return rows


if __name__ == '__main__':
    from benchmarks.__main__ import format_table
    print(format_table(main()))
