"""Helper processes of the controller-node benchmark (``bench_nodes``): a mocap feeder and a
torque sink, each its own rclpy process as a mocap driver and the robots' drivers would be.

``python -m benchmarks.mocap_feeder feed --config FILE --frames K [--rate HZ] [--trace F]``
    publishes ``mocap/poses`` (PoseArray, CDR bytes of :class:`PoseArrayCodec`) on a
    wall-clock schedule at ``rate`` (default: the config's ``control_rate``; after a late
    frame the next one waits at least half a period, no bursts) for exactly K frames, each
    stamped with the system clock at publication (as a mocap driver does). It starts when
    told, over DDS: once its publisher has a subscription and its subscription to
    :data:`START_TOPIC` a publisher it prints ``ready``, and it sends its first frame when a
    message on :data:`START_TOPIC` arrives, which the benchmark publishes from the
    controller's process once both sides of every match are up (the controller's
    subscription has seen this publisher, the sink's subscriptions the controller's
    publishers). A reliable reader that has not matched the writer yet drops the first
    frames, or holds later ones until the writer's next heartbeat; and the start message is
    the proof that the controller's process has sent to this process: Fast DDS opens a
    shared-memory port on the first packet to it, and that opening can sleep a listener
    period (333 ms) holding the sending process's send lock and the sending reader's lock
    (docs/performance.md, Controller stalls), which without it happens on the controller's
    first ACKNACK, 70 ms after the match, in the first frames. With ``--hello`` (the
    benchmark's rows) ``ready`` also waits for this process's :class:`Hello` to be
    acknowledged by the controller's and the sink's: then every pair of the three processes
    has exchanged packets both ways before the feed. The poses: the
    config's formation, 20 % too large, turning about its centre at 0.2 rad/s, robots
    heading along their path (smooth, so the differentiated velocities are sane). After the
    last frame it prints ``end`` at once (the benchmark stops the controller's stale-input
    watchdog then: the end of the stream is not a fault), waits 0.5 s for the reliable
    delivery of the last frames and prints one JSON line: frames, wall time, the feeder's
    own lateness (publication time - schedule) p50 / p99 / max [ms], its own part of the
    latency (stamp -> ``publish`` returned) p99 / max [ms], the frames where that alone
    exceeded one period (``feeder_slow``: late through no fault of the controller) and its
    CPU time [s]. ``--trace F``: (stamp, publish returned) of every frame [ns] to ``F``
    (``.npy``), for the benchmark's stall attribution.

``python -m benchmarks.mocap_feeder sink --config FILE --topics fleet|per_robot [--hello]``
    subscribes to the controller's wheel torques (``formation/wheel_torques`` or every
    ``<robot>/wheel_torques``; raw, not deserialized; rclpy's events executor, as cheap per
    message as rclpy gets: the sink shares the machine with the controller it measures),
    prints ``ready`` once every subscription has matched a publisher (and, ``--hello``, its
    :class:`Hello` was acknowledged) and counts the
    messages until SIGINT / SIGTERM; prints one JSON line: messages received and its CPU
    time [s].

Both loops are bounded in count and time (at most ``--timeout`` seconds, default 120).
Both freeze their start-up heap (``gc.freeze()``, no collection traverses it) once set up;
``--priority P`` runs a helper at SCHED_FIFO priority P (:mod:`pbc_formation.nodes.realtime`;
a mocap driver or a robot's driver has a machine of its own, which this stands in for).
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import time


#: the benchmark's start signal to the feeder, and the hello of every process of a
#: controller row (std_msgs/Empty, ``topics.LATCHED``)
START_TOPIC = 'mocap_feeder/start'
HELLO_TOPIC = 'mocap_feeder/hello'
HELLO_PROCESSES = 3         # the controller's (the benchmark), the feeder's, the sink's


class Hello:
    """This process's hello to the other processes of a controller row, on ``node``: once
    the hello subscriptions of all :data:`HELLO_PROCESSES` have matched, :meth:`acked`
    publishes one message, and is true once every one of them acknowledged it. An
    acknowledged message is the proof that this process and each other one have sent each
    other a packet (the message, its ACKNACK), so that every shared-memory port between them
    is open: Fast DDS opens one on the first packet to it, and the opening can sleep 333 ms
    holding the sender's send lock (docs/performance.md, Controller stalls)."""

    def __init__(self, node):
        from std_msgs.msg import Empty

        from pbc_formation.nodes import topics as tp
        self._empty = Empty
        self.pub = node.create_publisher(Empty, HELLO_TOPIC, tp.LATCHED)
        self.sub = node.create_subscription(Empty, HELLO_TOPIC, lambda _msg: None, tp.LATCHED)
        self.sent = False

    def acked(self) -> bool:
        from rclpy.duration import Duration
        if not self.sent:
            if self.pub.get_subscription_count() < HELLO_PROCESSES:
                return False
            self.pub.publish(self._empty())
            self.sent = True
        return self.pub.wait_for_all_acked(Duration(seconds=0))


def _config(path):
    from pbc_formation.core.config import load_config
    return load_config(path)


def _settle(priority: int) -> None:
    """After set-up: freeze the heap, and SCHED_FIFO at ``priority`` (0: none)."""
    import gc

    from pbc_formation.nodes.realtime import set_fifo_priority
    gc.freeze()
    problem = set_fifo_priority(priority)
    if problem:
        print(f'mocap_feeder: priority {priority}: {problem}', file=sys.stderr)


