"""The node benchmark runs (smoke mode: 1 s lock-step, 1 s real time) and reports its table."""

from pathlib import Path
import sys

ROOT = Path(__file__).resolve().parents[1]


def test_bench_nodes_smoke():
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    from benchmarks import bench_nodes
    from benchmarks.__main__ import format_table
    rows = bench_nodes.main(smoke=True)
    modes = [r['mode'] for r in rows]
    assert modes == ['lockstep', 'realtime']
    lock, real = rows
    assert lock['real_time_factor'] > 0 and lock['sim_s'] == 1.0
    assert real['frames'] > 100                     # ~240 frames in 1 s of real time
    assert 0 < real['latency_p50_ms'] <= real['latency_p99_ms']
    assert 'latency_p99_ms' in format_table(rows)
