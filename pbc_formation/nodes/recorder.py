"""Recorder node: writes the suite's topics to a rosbag2 MCAP bag, as they arrive.

State: the bag's writer (:class:`~pbc_formation.bag.writer.WriterProcess`) and one raw
subscription per recorded topic. Inputs: every topic of the suite (default; the graph is
searched every ``discovery_period`` seconds, so publishers that appear later are picked up)
or the topics in ``topics``. Output: the bag directory ``output``.

Messages are stored as they arrive, serialized (``raw=True`` subscriptions: no
deserialize-reserialize), with log time = the node's clock (system time, or sim time with
``use_sim_time``). The subscriptions are taken on a thread of their own (:class:`_Taker`:
one rcl wait set, every ready subscription taken until empty, no executor dispatch or
callback per message; they belong to a helper node ``<node name>_take``), which only
appends a frame header and the bytes to the list of the
:class:`~pbc_formation.bag.writer.WriterProcess`; a timer sends it every
``flush_period / 10`` to the child process that encodes, writes and fsyncs, off this
process's GIL.
A subscription replaced by another one (:meth:`Recorder._rematch`) is taken from for the last
time while it is replaced (what it holds is recorded once, nothing after), and a transient
local one's replacement skips the history it delivers again. QoS is matched to the
publishers: best effort if any publisher is best effort, transient local if every publisher
offers it; keep-last with a deep queue (``queue_depth``).
The writer flushes and fsyncs at least every ``flush_period`` seconds, so a SIGKILL of both
processes loses at most that much; a SIGKILL of this one leaves the child to finish the bag
with what it was sent; SIGINT/SIGTERM finish the bag (:meth:`Recorder.close`).

In the same process as the nodes it records (``pbc-formation run --record``), ``tap=nodes``
(:meth:`Recorder.tap`) takes their publishers' messages at the source instead: each publish
(CDR bytes, or a message serialized once) is queued for the bag and published raw, and the
topic is not subscribed (a DDS delivery to a subscription in the same process costs the
executor ~15 us per message; the tap under 2 us). A tapped topic records the tapped
publishers only (another process's publisher on it is not recorded). The taps append to
the writer process's list as the take thread does.

Parameters: ``output`` (string, bag directory, read-only), ``topics`` (string array; empty =
the suite's topics), ``discovery_period`` [s], ``flush_period`` [s], ``queue_depth``.

In-process use (bring-up)::

    rec = Recorder(context=ctx, output='bags/run1', run_info={...}, topics=None,
                   tap=nodes)   # optional: nodes of this process, recorded at their publishers
    ...spin it with the other nodes...
    rec.close()
"""

from __future__ import annotations

from collections import deque
import contextlib
import datetime
import itertools
import sys
import threading
import time
from typing import Iterable, Mapping

import rclpy
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.exceptions import InvalidHandle
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy)

from pbc_formation.bag.runinfo import complete_run_info
from pbc_formation.bag.schema import message_class
from pbc_formation.bag.writer import SEND_AT, WriterProcess, qos_dict
from pbc_formation.nodes.parameters import check_overrides
from pbc_formation.nodes.topics import tap_publisher, type_name

__all__ = ['Recorder', 'SUITE_TOPICS', 'is_suite_topic', 'subscription_qos', 'run']

#: (name suffix, type) of every topic the suite publishes; '/clock' must match exactly.
SUITE_TOPICS = (
    ('/pose', 'geometry_msgs/msg/PoseStamped'),
    ('/mocap/poses', 'geometry_msgs/msg/PoseArray'),
    ('/odom', 'nav_msgs/msg/Odometry'),
    ('/clock', 'rosgraph_msgs/msg/Clock'),
    ('/sim/energy', 'std_msgs/msg/Float64MultiArray'),
    ('/wheel_cmd', 'sensor_msgs/msg/JointState'),
    ('/cmd_vel', 'geometry_msgs/msg/TwistStamped'),   # driver velocity mode (issue 7)
    ('/wheel_torques', 'sensor_msgs/msg/JointState'),
    ('/formation/wheel_states', 'sensor_msgs/msg/JointState'),   # fleet velocities
    ('/formation/energy', 'std_msgs/msg/Float64MultiArray'),
    ('/formation/theta_hat', 'std_msgs/msg/Float64MultiArray'),
    ('/formation/diagnostics', 'diagnostic_msgs/msg/DiagnosticArray'),
    ('/formation/markers', 'visualization_msgs/msg/MarkerArray'),
    ('/formation/estop', 'std_msgs/msg/Bool'),
)


