"""Recorder throughput: the highest message rate it records without loss on this machine.

The recorder runs as its own process (``pbc_formation.cli.recorder_main``, as
``ros2 run pbc_formation recorder`` would); this process publishes pre-serialized
geometry_msgs/PoseStamped messages (raw bytes, reliable, keep-last 1000) on ``TOPICS`` topics,
round-robin, at a target total rate for ``SECONDS`` s, waits, stops the recorder with SIGINT and
counts the bag. A rate is loss-free when the bag holds every published message.

Environment: ``PBC_BENCH_SMOKE=1`` runs one short low rate (for the test suite);
``PBC_BENCH_RATES`` (comma-separated msg/s) and ``PBC_BENCH_SECONDS`` override the sweep.
"""

from __future__ import annotations

import os
from pathlib import Path
import signal
import subprocess
import sys
import tempfile
import time

TOPICS = 4
RATES = (1000, 2000, 5000, 7500, 10000, 15000, 20000)
SECONDS = 5.0


def _measure(rate: float, seconds: float, workdir: Path, index: int) -> dict:
    import rclpy
    from geometry_msgs.msg import PoseStamped
    from rclpy.qos import QoSProfile
    from rclpy.serialization import serialize_message

    from pbc_formation.bag.reader import BagReader

    out = workdir / f'rate_{index}'
    names = [f'bench{k}/pose' for k in range(TOPICS)]
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx, args=[])
    proc = None
    try:
        node = rclpy.create_node(f'bench_pub_{os.getpid()}', context=ctx)
        pubs = [node.create_publisher(PoseStamped, n, QoSProfile(depth=1000)) for n in names]
        proc = subprocess.Popen(
            [sys.executable, '-c', 'import sys; from pbc_formation.cli import recorder_main; '
             'sys.exit(recorder_main())', '-o', str(out), '--topics'] + ['/' + n for n in names],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=dict(os.environ))
        deadline = time.monotonic() + 30.0
        while not all(p.get_subscription_count() > 0 for p in pubs):
            if time.monotonic() > deadline:
                raise RuntimeError('the recorder did not subscribe within 30 s')
            time.sleep(0.01)
        time.sleep(0.3)
        msg = PoseStamped()
        msg.header.frame_id = 'world'
        payload = serialize_message(msg)
        total = int(rate * seconds)
        t0 = time.perf_counter()
        for k in range(total):
            pubs[k % TOPICS].publish(payload)
            if k % 50 == 0:
                delay = t0 + k / rate - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
        achieved = total / (time.perf_counter() - t0)
        time.sleep(1.5)   # let the recorder drain its queues
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=60)
        with BagReader(out) as reader:
            recorded = sum(t.count for t in reader.topics.values())
        node.destroy_node()
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait()
        rclpy.try_shutdown(context=ctx)
    return {'target msg/s': int(rate), 'published msg/s': round(achieved),
            'published': total, 'recorded': recorded, 'lost': total - recorded,
            'loss-free': recorded == total}


def main() -> list[dict]:
    smoke = os.environ.get('PBC_BENCH_SMOKE') == '1'
    rates = [float(r) for r in os.environ.get('PBC_BENCH_RATES', '').split(',') if r] or (
        [500.0] if smoke else list(RATES))
    seconds = float(os.environ.get('PBC_BENCH_SECONDS', 1.0 if smoke else SECONDS))
    from pbc_formation.nodes.dds import apply_policy
    apply_policy()     # DDS on this host only unless the user opted in
    os.environ.setdefault('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')
    rows = []
    with tempfile.TemporaryDirectory(prefix='bench_recorder_') as tmp:
        for i, rate in enumerate(rates):
            rows.append(_measure(rate, seconds, Path(tmp), i))
            if not smoke and not rows[-1]['loss-free'] and len(rows) > 1 and \
                    not rows[-2]['loss-free']:
                break   # two lossy rates in a row: the limit is found
    best = max((r['target msg/s'] for r in rows if r['loss-free']), default=0)
    print(f'highest loss-free rate: {best} msg/s ({TOPICS} topics, {seconds:g} s per rate; '
          'target 10,000 msg/s)')
    return rows


if __name__ == '__main__':
    from benchmarks.__main__ import format_table
    print(format_table(main()))
