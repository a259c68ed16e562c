"""Replay node: republishes a bag's serialized messages (raw CDR) with their recorded timing.

What it publishes, its flags, its timing and why command topics are left out by default:
docs/bags.md, Replay. The deadlines are absolute (:func:`play_schedule`), the lag is kept
(:class:`LagStats`); the selected topics are read into memory by one strict walk
(:meth:`~pbc_formation.bag.reader.BagReader.scan`) before anything is published.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from itertools import accumulate
import math
import sys
import threading
import time
from typing import Iterable

import numpy as np
import rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

from pbc_formation.bag.errors import BagError
from pbc_formation.bag.reader import BagReader
from pbc_formation.bag.schema import message_class
from pbc_formation.bag.walker import DEFAULT_MAX_DECOMPRESSED
from pbc_formation.core.textfmt import Progress
from pbc_formation.nodes.topics import RawPublisher, is_command_topic

__all__ = ['Replayer', 'ReplayStats', 'LagStats', 'play_schedule', 'LAG_WARNING', 'run']

#: publishing this late after a message's due time [s] prints a warning
LAG_WARNING = 0.05
_LAG_BIN = 1e-4          # LagStats histogram bin [s]
_LAG_BINS = 10_000       # up to 1 s; later lags go to the last bin (max is kept exactly)


class LagStats:
    """Lags [s] (actual minus scheduled publish time) in a histogram of 0.1 ms bins up to
    1 s (constant memory however long the replay): count, max, quantiles."""

    def __init__(self):
        self.hist = [0] * (_LAG_BINS + 1)
        self.count = 0
        self.max = 0.0

    def add(self, lag: float) -> None:
        self.hist[min(int(lag / _LAG_BIN), _LAG_BINS) if lag > 0 else 0] += 1
        self.count += 1
        if lag > self.max:
            self.max = lag

    def quantile(self, q: float) -> float:
        """The upper edge of the bin holding quantile ``q`` (0..1) [s]; 0 without lags."""
        if not self.count:
            return 0.0
        rank = q * self.count
        i = next((i for i, seen in enumerate(accumulate(self.hist)) if seen >= rank and
                  self.hist[i]), _LAG_BINS)
        return min((i + 1) * _LAG_BIN, self.max) if i < _LAG_BINS else self.max


def play_schedule(offsets, publish, *, clock=time.monotonic, sleep=time.sleep, stop=None,
                  idle=None, late=None, max_sleep: float = 0.05, lags=None) -> LagStats:
    """Call ``publish(k)`` for every k at its absolute deadline ``w0 + offsets[k]`` [s], w0
    = ``clock()`` at the call (``offsets`` ascending); returns the lags (added to ``lags``
    when given).

    A message found late is published at once and the ones after it keep their deadlines
    (nothing accumulates, as it would with sleeps between messages). While waiting,
    ``idle(elapsed)`` (optional) runs before each sleep and returns the longest sleep it allows
    [s] (e.g. to publish /clock); sleeps are at most ``max_sleep`` so that ``stop``
    (a ``threading.Event``) is seen. ``late(k, lag)`` is called for a lag over
    :data:`LAG_WARNING`.
    """
    lags = LagStats() if lags is None else lags
    add = lags.add
    w0 = clock()
    for k, offset in enumerate(offsets):
        due = w0 + offset
        now = clock()
        while now < due:
            if stop is not None and stop.is_set():
                return lags
            wait = min(due - now, max_sleep)
            if idle is not None:
                wait = min(wait, idle(now - w0))
            sleep(wait)
            now = clock()
        if stop is not None and stop.is_set():
            return lags
        publish(k)
        lag = now - due
        add(lag)
        if lag > LAG_WARNING and late is not None:
            late(k, lag)
    return lags


@dataclass
class ReplayStats:
    """What one :meth:`Replayer.play` did: messages per topic, bag and wall time [s], lags."""

    counts: dict = field(default_factory=dict)
    bag_seconds: float = 0.0
    wall_seconds: float = 0.0
    #: (topic, log time [ns]) of every message in publish order, when ``log_order`` is set
    order: list = field(default_factory=list)
    lags: LagStats = field(default_factory=LagStats)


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
            self.sim_time = bool(sim_time)
            self.clock = bool(clock)
            if self.clock:
                wanted = [t for t in wanted if t != '/clock']
            # one strict walk: validates the whole bag and reads the selected messages
            extra = ['/clock'] if self.sim_time and '/clock' in self.reader.topics else []
            scanned = self.reader.scan(set(wanted + extra), with_data=wanted + extra)
            clock_map = self._clock_map(bag, scanned) if self.sim_time else None
        except BaseException:
            self.reader.close()
            raise
        #: the command topics this replay publishes (only with ``include_commands``)
        self.commands = [t for t in wanted if is_command_topic(t)]
        super().__init__(node_name, **kwargs)
        self.rate = float(rate)
        self.loop = bool(loop)
        self.clock_period = float(clock_period)
        self.log_order = bool(log_order)
        self.topics = wanted
        infos = self.reader.topics
        self._pubs = {name: self.create_publisher(message_class(infos[name].type), name,
                                                  _qos(infos[name].qos)) for name in wanted}
        #: the publish function per topic: the handle's ``publish_raw`` (CDR bytes)
        self.senders = {name: RawPublisher(pub).publish for name, pub in self._pubs.items()}
        if self.clock:
            from rosgraph_msgs.msg import Clock
            self._clock_pub = self.create_publisher(Clock, '/clock', QoSProfile(depth=100))
            self._clock_msg = Clock()
        start_ns = clock_map[1][0] if self.sim_time else (self.reader.start_ns or 0)
        self.begin_ns = start_ns + int(start * 1e9)
        self.end_ns = (None if duration is None else self.begin_ns + int(duration * 1e9))
        self._schedule(scanned, clock_map)
        self._stop = threading.Event()
        #: progress line and lag warnings (None: neither)
        self.progress = progress
        self._span_s = (float(self._t[-1] - self.begin_ns) / 1e9) if len(self._t) else 0.0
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

    def _clock_map(self, bag, scanned):
        """(log times, clock values) [ns] of the recorded /clock, for ``sim_time``."""
        logs, datas = scanned.get('/clock', ((), ()))
        if not len(logs):
            raise BagError(f'{bag}: --sim-time needs a recorded /clock; the bag has none')
        clocks = (self.reader.deserialize(data, '/clock').clock for data in datas)
        values = [c.sec * 1_000_000_000 + c.nanosec for c in clocks]
        return logs, np.maximum.accumulate(np.asarray(values, dtype=np.int64))

    def _schedule(self, scanned, clock_map) -> None:
        """The messages to publish in order: bag times ``_t`` [ns], topic index ``_topic``
        (into :attr:`topics`) and data ``_data``, within the start / duration window."""
        t = np.concatenate([scanned[name][0] for name in self.topics] + [np.zeros(0, np.int64)])
        tid = np.repeat(np.arange(len(self.topics), dtype=np.int32),
                        [len(scanned[name][0]) for name in self.topics])
        datas = [d for name in self.topics for d in scanned[name][1]]
        order = np.argsort(t, kind='stable')
        t, tid = t[order], tid[order]
        if clock_map is not None:      # the sim time of the last /clock at or before it
            logs, values = clock_map
            idx = np.searchsorted(logs, t, side='right') - 1
            t = values[np.maximum(idx, 0)]
        keep = t >= self.begin_ns
        if self.end_ns is not None:
            keep &= t < self.end_ns
        order = order[keep]
        self._t, self._topic = t[keep], tid[keep]
        self._data = [datas[i] for i in order.tolist()]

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
            self._play_once(stats)
            if not self.loop or not len(self._t):
                break
        stats.wall_seconds = time.monotonic() - wall_start
        return stats

    def _play_once(self, stats: ReplayStats) -> None:
        if not len(self._t):
            return
        t_list = self._t.tolist()
        tids = self._topic.tolist()
        data = self._data
        senders = [self.senders[name] for name in self.topics]
        scale = 1e-9 / self.rate
        offsets = ((self._t - self.begin_ns) * scale).tolist()
        base = stats.lags.count        # the messages of the loops before this one
        progress, clock = self.progress, self.clock
        last_clock = [None]

        def publish(k: int) -> None:
            if progress is not None and progress.due():
                progress.show(f'replay: {(t_list[k] - self.begin_ns) / 1e9:.1f} / '
                              f'{self._span_s:.1f} s of bag time, {base + k} messages')
            if clock and (last_clock[0] is None or t_list[k] > last_clock[0]):
                self._publish_clock(t_list[k])
                last_clock[0] = t_list[k]
            senders[tids[k]](data[k])

        def idle(elapsed: float) -> float:     # /clock going while waiting
            if not clock or last_clock[0] is None:
                return math.inf
            now_bag = self.begin_ns + int(elapsed * self.rate * 1e9)
            if now_bag - last_clock[0] >= self.clock_period * 1e9:
                self._publish_clock(now_bag)
                last_clock[0] = now_bag
            return self.clock_period / self.rate

        play_schedule(offsets, publish, stop=self._stop, idle=idle if clock else None,
                      late=self._late if progress is not None else None, lags=stats.lags)
        n = stats.lags.count - base        # published (each has its lag)
        for i, count in enumerate(np.bincount(self._topic[:n], minlength=len(self.topics))):
            stats.counts[self.topics[i]] += int(count)
        if self.log_order:
            stats.order.extend((self.topics[tids[k]], t_list[k]) for k in range(n))
        if n:
            stats.bag_seconds += (t_list[n - 1] - t_list[0]) / 1e9

    def _late(self, k: int, lag: float) -> None:
        """A one-line warning (at most every 10 s) when publishing lags the schedule by more
        than :data:`LAG_WARNING` s."""
        now = time.monotonic()
        if now >= self._next_lag_warning:
            self._next_lag_warning = now + 10.0
            self.progress.warn(f'replay: warning: {lag * 1e3:.0f} ms behind the bag\'s '
                               f'timing (at {(int(self._t[k]) - self.begin_ns) / 1e9:.3f} s '
                               f'of bag time, --rate {self.rate:g})')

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
        lags = stats.lags
        print(f'replayed {sum(stats.counts.values())} messages of {len(stats.counts)} topics, '
              f'{stats.bag_seconds:.3f} s of bag time in {stats.wall_seconds:.3f} s (lag '
              f'p50 {lags.quantile(0.5) * 1e3:.1f} ms, p99 {lags.quantile(0.99) * 1e3:.1f} ms, '
              f'max {lags.max * 1e3:.1f} ms)', file=sys.stderr)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown(context=context)
    return 0
