"""The node benchmark runs (smoke mode: 1 s lock-step, 1 s real time, 1 s of the controller
node with 16 robots fed by a feeder process) and reports its table."""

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
    assert modes == ['lockstep N=4', 'realtime', 'controller N=16']
    lock, real, ctrl = rows
    assert lock['real_time_factor'] > 0 and lock['sim_s'] == 1.0
    assert lock['cpu_per_cycle_ms'] > 0
    assert real['frames'] > 100                     # ~240 frames in 1 s of real time
    assert 0 < real['latency_p50_ms'] <= real['latency_p99_ms']
    assert ctrl['torques'] == 'fleet' and ctrl['frames'] == 240
    assert ctrl['answered'] > 0 and ctrl['sink_received'] > 0     # the chain moved
    assert 0 <= ctrl['late_pct'] <= 100 and ctrl['cpu_per_cycle_ms'] > 0
    assert 'latency_p99_ms' in format_table(rows)