def is_suite_topic(name: str, msgtype: str, table=SUITE_TOPICS) -> bool:
    """True if ``name`` (fully qualified) of ``msgtype`` is one of the suite's topics
    (``table``: (name suffix, type) pairs)."""
    for suffix, typ in table:
        if msgtype != typ:
            continue
        if suffix == '/clock':
            if name == '/clock':
                return True
        elif name.endswith(suffix):
            return True
    return False


def subscription_qos(offered, depth: int) -> QoSProfile:
    """The QoS that matches every publisher of ``offered`` (their QoS profiles): best effort
    if any publisher is best effort, transient local if every one offers it; keep-last
    ``depth``."""
    best_effort = any(q.reliability == ReliabilityPolicy.BEST_EFFORT for q in offered)
    latched = bool(offered) and all(q.durability == DurabilityPolicy.TRANSIENT_LOCAL
                                    for q in offered)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth,
        reliability=(ReliabilityPolicy.BEST_EFFORT if best_effort
                     else ReliabilityPolicy.RELIABLE),
        durability=(DurabilityPolicy.TRANSIENT_LOCAL if latched
                    else DurabilityPolicy.VOLATILE))


def _policy_name(value) -> str:
    return getattr(value, 'name', str(value)).lower()


#: a tapped publisher asks DDS for its subscription count at most this often [s]
TAP_COUNT_PERIOD = 0.05
#: a tapped publisher's subscription count for the nodes: the tap is always one (a C-level
#: callable: no Python frame per call; the nodes only test ``> 0``)
_ONE = itertools.repeat(1).__next__

RECORDER_PARAMETERS = ('output', 'topics', 'discovery_period', 'flush_period', 'queue_depth')


def _descriptor(text, **kw):
    return ParameterDescriptor(description=text, **kw)


