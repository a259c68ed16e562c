"""Replay node: republishes a bag's serialized messages with their recorded timing.

State: the open bag and one publisher per replayed topic (type and QoS from the bag: best
effort or transient local where the recording's publishers offered it). Output: the recorded
topics (same names), and ``/clock`` (rosgraph_msgs/Clock, bag time) with ``clock``.

Timing: message m is published at wall time w0 + (t_m - t_start) / rate, with t the recorded log
time, or with ``sim_time`` the sim time of the last recorded ``/clock`` before it (a lock-step
run is recorded faster than real time; this replays it at the pace of its sim time);
``start`` [s] skips the first seconds of the bag, ``duration`` [s] stops after that much bag
time, ``loop`` starts over at the end. Messages are published raw (``Publisher.publish``
with bytes): no deserialization.

Safe by default: the command topics (:data:`~pbc_formation.nodes.topics.COMMAND_TOPICS`:
torques, wheel commands, wheel states, e-stop, driver heartbeats) are left out unless
``include_commands`` (``--include-commands``, which prints a one-line warning); naming one in
``topics`` without it is refused. Before anything is published the bag is validated whole
(:meth:`~pbc_formation.bag.reader.BagReader.validate`, the check analysis makes), and a topic
that is not ROS 2 CDR with a schema (e.g. a JSON channel) is refused.

``pbc-formation replay BAG [--rate R] [--topics ...] [--start S] [--duration S] [--loop]
[--clock] [--include-commands] [--max-decompressed MIB]`` and the ``replay`` executable run
:func:`main`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import math
import sys
import threading
import time
from typing import Iterable

import rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

from pbc_formation.bag.errors import BagError
from pbc_formation.bag.reader import BagReader
from pbc_formation.bag.schema import message_class
from pbc_formation.bag.walker import DEFAULT_MAX_DECOMPRESSED
from pbc_formation.core.textfmt import Progress
from pbc_formation.nodes.topics import is_command_topic

__all__ = ['Replayer', 'ReplayStats', 'LAG_WARNING', 'run']

#: publishing this late after a message's due time [s] prints a warning
LAG_WARNING = 0.05


@dataclass
class ReplayStats:
    """What one :meth:`Replayer.play` did: messages per topic, bag and wall time [s]."""

    counts: dict = field(default_factory=dict)
    bag_seconds: float = 0.0
    wall_seconds: float = 0.0
    loops: int = 0
    #: (topic, log time [ns]) of every message in publish order, when ``log_order`` is set
    order: list = field(default_factory=list)


def _qos(profiles) -> QoSProfile:
    best_effort = any(str(p.get('reliability', '')).lower() in ('best_effort', '2')
                      for p in profiles)
    latched = bool(profiles) and all(
        str(p.get('durability', '')).lower() in ('transient_local', '1') for p in profiles)
    return QoSProfile(depth=1000,
                      reliability=(ReliabilityPolicy.BEST_EFFORT if best_effort
                                   else ReliabilityPolicy.RELIABLE),
                      durability=(DurabilityPolicy.TRANSIENT_LOCAL if latched
                                  else DurabilityPolicy.VOLATILE))


class Replayer(Node):
    """Republishes a bag; see the module docstring. Call :meth:`play` (blocking)."""

    def __init__(self, bag, *, rate: float = 1.0, topics: Iterable[str] | None = None,
                 start: float = 0.0, duration: float | None = None, loop: bool = False,
                 clock: bool = False, clock_period: float = 0.01, log_order: bool = False,
                 sim_time: bool = False, include_commands: bool = False,
                 max_decompressed: int = DEFAULT_MAX_DECOMPRESSED, node_name: str = 'replay',
                 progress: Progress | None = None, **kwargs):
        if not rate > 0 or not math.isfinite(rate):
            raise BagError(f'--rate: invalid value {rate!r}; allowed: a number > 0')
        if not 0 <= start < math.inf or (duration is not None and not 0 < duration < math.inf):
            raise BagError('--start must be a number >= 0 and --duration a number > 0')
        self.reader = BagReader(bag, max_decompressed=max_decompressed)
        try:
            wanted = self._select(bag, topics, include_commands)
            self.reader.require_cdr(wanted)
            self.reader.validate()
        except BaseException:
            self.reader.close()
            raise
        #: the command topics this replay publishes (only with ``include_commands``)
        self.commands = [t for t in wanted if is_command_topic(t)]
        super().__init__(node_name, **kwargs)
        self.rate = float(rate)
        self.loop = bool(loop)
        self.clock = bool(clock)
        self.clock_period = float(clock_period)
        self.log_order = bool(log_order)
        if self.clock:
            wanted = [t for t in wanted if t != '/clock']
        self.topics = wanted
        self._pubs = {}
        for name in wanted:
            info = self.reader.topics[name]
            self._pubs[name] = self.create_publisher(message_class(info.type), name,
                                                     _qos(info.qos))
        if self.clock:
            from rosgraph_msgs.msg import Clock
            self._clock_pub = self.create_publisher(Clock, '/clock', QoSProfile(depth=100))
            self._clock_msg = Clock()
        self.sim_time = bool(sim_time)
        self._clock_map = self._load_clock_map(bag) if self.sim_time else None
        start_ns = self._clock_map[1][0] if self.sim_time else (self.reader.start_ns or 0)
        self.begin_ns = start_ns + int(start * 1e9)
        self.end_ns = (None if duration is None else self.begin_ns + int(duration * 1e9))
        self._stop = threading.Event()
        #: progress line and lag warnings (None: neither)
        self.progress = progress
        last = self.reader.end_ns if not self.sim_time else int(self._clock_map[1][-1])
        if self.end_ns is not None and last is not None:
            last = min(last, self.end_ns)
        self._span_s = max(((last or self.begin_ns) - self.begin_ns) / 1e9, 0.0)
        self._next_lag_warning = 0.0

    def _select(self, bag, topics, include_commands) -> list:
        have = self.reader.topics
        if topics is None:
            return [t for t in have if include_commands or not is_command_topic(t)]
        wanted = list(topics)
        unknown = [t for t in wanted if t not in have]
        if unknown:
            raise BagError(f'{bag}: no topic {", ".join(unknown)} in the bag; it has '
                           f'{", ".join(sorted(have))}')
        commands = [t for t in wanted if is_command_topic(t)]
        if commands and not include_commands:
            raise BagError(f'{", ".join(commands)}: command topic(s) drive robots; replay '
                           'publishes them only with --include-commands')
        return wanted

    def _load_clock_map(self, bag):
        """(log times, clock values) [ns] of the recorded /clock, for ``sim_time``."""
        import numpy as np
        if '/clock' not in self.reader.topics or not self.reader.topics['/clock'].count:
            raise BagError(f'{bag}: --sim-time needs a recorded /clock; the bag has none')
        logs, values = [], []
        for _, log, msg in self.reader.decoded(['/clock']):
            logs.append(log)
            values.append(msg.clock.sec * 1_000_000_000 + msg.clock.nanosec)
        return np.asarray(logs, dtype=np.int64), np.maximum.accumulate(
            np.asarray(values, dtype=np.int64))

    def _bag_time(self, log_ns: int) -> int:
        """The replay time line: log time, or with ``sim_time`` the last /clock value."""
        if self._clock_map is None:
            return log_ns
        import numpy as np
        logs, values = self._clock_map
        idx = int(np.searchsorted(logs, log_ns, side='right')) - 1
        return int(values[max(idx, 0)])

    @property
    def publishers_by_topic(self) -> dict:
        return dict(self._pubs)

    def stop(self) -> None:
        """Make :meth:`play` return after the message in progress."""
        self._stop.set()

    def wait_for_subscribers(self, timeout: float = 5.0) -> bool:
        """Wait until every publisher has a subscriber (or timeout [s]); True if all do."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not self._stop.is_set():
            if all(p.get_subscription_count() > 0 for p in self._pubs.values()):
                return True
            time.sleep(0.01)
        return False

    def _publish_clock(self, bag_ns: int) -> None:
        self._clock_msg.clock.sec, self._clock_msg.clock.nanosec = divmod(bag_ns, 10**9)
        self._clock_pub.publish(self._clock_msg)

    def play(self) -> ReplayStats:
        """Publish the selected messages with their timing; returns what was published."""
        stats = ReplayStats(counts={t: 0 for t in self.topics})
        wall_start = time.monotonic()
        while not self._stop.is_set():
            stats.loops += 1
            self._play_once(stats)
            if not self.loop:
                break
        stats.wall_seconds = time.monotonic() - wall_start
        return stats

    def _play_once(self, stats: ReplayStats) -> None:
        # the schedule starts when the first message is read (decompressing its chunk is
        # not lag)
        w0 = None
        last_clock = None
        first = last = None
        window = {} if self.sim_time else {'start_ns': self.begin_ns, 'end_ns': self.end_ns}
        for raw in self.reader.messages(self._pubs.keys(), **window):
            if self._stop.is_set():
                return
            t_bag = self._bag_time(raw.log_time)
            if self.sim_time and (t_bag < self.begin_ns or (
                    self.end_ns is not None and t_bag >= self.end_ns)):
                continue
            if first is None:
                first = t_bag
                w0 = time.monotonic()
            due = w0 + (t_bag - self.begin_ns) / 1e9 / self.rate
            while True:
                wait = due - time.monotonic()
                if wait <= 0 or self._stop.is_set():
                    break
                if self.clock and last_clock is not None:
                    # keep /clock going while waiting
                    now_bag = self.begin_ns + int((time.monotonic() - w0) * self.rate * 1e9)
                    if (now_bag - last_clock) >= self.clock_period * 1e9:
                        self._publish_clock(now_bag)
                        last_clock = now_bag
                    wait = min(wait, self.clock_period / self.rate)
                time.sleep(min(wait, 0.05))
            if self.progress is not None:
                self._report(stats, due, t_bag)
            if self.clock and (last_clock is None or t_bag > last_clock):
                self._publish_clock(t_bag)
                last_clock = t_bag
            self._pubs[raw.topic].publish(raw.data)
            stats.counts[raw.topic] += 1
            if self.log_order:
                stats.order.append((raw.topic, t_bag))
            last = t_bag
        if first is not None:
            stats.bag_seconds += (last - first) / 1e9

    def _report(self, stats: ReplayStats, due: float, t_bag: int) -> None:
        """The progress line, and a warning (at most every 10 s) when publishing lags the
        schedule by more than :data:`LAG_WARNING` s."""
        now = time.monotonic()
        lag = now - due
        if lag > LAG_WARNING and now >= self._next_lag_warning:
            self._next_lag_warning = now + 10.0
            self.progress.warn(f'replay: warning: {lag * 1e3:.0f} ms behind the bag\'s '
                               f'timing (at {(t_bag - self.begin_ns) / 1e9:.3f} s of bag '
                               f'time, --rate {self.rate:g})')
        if self.progress.due():
            self.progress.show(f'replay: {(t_bag - self.begin_ns) / 1e9:.1f} / '
                               f'{self._span_s:.1f} s of bag time, '
                               f'{sum(stats.counts.values())} messages')

    def destroy_node(self):
        self.reader.close()
        return super().destroy_node()