def feed(args) -> dict:
    import numpy as np
    import rclpy
    from rclpy.node import Node

    from geometry_msgs.msg import PoseArray
    from std_msgs.msg import Empty

    from pbc_formation.nodes.msgs.poses import PoseArrayCodec
    from pbc_formation.nodes import topics as tp
    cfg = _config(args.config)
    rate = args.rate or cfg.values['control_rate']
    period_ns = int(round(1e9 / rate))
    ox, oy = cfg.formation.ox * 1.2, cfg.formation.oy * 1.2
    radius = np.hypot(ox, oy)
    angle0 = np.arctan2(oy, ox)
    omega = 0.2
    codec = PoseArrayCodec(cfg.fleet.n)
    rclpy.init(args=[])
    node = Node('mocap_feeder')
    pub = node.create_publisher(PoseArray, tp.POSE_ARRAY, tp.RELIABLE)
    started = []
    start = node.create_subscription(Empty, START_TOPIC, started.append, tp.LATCHED)
    hello = Hello(node) if args.hello else None
    give_up = time.monotonic() + args.timeout
    while not (pub.get_subscription_count() > 0 and start.get_publisher_count() > 0 and
               (hello is None or hello.acked())) and time.monotonic() < give_up:
        time.sleep(0.05)
    print('ready', flush=True)
    while not started and time.monotonic() < give_up:
        rclpy.spin_once(node, timeout_sec=0.05)
    _settle(args.priority)
    late = []
    own = []            # stamp -> publish returned [ns]
    trace = np.zeros((args.frames, 2), np.int64)
    t0 = time.time_ns()
    nxt = t0
    for k in range(args.frames):
        while True:
            now = time.time_ns()
            if now >= nxt:
                break
            time.sleep((nxt - now) * 1e-9)   # the stamp is taken at publication anyway
        t = k / rate
        a = angle0 + omega * t
        x, y = radius * np.cos(a), radius * np.sin(a)
        th = a + math.pi / 2
        stamp = time.time_ns()
        pub.publish(codec.encode(x, y, th, stamp))
        done = time.time_ns()
        trace[k] = stamp, done
        own.append(done - stamp)
        late.append(stamp - nxt)
        # a feeder descheduled by other load must not burst: frames closer than the
        # controller's sync tolerance would count as one; keep at least half a period
        nxt = max(nxt + period_ns, time.time_ns() + period_ns // 2)
        if time.monotonic() > give_up:
            break
    wall = (time.time_ns() - t0) * 1e-9
    print('end', flush=True)
    if args.trace:
        np.save(args.trace, trace[:len(late)])
    time.sleep(0.5)      # reliable delivery of the last frames before the writer goes
    node.destroy_node()
    rclpy.try_shutdown()
    lat = np.asarray(late, float) * 1e-6
    own = np.asarray(own, float)
    return {'frames': len(late), 'wall_s': wall,
            'feeder_late_p50_ms': float(np.percentile(lat, 50)),
            'feeder_late_p99_ms': float(np.percentile(lat, 99)),
            'feeder_late_max_ms': float(lat.max()),
            'feeder_own_p99_ms': float(np.percentile(own, 99)) * 1e-6,
            'feeder_own_max_ms': float(own.max()) * 1e-6,
            'feeder_slow': int(np.sum(own > period_ns)), 'cpu_s': time.process_time()}


def sink(args) -> dict:
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import ExternalShutdownException
    from rclpy.experimental import EventsExecutor
    from rclpy.node import Node

    from sensor_msgs.msg import JointState

    from pbc_formation.nodes import topics as tp
    cfg = _config(args.config)
    ctx = Context()
    rclpy.init(context=ctx, args=[])
    node = Node('torque_sink', context=ctx)
    count = [0]

    def on_msg(_raw):
        count[0] += 1
    names = [tp.FLEET_TORQUES] if args.topics == 'fleet' else [
        tp.robot_topic(r, tp.WHEEL_TORQUES) for r in cfg.fleet.names]
    subs = [node.create_subscription(JointState, n, on_msg, tp.RELIABLE, raw=True,
                                     **tp.QUIET_SUB)
            for n in names]
    stop = [False]

    def on_signal(*_):
        stop[0] = True
    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    give_up = time.monotonic() + args.timeout
    hello = Hello(node) if args.hello else None
    executor = EventsExecutor(context=ctx)
    executor.add_node(node)
    _settle(args.priority)
    said = False
    try:
        while not stop[0] and time.monotonic() < give_up:
            executor.spin_once(timeout_sec=0.1)
            if not said and all(s.get_publisher_count() > 0 for s in subs) and \
                    (hello is None or hello.acked()):
                print('ready', flush=True)
                said = True
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    executor.shutdown()
    del subs
    node.destroy_node()
    rclpy.try_shutdown(context=ctx)
    return {'received': count[0], 'cpu_s': time.process_time()}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog='python -m benchmarks.mocap_feeder',
                                     description=__doc__.split('\n\n')[0])
    sub = parser.add_subparsers(dest='role', required=True)
    f = sub.add_parser('feed')
    f.add_argument('--config', required=True)
    f.add_argument('--frames', type=int, required=True)
    f.add_argument('--rate', type=float, default=None)
    f.add_argument('--timeout', type=float, default=120.0)
    f.add_argument('--priority', type=int, default=0)
    f.add_argument('--trace', default=None)
    f.add_argument('--hello', action='store_true')
    s = sub.add_parser('sink')
    s.add_argument('--config', required=True)
    s.add_argument('--topics', choices=('fleet', 'per_robot'), required=True)
    s.add_argument('--timeout', type=float, default=120.0)
    s.add_argument('--priority', type=int, default=0)
    s.add_argument('--hello', action='store_true')
    args = parser.parse_args(argv)
    out = feed(args) if args.role == 'feed' else sink(args)
    print(json.dumps(out), flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