class Recorder(Node):
    """Records topics to a bag; see the module docstring."""

    def __init__(self, *, output: str | None = None, run_info: Mapping | None = None,
                 topics: Iterable[str] | None = None, tap: Iterable[Node] = (),
                 node_name: str = 'recorder', **kwargs):
        super().__init__(node_name, **kwargs)
        check_overrides(self, own=RECORDER_PARAMETERS)   # unknown names, bad values: as the CLI
        self.declare_parameter('output', '', _descriptor(
            'bag directory to create (empty: rosbag2_<date>-<time>)', read_only=True))
        self.declare_parameter('topics', [''], _descriptor(
            'topics to record (relative names resolve in the node namespace); empty: every '
            'topic of the suite', read_only=True))
        self.declare_parameter('discovery_period', 0.5, _descriptor(
            'period of the graph search for new topics [s]', read_only=True,
            floating_point_range=[FloatingPointRange(from_value=0.05, to_value=60.0)]))
        self.declare_parameter('flush_period', 1.0, _descriptor(
            'longest time recorded data stays in memory before it is written and fsync-ed [s]',
            read_only=True,
            floating_point_range=[FloatingPointRange(from_value=0.01, to_value=1.0)]))
        self.declare_parameter('queue_depth', 10000, _descriptor(
            'keep-last depth of every subscription [messages]', read_only=True,
            integer_range=[IntegerRange(from_value=1, to_value=100000)]))
        output = output or self.get_parameter('output').value or datetime.datetime.now(
        ).strftime('rosbag2_%Y_%m_%d-%H_%M_%S')
        if topics is None:
            topics = [t for t in self.get_parameter('topics').value if t]
        self._wanted = ({self.resolve_topic_name(t) for t in topics} if topics else None)
        self._depth = int(self.get_parameter('queue_depth').value)
        self._subs: dict[str, object] = {}       # topic -> subscription (of the taker)
        self._sub_best_effort: dict[str, bool] = {}
        self._tapped: set[str] = set()
        self.run_info = complete_run_info(run_info)
        #: the bag, written by a child process (off this process's GIL), fed every
        #: ``flush_period / 10``
        self.writer = WriterProcess(output, run_info=self.run_info,
                                    flush_period=float(self.get_parameter('flush_period').value))
        self.output = self.writer.path
        if self.get_parameter('use_sim_time').value:
            clock = self.get_clock()

            def now() -> int:
                return clock.now().nanoseconds
        else:
            now = time.time_ns   # = the node's ROS clock without sim time, 50x cheaper
        self._now = now
        self._live = [True]      # False once closed: the taker and the taps queue nothing
        self._error_logged = self._take_error_logged = False
        self._taker = _Taker(self, now)
        self.tap(tap)
        self._discover()
        self._discovery_timer = self.create_timer(
            float(self.get_parameter('discovery_period').value), self._discover)
        self._send_timer = self.create_timer(self.writer.poll, self.writer.send)
        self.get_logger().info(f'recording to {self.output}')

    # -- graph -------------------------------------------------------------------------------

    @property
    def recorded_topics(self) -> list[str]:
        """Topics subscribed or tapped so far (fully qualified)."""
        return sorted(self._tapped.union(self._subs))

    @property
    def counts(self) -> dict[str, int]:
        """Messages recorded per topic (everything sent to the writer process)."""
        return self.writer.counts

    def received(self) -> int:
        """Messages taken so far (written or buffered for the writer process)."""
        return sum(self.writer.counts.values()) + self.writer.pending

    def _wanted_topic(self, name: str, msgtype: str) -> bool:
        if self._wanted is not None:
            return name in self._wanted
        return is_suite_topic(name, msgtype)

    def _discover(self) -> None:
        if self.writer.closed:
            return
        self.writer.check()     # a write error the writer process reported
        if self.writer.error is not None and not self._error_logged:
            self._error_logged = True
            self.get_logger().error(f'{self.output}: writing the bag failed: '
                                    f'{self.writer.error}')
        if self._taker.error is not None and not self._take_error_logged:
            self._take_error_logged = True
            self.get_logger().error(f'{self.output}: taking messages failed, recording '
                                    f'stopped: {self._taker.error}')
        for name, types in self.get_topic_names_and_types():
            if name in self._tapped:
                continue
            if name in self._subs:
                self._rematch(name)
                continue
            if len(types) != 1:
                continue
            msgtype = types[0]
            if not self._wanted_topic(name, msgtype):
                continue
            pubs = self.get_publishers_info_by_topic(name)
            if not pubs:
                continue   # only subscribers so far: wait for a publisher to match its QoS
            self._subscribe(name, msgtype, [p.qos_profile for p in pubs])

    def _rematch(self, name: str) -> None:
        """A best-effort publisher that appeared after a reliable subscription was made does
        not match it: subscribe again, best effort (rosbag2 only warns)."""
        if self._sub_best_effort.get(name):
            return
        offered = [p.qos_profile for p in self.get_publishers_info_by_topic(name)]
        if any(q.reliability == ReliabilityPolicy.BEST_EFFORT for q in offered):
            self.get_logger().info(f'{name}: a best-effort publisher appeared; '
                                   'subscribing best effort')
            old = self._subs.pop(name)
            self._subscribe(name, self.writer.topic_type(name), offered, replaces=old)

    def _subscribe(self, name: str, msgtype: str, offered, replaces=None) -> None:
        qos = subscription_qos(offered, self._depth)
        self._sub_best_effort[name] = qos.reliability == ReliabilityPolicy.BEST_EFFORT
        cid = self._add_topic(name, msgtype, offered)
        self._subs[name] = self._taker.add(message_class(msgtype), name, qos, cid,
                                           replaces=replaces)
        self.get_logger().debug(f'recording {name} [{msgtype}]')

    def _add_topic(self, name: str, msgtype: str, offered) -> int:
        return self.writer.add_topic(name, msgtype, [
            qos_dict(_policy_name(q.reliability), _policy_name(q.durability),
                     _policy_name(q.history), q.depth) for q in offered])

    # -- in-process tap ----------------------------------------------------------------------

    def tap(self, nodes: Iterable[Node]) -> None:
        """Record the recorded topics (``topics``, or the suite's) of these nodes (same
        process) at their publishers. Call before they publish
        (a subscription discovery made to one of these topics is replaced).

        A tapped rclpy ``Publisher`` gets an instance ``publish`` that queues the CDR bytes
        (a message is serialized once) and publishes them raw while DDS counts a subscriber
        (asked at most every :data:`TAP_COUNT_PERIOD`), and an attribute ``tap`` =
        (the same publish of CDR bytes, a subscription count that is always 1: the tap),
        which :class:`~pbc_formation.nodes.topics.RawPublisher` (the nodes' per-frame path)
        uses: nodes that publish only while someone subscribes publish to the bag too.
        ``get_subscription_count`` stays the DDS count (the bring-up's discovery checks).
        """
        for node in nodes:
            for pub in list(node.publishers):
                name = pub.topic_name
                msgtype = type_name(pub.msg_type)
                if 'tap' in vars(pub) or not self._wanted_topic(name, msgtype):
                    continue
                sub = self._subs.pop(name, None)     # found by discovery: tapped instead
                if sub is not None:
                    self._taker.remove(sub)
                cid = self._add_topic(name, msgtype, [pub.qos_profile])
                self._install_tap(pub, cid)
                self._tapped.add(name)

    def _install_tap(self, pub, cid: int) -> None:
        now, live = self._now, self._live
        handle = pub.handle
        raw, count = handle.publish_raw, handle.get_subscription_count
        mono = time.monotonic
        state = [0, 0.0]    # the DDS subscription count, when [s] to ask again
        frames, header = self.writer.sink       # header and bytes in one extend
        extend, pack, send = frames.extend, header.pack, self.writer.send

        def publish_raw(data: bytes) -> None:
            if live[0]:
                extend((pack(cid, now(), len(data)), data))
                if len(frames) >= SEND_AT:
                    send()
            t = mono()
            if t >= state[1]:
                state[0], state[1] = count(), t + TAP_COUNT_PERIOD
            if state[0]:           # a DDS write to no reader costs as much as encoding
                raw(data)

        tap_publisher(pub, publish_raw, _ONE)

    # -- shutdown ----------------------------------------------------------------------------

    def close(self) -> dict[str, int]:
        """Finish the bag (idempotent); returns the counts per topic. A
        :class:`~pbc_formation.bag.errors.BagError` if writing failed."""
        self._live[0] = False
        self._taker.close()
        self.writer.close()
        return self.writer.counts

    def destroy_node(self):
        self.close()
        return super().destroy_node()


