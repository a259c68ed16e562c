"""Foxglove server benchmark: the controller's pose-to-torque latency with and without a
connected Foxglove client subscribed to every topic, and the noise floor of that comparison.

One ``--realtime`` suite (config/thesis_sim.yaml: 4 robots, 240 Hz, APBVC, U = 0.8, without
the practical stop so that the control law runs the whole time) runs in this process, as
``pbc-formation run`` would, on the default executor, with no real-time priority (the
scheduling users get) and, unless ``--pin CPU`` is given, on any CPU. While it runs, a
scheduler thread measures ``BLOCKS`` blocks of three windows of ``WINDOW_S`` seconds:

* ``none``: no Foxglove server (as ``run`` without ``--foxglove``);
* ``client``: the bridge process that ``run --foxglove`` starts
  (:class:`~pbc_formation.nodes.foxglove.BridgeProcess`, the same code, fed at the suite's
  publishers: :class:`~pbc_formation.nodes.foxglove.Feed`) with Foxglove's own
  npm client (test/foxglove_js/client.js, ``@foxglove/ws-protocol``) connected and
  subscribed to every channel it serves (the benchmark waits until every suite topic is
  advertised before the client subscribes);
* ``none2``: no server again, a second reference.

The order of the three rotates from block to block (none/client/none2,
client/none2/none, none2/none/client, ...), so that each kind takes each position equally
often. Each window starts ``SETTLE_S`` after its transition is complete (server listening
and the client's subscriptions matched at the suite's publishers, or the server's readers
gone) and covers the frames stamped inside it. Latency: the controller's system-clock time
when the wheel torques are published minus the stamp of the mocap frame they answer.

Per block: the ratio of p99 (and p50) of ``client`` to ``none`` (the effect), and of
``none2`` to ``none`` (the noise floor: the same ratio when nothing differs). The summary
gives the median and the range over the blocks of each, and the ratio of the p99 of all
frames of a kind pooled. Target (issue 16): p99 with the client within 10 % of without; a
reader tells a 10 % effect from noise by comparing the effect's ratios with the noise
floor's. Beside the latency, the CPU time of this process per frame (all its threads; the
suite's work, nearly independent of other load on the machine), of the bridge process
and of the client over each window, the executor thread's CPU time per frame in the
simulator's frame tick and in the controller's frame callback (the pose-to-torque path),
and the load average at each window's start and end (the machine is shared).

``--layout``: a fourth kind, ``layout``, the client subscribed only to the topics of
config/foxglove_layout.json. ``--dds``: a kind ``dds``, the client on a bridge that is not
fed and subscribes to every topic over DDS (as ``pbc-formation bridge`` serving a suite in
another process, and ``run --foxglove`` before the feed). ``--keep-bridge``: one bridge
process for the whole run (two with ``--dds``; ``none``: the server running with no client),
so that windows can be short and many.
``--pin CPU``: this process's threads on one CPU.

``python -m benchmarks foxglove`` (defaults) or ``python -m benchmarks.bench_foxglove
[--blocks N] [--window S] [--layout] [--dds] [--keep-bridge] [--pin CPU]``.
"""

from __future__ import annotations

import argparse
import collections
import os
from pathlib import Path
import socket
import tempfile
import threading
import time

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / 'config' / 'thesis_sim.yaml'
BLOCKS = 6
WINDOW_S = 15.0
SETTLE_S = 2.0
LEAD_S = 5.0                 # after the start: discovery, the formation's first transient
KINDS = ('none', 'client', 'none2')
LAYOUT_KIND = 'layout'      # --layout: a fourth window, the client on the layout's topics
DDS_KIND = 'dds'            # --dds: the client on a bridge served over DDS (not fed)
CLIENT_KINDS = ('client', LAYOUT_KIND, DDS_KIND)
WATCHED = ('/formation/markers', '/clock')   # read by nothing in the suite: the client's
LAYOUT = ROOT / 'config' / 'foxglove_layout.json'
TARGET = 1.10
MATCH_TIMEOUT_S = 30.0
HOLD_MARGIN_S = 2.0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


def _no_stop_config(directory: Path) -> Path:
    """config/thesis_sim.yaml without the practical stop (as test_foxglove's run)."""
    import yaml
    params = yaml.safe_load(CONFIG.read_text())
    params['/**']['ros__parameters']['time_varying']['phi_stop'] = 1e-200
    out = directory / 'no_stop.yaml'
    out.write_text(yaml.safe_dump(params))
    return out


