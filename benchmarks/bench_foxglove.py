"""Foxglove server benchmark: the controller's pose-to-torque latency with and without a
connected Foxglove client subscribed to every topic, side by side in one run.

Each row is ``pbc-formation run --realtime`` on config/thesis_sim.yaml (4 robots, 240 Hz,
APBVC, U = 0.8) for ``DURATION_S`` seconds, once without a server and once with
``--foxglove 127.0.0.1:<free port>`` (the bridge process it starts) and Foxglove's own npm
client (test/foxglove_js/client.js, ``@foxglove/ws-protocol``) connected and subscribed to
every advertised channel for the whole run; ``PAIRS`` pairs, the order alternating
(without-with, with-without) so that load on the machine hits both alike. Latency: the
controller's system-clock time when the wheel torques are published minus the stamp of the
mocap frame they answer, over the frames after the first ``SKIP_S`` seconds (the client
connects and subscribes meanwhile); p50 / p99 / max, and the p50 and p99 ratios
with / without of each pair (target: p99 within 10 %).
"""

from __future__ import annotations

from pathlib import Path
import socket
import threading
import time

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / 'config' / 'thesis_sim.yaml'
DURATION_S = 20.0
SKIP_S = 5.0
PAIRS = 2


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


def _connect_client(port: int, hold_s: float, out: dict) -> None:
    """Wait (bounded) for the server, then run the client subscribed to every channel."""
    from benchmarks.foxglove_client import run_client
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline:
        try:
            with socket.create_connection(('127.0.0.1', port), timeout=1.0):
                break
        except OSError:
            time.sleep(0.05)
    out['report'] = run_client({
        'url': f'ws://127.0.0.1:{port}', 'expectTopics': ['/mocap/poses', '/formation/energy'],
        'decode': [], 'minMessages': 0, 'parameters': False, 'timeoutMs': 30000,
        'holdMs': int(hold_s * 1000)}, timeout_s=hold_s + 60)


def _run(with_client: bool) -> dict:
    import rclpy
    from rclpy.context import Context

    from pbc_formation.nodes.bringup import run_suite
    ctx = Context()
    rclpy.init(context=ctx, args=[])
    client = {}
    thread = None
    foxglove = None
    if with_client:
        port = _free_port()
        foxglove = ('127.0.0.1', port)
        thread = threading.Thread(target=_connect_client, args=(port, DURATION_S + 5, client),
                                  daemon=True)
        thread.start()
    try:
        s, _, suite = run_suite(CONFIG, context=ctx, lockstep=False, duration=DURATION_S,
                                keep_suite=True, foxglove=foxglove)
        try:
            lat = np.asarray(suite.controller.latency_ns, float) * 1e-6
        finally:
            suite.close()        # stops the server: the client ends
    finally:
        rclpy.try_shutdown(context=ctx)
    if thread is not None:
        thread.join(timeout=90)
    lat = lat[int(SKIP_S * 240):]
    row = {'mode': 'realtime N=4', 'foxglove client': 'subscribed to all' if with_client
           else 'none', 'frames': int(lat.size),
           'latency_p50_ms': float(np.percentile(lat, 50)),
           'latency_p99_ms': float(np.percentile(lat, 99)),
           'latency_max_ms': float(lat.max()), 'real_time_factor': s['real_time_factor']}
    if with_client:
        report = client.get('report') or {}
        row['client_messages'] = sum((report.get('counts') or {}).values())
        row['client_channels'] = len(report.get('channels') or [])
        if report.get('error') not in (None, 'closed'):    # closed: the run ended first
            row['client_error'] = report['error']
    return row


def main():
    """Return the benchmark table (list of row dicts)."""
    rows = []
    for k in range(PAIRS):
        first = k % 2 == 1          # alternate the order: without-with, with-without, ...
        pair = [_run(first), _run(not first)]
        without, with_client = sorted(pair, key=lambda r: r['foxglove client'] != 'none')
        with_client['p99_ratio'] = with_client['latency_p99_ms'] / without['latency_p99_ms']
        with_client['p50_ratio'] = with_client['latency_p50_ms'] / without['latency_p50_ms']
        rows += pair
    return rows


if __name__ == '__main__':
    from benchmarks.__main__ import format_table
    print(format_table(main()))