#: messages taken from one subscription before the next ready one gets its turn
TAKE_BURST = 1000
#: after a pass that took fewer messages than this, the take thread sleeps TAKE_GATHER [s]
TAKE_GATHER_BELOW = 64
TAKE_GATHER = 0.001
#: source timestamps of a transient local subscription kept to recognise its history [msgs]
LATCHED_SEEN = 1000


def _drop(item) -> None:
    """The queue of a closed recorder."""


class _Entry:
    """One subscription of the taker: its channel id and, for a transient local topic, the
    source timestamps of what it took (``seen``) and those its replacement must not record
    again (``skip``: the publishers' history, delivered to every new subscription)."""

    __slots__ = ('sub', 'cid', 'seen', 'skip')

    def __init__(self, sub, cid: int, latched: bool, skip=None):
        self.sub, self.cid = sub, cid
        self.seen = deque(maxlen=LATCHED_SEEN) if latched else None
        self.skip = skip or None


class _Taker:
    """The recorder's subscriptions, taken on a thread of their own: one rcl wait set over
    them (and a guard condition that wakes it on a change), and every ready subscription
    taken until empty (``take_message`` in a loop, :data:`TAKE_BURST` at most before the
    next; no executor dispatch or callback per message). The subscriptions belong to a helper
    node that no executor spins.

    Every take happens under :attr:`_lock` and only from a subscription still registered, so
    once :meth:`remove` (or :meth:`add` with ``replaces``) returns, the old subscription is
    never taken from again: it is drained once, under the lock, and destroyed. A message
    delivered to both (published in the microseconds between the new subscription's creation
    and the old one's removal, once DDS has matched the new one) would be recorded twice;
    discovery takes far longer than that. What a transient local publisher delivers to the
    new subscription as history (again) is skipped by its source timestamp."""

    def __init__(self, recorder: 'Recorder', now):
        from rclpy.impl.implementation_singleton import rclpy_implementation
        self._rclpy = rclpy_implementation
        self._node = Node(f'{recorder.get_name()}_take', context=recorder.context,
                          namespace=recorder.get_namespace(), start_parameter_services=False,
                          enable_rosout=False)
        self._put, self._now, self._live = recorder.writer.put, now, recorder._live
        self._lock = threading.Lock()
        self._entries: dict[object, _Entry] = {}   # subscription -> entry
        self._changed = True
        self._wake = self._node.create_guard_condition(lambda: None)
        self._stop = False
        #: what stopped the thread (not a shutdown of the context), for the recorder's log
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._loop, name='recorder-take', daemon=True)
        self._thread.start()

    def add(self, msg_class, name: str, qos, cid: int, replaces=None):
        """A raw subscription of ``name`` recorded on channel ``cid``, replacing the
        subscription ``replaces`` (drained once and destroyed) if given."""
        latched = qos.durability == DurabilityPolicy.TRANSIENT_LOCAL
        sub = self._node.create_subscription(msg_class, name, lambda _: None, qos, raw=True)
        with self._lock:
            skip = None
            if replaces is not None:
                old = self._retire(replaces)
                if latched and old is not None and old.seen:
                    skip = set(old.seen)
            self._entries[sub] = _Entry(sub, cid, latched, skip)
            self._changed = True
        self._wake.trigger()
        if replaces is not None:
            self._node.destroy_subscription(replaces)  # deferred while the thread holds it
        return sub

    def remove(self, sub) -> None:
        """Stop recording ``sub``: drained once, then destroyed."""
        with self._lock:
            self._retire(sub)
            self._changed = True
        self._wake.trigger()
        self._node.destroy_subscription(sub)

    def _retire(self, sub) -> '_Entry | None':
        """Under the lock: take what ``sub`` holds, once, and forget it."""
        entry = self._entries.pop(sub, None)
        if entry is not None:
            try:
                with sub.handle:
                    while self._take(entry, sub.handle.take_message, sub.msg_type) \
                            == TAKE_BURST:
                        pass
            except InvalidHandle:
                pass
        return entry

    def _take(self, entry: _Entry, take, msg_type) -> int:
        """Under the lock: take up to :data:`TAKE_BURST` messages of one subscription; the
        number taken (after :meth:`close` they are taken and dropped)."""
        put, now, cid = self._put, self._now, entry.cid
        if not self._live[0]:
            put = _drop
        seen = entry.seen
        if seen is None:                # the common case: nothing but take and queue
            for n in range(TAKE_BURST):
                got = take(msg_type, True)
                if got is None:
                    return n
                put((cid, now(), got[0]))
            return TAKE_BURST
        skip = entry.skip               # transient local: its history may come again
        for n in range(TAKE_BURST):
            got = take(msg_type, True)
            if got is None:
                return n
            stamp = got[1]['source_timestamp']
            if skip is not None and stamp in skip:
                skip.discard(stamp)
                continue
            seen.append(stamp)
            put((cid, now(), got[0]))
        return TAKE_BURST

    def _loop(self) -> None:
        """Wait, take every ready subscription, and after a pass that found little, let
        messages gather for :data:`TAKE_GATHER` s (the wait set's cost is per pass, not
        per message). The handles stay entered until the set changes."""
        context = self._node.context
        ctx = context.handle
        wake = self._wake.handle
        stack = contextlib.ExitStack()
        subs, wait_set = [], None
        try:
            while not self._stop:
                with self._lock:
                    if self._changed or wait_set is None:
                        stack.close()       # a removed subscription is destroyed here
                        stack = contextlib.ExitStack()
                        subs = [(sub, sub.handle) for sub in self._entries]
                        for _, handle in subs:
                            stack.enter_context(handle)
                        stack.enter_context(wake)
                        wait_set = self._rclpy.WaitSet(len(subs), 1, 0, 0, 0, 0, ctx)
                        self._changed = False
                wait_set.clear_entities()
                for _, handle in subs:
                    wait_set.add_subscription(handle)
                wait_set.add_guard_condition(wake)
                wait_set.wait(100_000_000)     # [ns]; a change or close() wakes it
                ready = set(wait_set.get_ready_entities('subscription'))
                if not ready:
                    if not context.ok():        # shut down (Ctrl-C in the bring-up)
                        return
                    continue
                taken = 0
                with self._lock:
                    for sub, handle in subs:
                        if handle.pointer in ready:
                            entry = self._entries.get(sub)
                            if entry is not None:   # removed meanwhile: never again
                                taken += self._take(entry, handle.take_message, sub.msg_type)
                if taken < TAKE_GATHER_BELOW:
                    time.sleep(TAKE_GATHER)
        except Exception as exc:  # noqa: BLE001 - kept for the recorder's log
            if not self._stop and context.ok():   # else: shut down under it
                self.error = exc
        finally:
            with self._lock:
                stack.close()

    def close(self) -> None:
        """Stop the thread and destroy the helper node (idempotent)."""
        if self._stop:
            return
        self._stop = True
        self._wake.trigger()
        self._thread.join(timeout=5.0)
        self._node.destroy_node()