def _cpu_s(pid: int) -> float:
    """utime + stime of a process [s] (0 when it is gone)."""
    try:
        fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def _served(node) -> set:
    """The suite topics a bridge serves by default (the filter of FoxgloveBridge), as
    ``node`` sees the graph."""
    from pbc_formation.nodes.foxglove import served_topics
    from pbc_formation.nodes.recorder import is_suite_topic
    table = served_topics()
    return {name for name, types in node.get_topic_names_and_types()
            if len(types) == 1 and is_suite_topic(name, types[0], table) and
            node.count_publishers(name) > 0}


def _layout_topics(served) -> list[str]:
    """The served topics that config/foxglove_layout.json's panels show (what the app
    subscribes to with that layout)."""
    import re
    named = set(re.findall(r'"(/[A-Za-z0-9_/]+)[."]', LAYOUT.read_text()))
    return sorted(t for t in served if t in named)


class _Probe:
    """CPU time of the executor thread in a node's method (an instance attribute wrapping
    it: the callers that look it up on the node go through it) and the number of calls."""

    def __init__(self, node, name: str):
        self.cpu_s, self.calls = 0.0, 0
        inner = getattr(node, name)
        clock = time.thread_time

        def probe(*args):
            t0 = clock()
            try:
                return inner(*args)
            finally:
                self.cpu_s += clock() - t0
                self.calls += not args or args[0] is not None    # a frame (not None)
        setattr(node, name, probe)

    def read(self) -> tuple:
        return self.cpu_s, self.calls


def _probes(suite) -> dict:
    """The pose-to-torque path on the executor thread, per frame: ``tick`` the simulator's
    frame (plant step, the frame's messages; SimulatorNode._advance from its timer), ``ctrl``
    the controller's frame (control step, torques, its outputs; ControllerNode._process)."""
    return {'tick': _Probe(suite.simulator, '_advance'),
            'ctrl': _Probe(suite.controller, '_process')}


