"""Recorder and replay: throughput, the cost of ``run --record``, replay timekeeping.

Rows (issue 18; the figures before it in ``previous``):

* ``record/no-record`` (``part=lockstep``): ``run_suite`` lock-step, config/thesis_sim.yaml,
  ``LOCKSTEP_S`` s, with and without ``record``, alternating in this one run, ``REPEATS``
  pairs; real-time factors and CPU time of each (the suite's process, the bag writer's
  child process, both), and their ratios (speed, target >= 0.85; CPU time without / with).
* ``throughput`` (``part=throughput``): the highest loss-free rate of the recorder in its own
  process (below).
* ``replay`` (``part=replay``): a bag recorded as ``make demo`` does (lock-step, the config's
  30 s) replayed whole at ``REPLAY_RATES`` in log time and at rate 1 with ``sim_time``
  (no subscriber: the replayer's own timekeeping); wall time against the bag's duration /
  rate (target within 2 %), lag (actual minus scheduled publish time) p50 / p99 / max
  (target p99 < 2 ms at rate 1).

Throughput: the recorder runs as its own process (``pbc_formation.cli.recorder_main``, as
``ros2 run pbc_formation recorder`` would); this process publishes pre-serialized
geometry_msgs/PoseStamped messages (raw bytes through the publisher handle, as the suite's nodes
do; reliable, keep-last 1000) on ``TOPICS`` topics,
round-robin, at a target total rate for ``SECONDS`` s, waits, stops the recorder with SIGINT and
counts the bag. A rate is loss-free when the bag holds every published message. Before the
SIGINT, the CPU time so far of the recorder's process and of its writer process (from /proc).

Environment: ``PBC_BENCH_SMOKE=1`` runs one short low rate (for the test suite);
``PBC_BENCH_RATES`` (comma-separated msg/s) and ``PBC_BENCH_SECONDS`` override the sweep;
``PBC_BENCH_PARTS`` (comma-separated: lockstep, throughput, replay) selects row groups;
``PBC_BENCH_BASELINE=DIR`` records with the recorder of the checkout DIR (throughput rows).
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
RATES = (5000, 10000, 20000, 30000, 40000, 50000, 60000)
SECONDS = 5.0
ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / 'config' / 'thesis_sim.yaml'
LOCKSTEP_S = 20.0
REPEATS = 5     # pairs: the median of 5 rides out a loaded machine better than of 3
REPLAY_RATES = (1.0, 2.0, 4.0, 8.0)
# the stand-alone recorder's entry point; a PBC_BENCH_BASELINE checkout from before the
# parsers moved to cli.py has it in nodes/recorder.py
RECORDER_MAIN = ('import sys\ntry:\n    from pbc_formation.cli import recorder_main as main\n'
                 'except ImportError:\n    from pbc_formation.nodes.recorder import main\n'
                 'sys.exit(main())')
#: before issue 18 (idle 2-core machine, main at the time); after its second round (load
#: 1.1-1.3) for the recorder rows
PREVIOUS = {'record/no-record': 'median 0.72 (writer thread, idle machine; before issue 18: '
                                '2.82x / 4.66x = 0.61)',
            'throughput': '30,000 msg/s (executor callbacks; before issue 18: 20,000)',
            'replay': '--sim-time 5 s of bag time in 6.8 s (+36 %); log time --rate 4: '
                      '7.09 s in 2.62 s instead of 1.77 s (+48 %); no warning'}


def _recorder_env() -> tuple[dict, str | None]:
    """The recorder process's environment and directory; ``PBC_BENCH_BASELINE=DIR`` runs the
    recorder of another checkout (from DIR, its package first), for a side-by-side
    comparison."""
    env = dict(os.environ)
    base = env.pop('PBC_BENCH_BASELINE', '') or None
    if base:
        env['PYTHONPATH'] = os.pathsep.join([base] + [p for p in [env.get('PYTHONPATH')] if p])
    return env, base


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
        env, cwd = _recorder_env()
        proc = subprocess.Popen(
            [sys.executable, '-c', RECORDER_MAIN, '-o', str(out), '--topics'] +
            ['/' + n for n in names],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, cwd=cwd)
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
        raw = [p.handle.publish_raw for p in pubs]     # as the suite's nodes publish
        t0 = time.perf_counter()
        for k in range(total):
            raw[k % TOPICS](payload)
            if k % 50 == 0:
                delay = t0 + k / rate - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
        achieved = total / (time.perf_counter() - t0)
        time.sleep(1.5)   # let the recorder drain its queues
        cpu = _cpu_s(proc.pid)
        children = open(f'/proc/{proc.pid}/task/{proc.pid}/children').read().split()
        writer_cpu = sum(_cpu_s(int(pid)) for pid in children)    # the writer process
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
            'loss-free': recorded == total, 'recorder_cpu_s': cpu, 'writer_cpu_s': writer_cpu}


def _cpu_s(pid: int) -> float:
    """CPU time [s] (user + system) of process ``pid`` so far."""
    fields = open(f'/proc/{pid}/stat').read().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def _lockstep_run(record) -> dict:
    """One lock-step run (``record``: a bag directory or None): its row. ``cpu_s`` is the
    suite's process, ``writer_cpu_s`` the bag writer's child process (``run --record``
    writes the bag in a process of its own, on the other core), ``cpu_all_s`` both."""
    import rclpy

    from pbc_formation.nodes.bringup import run_suite
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx, args=[])
    try:
        s, _, suite = run_suite(CONFIG, context=ctx, lockstep=True, duration=LOCKSTEP_S,
                                record=None if record is None else str(record),
                                keep_suite=True)
        writer = suite.recorder.writer if suite.recorder is not None else None
        suite.close()
    finally:
        rclpy.try_shutdown(context=ctx)
    child = getattr(writer, 'child_cpu_s', None) or 0.0
    return {'row': 'lockstep', 'record': record is not None, 'sim_s': s['duration'],
            'wall_s': s['wall_s'], 'real_time_factor': s['real_time_factor'],
            'cpu_s': s['cpu_s'], 'writer_cpu_s': child, 'cpu_all_s': s['cpu_s'] + child}


def _lockstep_pair(tmp: Path, i: int) -> list[dict]:
    """One lock-step run without, then one with ``record``: their rows and the ratio."""
    rows = [_lockstep_run(None), _lockstep_run(tmp / f'lockstep_{i}')]
    plain, rec = rows
    return rows + [{'row': 'record/no-record', 'pair': i,
                    'speed_ratio': rec['real_time_factor'] / plain['real_time_factor'],
                    'cpu_ratio': plain['cpu_s'] / rec['cpu_s'],
                    'cpu_all_ratio': plain['cpu_all_s'] / rec['cpu_all_s'],
                    'previous': PREVIOUS['record/no-record']}]


def _replay_rows(tmp: Path) -> list[dict]:
    """A ``make demo`` bag (lock-step, the config's duration, recorded) replayed whole."""
    import rclpy

    from pbc_formation.nodes.bringup import run_suite
    from pbc_formation.nodes.replay import Replayer
    bag = tmp / 'demo_bag'
    run_suite(CONFIG, lockstep=True, record=str(bag))
    rows = []
    for rate, sim_time in [(r, False) for r in REPLAY_RATES] + [(1.0, True)]:
        ctx = rclpy.context.Context()
        rclpy.init(context=ctx, args=[])
        try:
            rep = Replayer(bag, rate=rate, sim_time=sim_time, context=ctx)
            try:
                stats = rep.play()
            finally:
                rep.destroy_node()
        finally:
            rclpy.try_shutdown(context=ctx)
        n = sum(stats.counts.values())
        ideal = stats.bag_seconds / rate
        lags = stats.lags
        rows.append({'row': 'replay', 'time': 'sim' if sim_time else 'log', 'rate': rate,
                     'messages': n, 'msg/s': round(n / stats.wall_seconds),
                     'bag_s': stats.bag_seconds, 'wall_s': stats.wall_seconds,
                     'error_%': 100 * (stats.wall_seconds - ideal) / ideal,
                     'lag_p50_ms': 1e3 * lags.quantile(0.5),
                     'lag_p99_ms': 1e3 * lags.quantile(0.99), 'lag_max_ms': 1e3 * lags.max,
                     'keeps_time': abs(stats.wall_seconds - ideal) <= 0.02 * ideal,
                     'previous': PREVIOUS['replay'] if rate in (1.0, 4.0) else ''})
    best = max((r['rate'] for r in rows if r['time'] == 'log' and r['keeps_time']),
               default=0)
    print(f'highest replay rate keeping time (log time, within 2 %): {best:g}')
    return rows


def main() -> list[dict]:
    smoke = os.environ.get('PBC_BENCH_SMOKE') == '1'
    parts = [p for p in os.environ.get('PBC_BENCH_PARTS', '').split(',') if p] or (
        ['throughput'] if smoke else ['lockstep', 'throughput', 'replay'])
    rates = [float(r) for r in os.environ.get('PBC_BENCH_RATES', '').split(',') if r] or (
        [500.0] if smoke else list(RATES))
    seconds = float(os.environ.get('PBC_BENCH_SECONDS', 1.0 if smoke else SECONDS))
    from pbc_formation.nodes.dds import apply_policy
    apply_policy()     # DDS on this host only unless the user opted in
    os.environ.setdefault('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')
    rows = []
    with tempfile.TemporaryDirectory(prefix='bench_recorder_') as tmp:
        if 'lockstep' in parts:
            for i in range(REPEATS):
                rows.extend(_lockstep_pair(Path(tmp), i))
            ratios = sorted(r['speed_ratio'] for r in rows if r['row'] == 'record/no-record')
            cpu = sorted(r['cpu_ratio'] for r in rows if r['row'] == 'record/no-record')
            both = sorted(r['cpu_all_ratio'] for r in rows if r['row'] == 'record/no-record')
            print(f'record / no record speed: median {ratios[len(ratios) // 2]:.2f} of '
                  f'{len(ratios)} pairs (target 0.85); CPU time without / with: median '
                  f'{cpu[len(cpu) // 2]:.2f} (the suite\'s process), '
                  f'{both[len(both) // 2]:.2f} (with the writer process); load average '
                  f'{os.getloadavg()[0]:.1f}')
        if 'throughput' in parts:
            found = []
            for i, rate in enumerate(rates):
                found.append(_measure(rate, seconds, Path(tmp), i))
                if not smoke and not found[-1]['loss-free'] and len(found) > 1 and \
                        not found[-2]['loss-free']:
                    break   # two lossy rates in a row: the limit is found
            best = max((r['target msg/s'] for r in found if r['loss-free']), default=0)
            print(f'highest loss-free rate: {best} msg/s ({TOPICS} topics, {seconds:g} s per '
                  f'rate; target 50,000 msg/s; before: {PREVIOUS["throughput"]})')
            rows.extend(found)
        if 'replay' in parts:
            rows.extend(_replay_rows(Path(tmp)))
    return rows


if __name__ == '__main__':
    from benchmarks.__main__ import format_table
    print(format_table(main()))
