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
    # the stall attribution matched the feeder's frames to the controller's (stamps)
    lost = ctrl['lost_start'] + ctrl['lost_mid'] + ctrl['lost_end']
    assert 0 <= lost <= ctrl['frames'] - ctrl['answered'] and lost < ctrl['frames'] // 2
    assert ctrl['late'] == ctrl['feeder'] + ctrl['queue'] + ctrl['compute'] + ctrl['sum']
    assert ctrl['sink_cpu_s'] > 0
    assert 'latency_p99_ms' in format_table(rows)


def _bench():
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    from benchmarks import bench_nodes
    return bench_nodes


P = 4_166_667       # one period at 240 Hz [ns]


def _feed(n, t0=10**18):
    """n frames a period apart, each published 0.1 ms after its stamp."""
    return [(t0 + k * P, t0 + k * P + 100_000) for k in range(n)]


def test_attribution_counts_lost_frames_by_where_they_were_lost():
    feed = _feed(20)
    kept = [k for k in range(20) if k not in (0, 1, 7, 8, 19)]
    stamps = [feed[k][0] for k in kept]
    out = _bench().attribute_stalls(feed, stamps, [200_000] * len(kept),
                                    [500_000] * len(kept), P)
    assert (out['lost_start'], out['lost_mid'], out['lost_end']) == (2, 2, 1)
    assert out['late'] == 0
    # runs of lost frames are stalls: at the start, frames 7-8, the last one
    assert [s[1] for s in out['stalls']] == [2, 2, 1]
    assert out['stalls'][1][0] == round(7 * P * 1e-9, 3)
    skipped = _bench().attribute_stalls(feed, stamps, [200_000] * len(kept),
                                        [500_000] * len(kept), P, skip=2)
    assert skipped['lost_start'] == 0 and skipped['lost_mid'] == 2


def test_attribution_blames_the_part_of_the_way_that_took_a_period():
    feed = _feed(6)
    feed[1] = (feed[1][0], feed[1][0] + 2 * P)       # the feeder's own publish was slow
    stamps = [s for s, _ in feed]
    queue = [200_000, 2 * P + 300_000, 2 * P, 300_000, 3 * P // 4, 300_000]
    latency = [500_000, 2 * P + 500_000, 2 * P + 200_000, 2 * P, 3 * P // 2, 400_000]
    # frame 2 waited two periods to be processed, frame 3 was computed for ~2 periods,
    # frame 4 was late by the sum of its parts, frame 5 in time
    pauses = [(feed[4][0] + P + 100_000, feed[4][0] + P + 200_000)]   # during frame 4 only
    out = _bench().attribute_stalls(feed, stamps, queue, latency, P, pauses)
    assert out['late'] == 4
    assert (out['feeder'], out['queue'], out['compute'], out['sum']) == (1, 1, 1, 1)
    assert out['gc'] == 1
    assert out['lost_start'] == out['lost_mid'] == out['lost_end'] == 0
    assert out['stalls'] == [(round(P * 1e-9, 3), 4, round((2 * P + 500_000) * 1e-6, 1),
                              'feeder')]


def test_attribution_of_a_feed_nothing_answered():
    out = _bench().attribute_stalls(_feed(5), [], [], [], P)
    assert out['lost_start'] == 5 and out['late'] == 0 and out['stalls'][0][1:] == (5, 0, 'lost')
    text = _bench()._worst_stalls([(0.1, 3, 9.0, 'queue'), (0.5, 1, 50.0, 'feeder'),
                                   (0.9, 7, 20.0, 'lost')], keep=2)
    assert text == '0.1s:3fr/9ms queue 0.9s:7fr/20ms lost (+1)'
    assert _bench().attribute_stalls([], [], [], [], P)['stalls'] == []


def test_controller_warns_of_per_robot_torques_for_a_large_fleet(ctx, tmp_path, capfd):
    from rclpy.parameter import Parameter

    from pbc_formation.nodes.controller import ControllerNode
    bench = _bench()
    for n, output, warned, topics in ((16, 'per_robot', True, 16), (16, 'auto', False, 1),
                                      (8, 'per_robot', False, 8)):
        node = ControllerNode(context=ctx, parameter_overrides=[
            Parameter('config_file', value=str(bench.fleet_config(n, tmp_path))),
            Parameter('torque_output', value=output)])
        try:
            assert len(node.torque_publishers()) == topics    # auto: the fleet topic
        finally:
            node.destroy_node()
        err = capfd.readouterr().err
        assert ('per-robot torque topics' in err) == warned, (n, output, err)


def test_feeder_sends_its_first_frame_after_the_start_message(ctx, tmp_path):
    """The feed starts on a message from the benchmark's process over DDS (the proof that
    this process has sent to the feeder's, docs/performance.md, Controller stalls), not on
    the matches alone: matched and ready, the feeder publishes nothing until it arrives."""
    import time

    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    from geometry_msgs.msg import PoseArray
    from std_msgs.msg import Empty

    from pbc_formation.nodes import topics as tp
    bench = _bench()
    from benchmarks.mocap_feeder import START_TOPIC
    node = Node('start_probe', context=ctx)
    frames = []
    node.create_subscription(PoseArray, tp.POSE_ARRAY, frames.append, tp.RELIABLE, raw=True)
    start = node.create_publisher(Empty, START_TOPIC, tp.LATCHED)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    feeder = bench._Helper('feed', '--config', str(bench.fleet_config(4, tmp_path)),
                           '--frames', '24', '--timeout', '60')
    try:
        deadline = time.monotonic() + 60.0
        while not (feeder.said('ready') and start.get_subscription_count() > 0):
            assert time.monotonic() < deadline and feeder.proc.poll() is None
            executor.spin_once(timeout_sec=0.05)
        quiet = time.monotonic() + 0.5
        while time.monotonic() < quiet:
            executor.spin_once(timeout_sec=0.05)
        assert frames == [] and not feeder.said('end')   # matched, ready, and silent
        start.publish(Empty())
        while not (feeder.said('end') and len(frames) == 24):
            assert time.monotonic() < deadline
            executor.spin_once(timeout_sec=0.05)
        assert feeder.result(timeout=30)['frames'] == 24
    finally:
        feeder.stop()
        executor.shutdown()
        node.destroy_node()