def _wait(predicate, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise RuntimeError(f'bench_foxglove: {what} within {timeout_s:g} s')
        time.sleep(0.05)


class _Schedule:
    """The scheduler thread: the windows of every block, then the end of the run."""

    def __init__(self, controller, clock, finish, blocks: int, window_s: float, affinity,
                 kinds=KINDS, keep_bridge: bool = False, nodes=(), probes=None):
        self.controller = controller    # the controller node (in this process)
        self.nodes = list(nodes)        # the suite's nodes: a fed bridge taps them
        self.dds_bridge = None          # --keep-bridge --dds: the bridge not fed
        self.probes = probes or {}      # name -> _Probe
        self.clock = clock              # the simulator's /clock publisher, if in this process
        self.finish = finish            # ends the run
        self.keep_bridge = keep_bridge  # one bridge for the run; windows differ by the client
        self.bridge = None
        self.kinds = tuple(kinds)
        self.blocks = blocks
        self.window_s = window_s
        self.windows = []        # dicts: block, kind, t0_ns, t1_ns, load, cpu, client
        self.error = None
        self.affinity = affinity        # the CPUs of the processes it starts
        self.thread = threading.Thread(target=self._main, name='bench-schedule', daemon=True)

    def _readers(self) -> int:
        """The bridge's readers matched at publishers nothing in this process reads (the
        markers; /clock when the simulator is here): 0, 1 or 2."""
        n = int(self.controller.pub_markers.get_subscription_count() > 0)
        return n + int(self.clock is not None and self.clock.get_subscription_count() > 0)

    def _remote_readers(self) -> bool:
        return self._readers() == 1 + (self.clock is not None)

    def _fed(self, bridge) -> int:
        """The watched topics a client of the fed ``bridge`` listens to: 0, 1 or 2."""
        return sum(bridge.feed.listening(t) for t in WATCHED[:1 + (self.clock is not None)])

    def _bridge(self, dds: bool):
        from pbc_formation.nodes.foxglove import BridgeProcess
        bridge = BridgeProcess('127.0.0.1', _free_port())
        if not dds:
            bridge.tap(self.nodes)      # as run --foxglove
        return bridge

    def _main(self) -> None:
        # the processes this thread starts are not pinned (--pin pins the suite's threads)
        os.sched_setaffinity(0, self.affinity)
        try:
            _wait(lambda: len(self.controller.latency_ns) > 0, 60.0,
                  'no frame answered')
            time.sleep(LEAD_S)
            if self.keep_bridge:
                self.bridge = self._bridge(dds=False)
                if DDS_KIND in self.kinds:
                    self.dds_bridge = self._bridge(dds=True)
                time.sleep(LEAD_S)        # its start-up (imports, discovery) is done
            for b in range(self.blocks):
                k = b % len(self.kinds)
                for kind in self.kinds[k:] + self.kinds[:k]:
                    self.windows.append(self._window(b, kind))
        except Exception as exc:  # noqa: BLE001 -- reported by main()
            self.error = exc
        finally:
            for bridge in (self.bridge, self.dds_bridge):
                if bridge is not None:
                    bridge.close()
            self.finish()

    def _window(self, block: int, kind: str) -> dict:
        from benchmarks.foxglove_client import start_client
        bridge = client = None
        out = {'block': block + 1, 'kind': kind}
        dds = kind == DDS_KIND
        kept = self.dds_bridge if dds else self.bridge
        try:
            if kind in CLIENT_KINDS:
                expected = sorted(_served(self.controller))
                wanted = _layout_topics(expected) if kind == LAYOUT_KIND else expected
                # kept bridge: the client leaves by itself HOLD_MARGIN_S after the window
                # (its report tells what it got); else the bridge's end ends it
                hold = self.window_s + SETTLE_S + (HOLD_MARGIN_S if self.keep_bridge else 60)
                bridge = kept or self._bridge(dds)
                client = start_client({
                    'url': bridge.url, 'expectTopics': expected, 'subscribe': wanted,
                    'decode': [], 'minMessages': 0, 'parameters': False, 'timeoutMs': 30000,
                    'holdMs': int(hold * 1000)})
                # markers: subscribed in all, read by nothing in this process; /clock
                # too with every topic (fed: the feed says so, DDS: the readers matched)
                full = 1 if kind == LAYOUT_KIND else 1 + (self.clock is not None)
                _wait((lambda: self._readers() >= full) if dds else
                      (lambda: self._fed(bridge) >= full), MATCH_TIMEOUT_S,
                      'the client\'s subscriptions did not reach the suite')
                out['channels'] = len(wanted)
            else:
                _wait(lambda: self._readers() == 0 and not any(
                    self._fed(b) for b in (self.bridge, self.dds_bridge) if b is not None),
                    MATCH_TIMEOUT_S, 'the bridge\'s readers did not go')
            time.sleep(SETTLE_S)
            others = [p.pid for p in (bridge and bridge.proc, client) if p is not None]
            load0, cpu0, ocpu0 = os.getloadavg()[0], time.process_time(), \
                [_cpu_s(p) for p in others]
            probe0 = {k: p.read() for k, p in self.probes.items()}
            out['t0_ns'] = time.time_ns()
            time.sleep(self.window_s)
            out['t1_ns'] = time.time_ns()
            out['cpu_s'] = time.process_time() - cpu0
            for k, p in self.probes.items():
                (c1, n1), (c0, n0) = p.read(), probe0[k]
                out[f'{k}_ms'] = 1e3 * (c1 - c0) / max(n1 - n0, 1)
            ocpu = [_cpu_s(p) - c for p, c in zip(others, ocpu0)]
            if bridge is not None:
                out['bridge_cpu'] = ocpu[0] / self.window_s
                out['client_cpu'] = ocpu[1] / self.window_s
            out['load'] = (load0, os.getloadavg()[0])
        finally:
            if bridge is not None and bridge is not kept:
                bridge.close()        # the client ends with the connection
            if client is not None:
                import json
                try:
                    stdout, _ = client.communicate(timeout=60)
                    report = json.loads(stdout.strip().splitlines()[-1])
                except Exception:  # noqa: BLE001 -- a lost report: the count stays unknown
                    client.kill()
                    client.wait()
                    report = {}
                out['client_messages'] = sum((report.get('counts') or {}).values())
                out['client_subscribed'] = len(report.get('counts') or {})
        return out


def _keep_every_frame(ctrl) -> None:
    """Every frame of the run kept (the node keeps the newest 100,000)."""
    ctrl.stamps_ns = collections.deque(maxlen=None)
    ctrl.latency_ns = collections.deque(maxlen=None)


def _frames(ctrl):
    n = min(len(ctrl.stamps_ns), len(ctrl.latency_ns))
    return (np.asarray(list(ctrl.stamps_ns)[:n], np.int64),
            np.asarray(list(ctrl.latency_ns)[:n], float) * 1e-6)


def _run_suite(config, ctx, total, schedule):
    """The one-process suite (``run --realtime``)."""
    from pbc_formation.nodes.bringup import Suite
    suite = Suite(config, ctx, lockstep=False, overrides={'duration': total})
    try:
        _keep_every_frame(suite.controller)
        done = suite.simulator.done

        def finish():
            if not done.done():
                done.set_result(None)     # ends Suite.run
        sched = schedule(suite.controller, suite.simulator.pub_clock, finish, suite.nodes,
                         _probes(suite))
        suite.run(timeout_s=total + 120.0)
        return sched, _frames(suite.controller)
    finally:
        suite.close()


def _run(blocks: int, window_s: float, pin, kinds=KINDS,
         keep_bridge: bool = False) -> tuple[list, dict]:
    import rclpy
    from rclpy.context import Context

    affinity = os.sched_getaffinity(0)
    total = LEAD_S + blocks * len(kinds) * (window_s + SETTLE_S + 15.0) + 60.0
    tmp = tempfile.TemporaryDirectory()
    config = _no_stop_config(Path(tmp.name))
    holder = []

    def schedule(controller, clock, finish, nodes, probes):
        sched = _Schedule(controller, clock, finish, blocks, window_s, affinity, kinds,
                          keep_bridge, nodes, probes)
        holder.append(sched)
        sched.thread.start()
        return sched
    if pin is not None:         # every thread of the suite (created from here on)
        os.sched_setaffinity(0, {int(pin)})
    ctx = Context()
    rclpy.init(context=ctx, args=[])
    try:
        sched, (stamps, lat) = _run_suite(config, ctx, total, schedule)
        sched.thread.join(timeout=120.0)
        if sched.error is not None:
            raise sched.error
    finally:
        for sched in holder:
            sched.finish()
            sched.thread.join(timeout=120.0)
        rclpy.try_shutdown(context=ctx)
        tmp.cleanup()
    rows = []
    for w in sched.windows:
        sel = lat[(stamps >= w['t0_ns']) & (stamps < w['t1_ns'])]
        row = {'block': w['block'], 'client': w['kind'], 'frames': int(sel.size),
               'p50_ms': float(np.percentile(sel, 50)),
               'p99_ms': float(np.percentile(sel, 99)), 'max_ms': float(sel.max()),
               'cpu_per_frame_ms': 1e3 * w['cpu_s'] / max(sel.size, 1),
               'tick_ms': w.get('tick_ms', np.nan), 'ctrl_ms': w.get('ctrl_ms', np.nan),
               'load': f'{w["load"][0]:.1f}-{w["load"][1]:.1f}'}
        if 'bridge_cpu' in w:
            row.update(bridge_cpu=w['bridge_cpu'], client_cpu=w['client_cpu'],
                       client_messages=w['client_messages'], channels=w['channels'],
                       subscribed=w['client_subscribed'])
        row['_lat'] = sel
        rows.append(row)
    return rows, {'pinned': pin}


def _spread(values) -> str:
    v = np.asarray(values, float)
    q1, q3 = np.percentile(v, [25, 75])
    return (f'{np.median(v):.3f} (quartiles {q1:.3f}-{q3:.3f}, range {v.min():.3f}-'
            f'{v.max():.3f}, n = {v.size})')


def _resolvable(noise) -> bool:
    """A 10 % effect stands out of this noise floor: the quartiles of the none2 / none
    ratios lie within 1 +- (TARGET - 1)."""
    q1, q3 = np.percentile(np.asarray(noise, float), [25, 75])
    return 2 - TARGET <= q1 and q3 <= TARGET


def summarize(rows: list, kinds=KINDS) -> list[str]:
    """Per-block p99 and p50 ratios of each kind to ``none`` (``none2``: the noise floor),
    their medians and ranges; pooled p99; CPU per frame; load; the target."""
    blocks = collections.defaultdict(dict)
    for r in rows:
        blocks[r['block']][r['client']] = r
    full = [b for b in blocks.values() if set(kinds) <= set(b)]
    others = [k for k in kinds if k != 'none']
    pooled = {k: np.concatenate([r['_lat'] for r in rows if r['client'] == k] or [[np.nan]])
              for k in kinds}
    p99 = {k: float(np.percentile(v, 99)) for k, v in pooled.items()}
    lines = []
    for q in ('p99', 'p50'):
        for k in others:
            label = ' (noise floor)' if k == 'none2' else ''
            ratios = [b[k][f'{q}_ms'] / b['none'][f'{q}_ms'] for b in full]
            lines.append(f'{q} {k} / none per block{label}: {_spread(ratios)}')
    lines.append('pooled p99 [ms]: ' + ', '.join(f'{k} {p99[k]:.3f}' for k in kinds) + '; ' +
                 ', '.join(f'{k} / none {p99[k] / p99["none"]:.3f}' for k in others))
    cpu = {k: np.median([r['cpu_per_frame_ms'] for r in rows if r['client'] == k])
           for k in kinds}
    lines.append('CPU of the suite process per frame [ms] (median of windows): ' +
                 ', '.join(f'{k} {cpu[k]:.3f}' for k in kinds))
    for probe, what in (('tick', 'the simulator\'s frame tick'),
                        ('ctrl', 'the controller\'s frame callback')):
        med = {k: np.median([r[f'{probe}_ms'] for r in rows if r['client'] == k])
               for k in kinds}
        lines.append(f'CPU of {what} per frame [ms] (executor thread, median of windows): ' +
                     ', '.join(f'{k} {med[k]:.3f}' for k in kinds))
    loads = [float(x) for r in rows for x in r['load'].split('-')]
    lines.append(f'load average (1 min) over the windows: {min(loads):.1f}-{max(loads):.1f} '
                 f'on {os.cpu_count()} CPUs')
    eff = [b['client']['p99_ms'] / b['none']['p99_ms'] for b in full]
    noise = [b['none2']['p99_ms'] / b['none']['p99_ms'] for b in full]
    verdict = 'met' if eff and np.median(eff) <= TARGET else 'not met'
    if noise and not _resolvable(noise):
        verdict += (' by the median, but not resolvable at this load (the noise floor\'s '
                    f'quartiles exceed 1 +- {TARGET - 1:.2f})')
    lines.append(f'target p99 client / none <= {TARGET:.2f}: {verdict}')
    return lines


def main(blocks: int = BLOCKS, window_s: float = WINDOW_S, pin=None,
         layout: bool = False, keep_bridge: bool = False, dds: bool = False) -> str:
    """Return the benchmark's windows table and summary (text); ``layout``: a window per
    block with the client subscribed to the shipped layout's topics only; ``dds``: a window
    with the client on a bridge served over DDS."""
    from benchmarks.__main__ import format_table
    kinds = KINDS + ((LAYOUT_KIND,) if layout else ()) + ((DDS_KIND,) if dds else ())
    rows, info = _run(blocks, window_s, pin, kinds, keep_bridge)
    table = format_table([{k: v for k, v in r.items() if k != '_lat'} for r in rows])
    pinned = 'not pinned' if info['pinned'] is None else f'pinned to CPU {info["pinned"]}'
    head = (f'realtime N=4, 240 Hz, {blocks} blocks x {len(kinds)} windows of '
            f'{window_s:g} s ({", ".join(kinds)}), {pinned}, no real-time priority, '
            f'{"one bridge for the run" if keep_bridge else "a bridge per client window"}')
    return '\n'.join([head, table, ''] + summarize(rows, kinds))


if __name__ == '__main__':
    from pbc_formation.nodes.dds import apply_policy
    parser = argparse.ArgumentParser(prog='python -m benchmarks.bench_foxglove',
                                     description=__doc__.split('\n\n')[0])
    parser.add_argument('--blocks', type=int, default=BLOCKS)
    parser.add_argument('--window', type=float, default=WINDOW_S, help='seconds')
    parser.add_argument('--pin', type=int, default=None, metavar='CPU',
                        help='pin this process (the suite) to one CPU; the bridge and the '
                        'client are not pinned')
    parser.add_argument('--layout', action='store_true',
                        help='a fourth window per block: the client subscribed to the topics '
                        'of config/foxglove_layout.json only')
    parser.add_argument('--dds', action='store_true',
                        help='a window per block: the client on a bridge that subscribes '
                        'over DDS (not fed at the publishers)')
    parser.add_argument('--keep-bridge', action='store_true',
                        help='one bridge process for the whole run ("none": the server '
                        'running with no client); short windows become possible')
    args = parser.parse_args()
    apply_policy()
    print(main(args.blocks, args.window, args.pin, args.layout, args.keep_bridge,
               args.dds))