def make_executor(context):
    """rclpy's C++ EventsExecutor (Jazzy: rclpy.experimental) if available, else the
    SingleThreadedExecutor; the events executor dispatches a raw message several times faster
    (benchmarks/bench_recorder.py)."""
    try:
        from rclpy.experimental import EventsExecutor
        return EventsExecutor(context=context)
    except (ImportError, OSError, ValueError):   # faulthandler needs a real stderr
        return rclpy.executors.SingleThreadedExecutor(context=context)


def _parse_run_info(items) -> dict:
    from pbc_formation.bag.errors import BagError
    info = {}
    for item in items:
        key, sep, value = item.partition('=')
        if not sep or not key:
            raise BagError(f'--run-info: invalid item {item!r}; expected KEY=VALUE')
        info[key] = value
    return info


def _drain(executor, node: Recorder, context, quiet: float = 0.1, cap: float = 1.0) -> None:
    """At the stop, take the messages still in flight: spin until ``quiet`` seconds pass
    without a new one, ``cap`` seconds at most."""
    last, end = node.received(), time.monotonic() + cap
    calm = time.monotonic() + quiet
    while context.ok() and time.monotonic() < min(end, calm):
        executor.spin_once(timeout_sec=quiet / 4)
        n = node.received()
        if n != last:
            last, calm = n, time.monotonic() + quiet


def run(args, ros_args=None) -> int:
    """Record until SIGINT/SIGTERM (or ``args.duration``), then take what is still in flight
    (:func:`_drain`, 1 s at most); the bag is finished either way."""
    import signal
    run_info = _parse_run_info(args.run_info)
    context = rclpy.context.Context()
    rclpy.init(args=ros_args, context=context)
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set())
                for sig in (signal.SIGINT, signal.SIGTERM)}
    node = None
    try:
        node = Recorder(output=args.output, topics=args.topics, run_info=run_info,
                        context=context)
        executor = make_executor(context)
        executor.add_node(node)
        deadline = None if args.duration is None else time.monotonic() + args.duration
        while context.ok() and not stop.is_set() and (
                deadline is None or time.monotonic() < deadline):
            executor.spin_once(timeout_sec=0.1)
        _drain(executor, node, context)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            counts = node.close()
            node.destroy_node()
            print(f'{node.output}: {sum(counts.values())} messages on {len(counts)} topics',
                  file=sys.stderr)
        rclpy.try_shutdown(context=context)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0