def run(args, ros_args=None) -> int:
    """Replay as ``args`` say; the exit status."""
    import signal
    context = rclpy.context.Context()
    rclpy.init(args=ros_args, context=context)
    node = None
    previous = {}
    try:
        node = Replayer(args.bag, rate=args.rate, topics=args.topics, start=args.start,
                        duration=args.duration, loop=args.loop, clock=args.clock,
                        sim_time=args.sim_time, include_commands=args.include_commands,
                        max_decompressed=args.max_decompressed, context=context,
                        progress=Progress())
        if node.commands:
            print(f'replay: warning: publishing {len(node.commands)} command topic(s) '
                  f'({", ".join(node.commands)}): robots listening will act on them',
                  file=sys.stderr)
        previous = {sig: signal.signal(sig, lambda *_: node.stop())
                    for sig in (signal.SIGINT, signal.SIGTERM)}
        if args.wait_for_subscribers > 0:
            node.wait_for_subscribers(args.wait_for_subscribers)
        try:
            stats = node.play()
        finally:
            node.progress.close()
        print(f'replayed {sum(stats.counts.values())} messages of {len(stats.counts)} topics, '
              f'{stats.bag_seconds:.3f} s of bag time in {stats.wall_seconds:.3f} s',
              file=sys.stderr)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown(context=context)
    return 0
