"""BagWriter / BagReader / recovery round trips, without DDS (tmp_path only)."""

from pathlib import Path
import struct
import time

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseArray, PoseStamped, TwistStamped
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from nav_msgs.msg import Odometry
import pytest
import rclpy
from rcl_interfaces.msg import Log
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.highlevel import AnyReader
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, Char, Float64MultiArray
from visualization_msgs.msg import MarkerArray
import yaml

from pbc_formation.bag.errors import BagError
from pbc_formation.bag.reader import BagReader
from pbc_formation.bag.recover import recover_bag, scan_mcap
from pbc_formation.bag.schema import message_definition, SEPARATOR, type_hash
from pbc_formation.bag.writer import BagWriter, qos_dict

T0 = 1_700_000_000_000_000_000


def _pose(i):
    m = PoseStamped()
    m.header.frame_id = 'world'
    m.header.stamp.sec = i
    m.pose.position.x = float(i)
    return m


def _write(path, n=300, run_info=None, **kw):
    with BagWriter(path, run_info=run_info or {'scheme': 'apbvc', 'seed': 3}, **kw) as w:
        w.add_topic('/r1/pose', 'geometry_msgs/msg/PoseStamped', [qos_dict('best_effort')])
        w.add_topic('/mocap/poses', 'geometry_msgs/msg/PoseArray', [qos_dict()])
        w.add_topic('/sim/energy', 'std_msgs/msg/Float64MultiArray', [qos_dict()])
        for i in range(n):
            t = T0 + i * 10_000_000
            w.write('/r1/pose', serialize_message(_pose(i)), t)
            w.write('/mocap/poses', serialize_message(PoseArray(poses=[_pose(i).pose] * 3)),
                    t + 1)
            if i % 2 == 0:
                w.write('/sim/energy', serialize_message(Float64MultiArray(data=[i, 1.0])),
                        t + 2)
    return Path(path)


def test_definition_is_flattened_like_rosbag2():
    text = message_definition('geometry_msgs/msg/PoseStamped')
    assert text.startswith('std_msgs/Header header\ngeometry_msgs/Pose pose\n' + SEPARATOR)
    names = [line for line in text.splitlines() if line.startswith('MSG: ')]
    assert names == ['MSG: std_msgs/Header', 'MSG: builtin_interfaces/Time',
                     'MSG: geometry_msgs/Pose', 'MSG: geometry_msgs/Point',
                     'MSG: geometry_msgs/Quaternion']
    assert text.count(SEPARATOR + '\n') == 5
    assert 'MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n' in text
    assert message_definition('geometry_msgs/PoseStamped') == text
    for bad in ('no_such_pkg/msg/Nothing', 'geometry_msgs/srv/PoseStamped', 'PoseStamped'):
        with pytest.raises(BagError):
            message_definition(bad)


RECORDED_TYPES = [PoseStamped, PoseArray, Float64MultiArray, Clock, JointState, Odometry,
                  DiagnosticArray, MarkerArray, TwistStamped, Bool, Log, Char]


def test_type_hash_is_the_one_rclpy_announces(ctx):
    """The topic_type_hash written for every type the suite records is the RIHS01 hash rclpy
    announces for its publishers; a type rosbags hashes differently (a char field) gets ''."""
    node = rclpy.create_node('type_hash_probe', context=ctx)
    try:
        want = {}
        for i, cls in enumerate(RECORDED_TYPES):
            node.create_publisher(cls, f'probe{i}', 1)
            want[f'/probe{i}'] = f'{cls.__module__.split(".")[0]}/msg/{cls.__name__}'
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and not all(
                node.get_publishers_info_by_topic(t) for t in want):
            time.sleep(0.01)
        for topic, msgtype in want.items():
            (info,) = node.get_publishers_info_by_topic(topic)
            announced = str(info.topic_type_hash)
            assert announced.startswith('RIHS01_')
            assert type_hash(msgtype) == ('' if msgtype == 'std_msgs/msg/Char' else announced)
    finally:
        node.destroy_node()


def test_round_trip_mcap_and_rosbags_agree(tmp_path):
    bag = _write(tmp_path / 'run')
    assert sorted(p.name for p in bag.iterdir()) == ['metadata.yaml', 'run_0.mcap']
    expected = {'/r1/pose': ('geometry_msgs/msg/PoseStamped', 300),
                '/mocap/poses': ('geometry_msgs/msg/PoseArray', 300),
                '/sim/energy': ('std_msgs/msg/Float64MultiArray', 150)}
    with BagReader(bag) as reader:
        got = {n: (t.type, t.count) for n, t in reader.topics.items()}
        assert got == expected
        assert reader.profile == 'ros2'
        assert reader.run_info == {'scheme': 'apbvc', 'seed': '3'}
        start, end = reader.start_ns, reader.end_ns
        assert (start, end) == (T0, T0 + 299 * 10_000_000 + 1)
        fast = reader.scan(with_data=['/mocap/poses'])
        for name in expected:
            slow = [(m.log_time, m.data) for m in reader.messages([name])]
            assert list(fast[name][0]) == [t for t, _ in slow]
        assert fast['/mocap/poses'][1] == [m.data for m in reader.messages(['/mocap/poses'])]
        assert fast['/r1/pose'][1] is None
        decoded = list(reader.decoded(['/r1/pose']))
        assert [m.pose.position.x for _, _, m in decoded] == [float(i) for i in range(300)]
    # rosbags reads the directory (metadata.yaml + MCAP) with the same content
    with AnyReader([bag]) as reader:
        got = {c.topic: (c.msgtype, c.msgcount) for c in reader.connections}
        assert got == expected
        assert reader.start_time == start and reader.end_time == end + 1   # end exclusive
        n = 0
        for conn, _, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            n += 1
        assert n == 750 and msg.__msgtype__ in {t for t, _ in expected.values()}
        qos = {c.topic: c.ext.offered_qos_profiles[0].reliability.name for c in
               reader.connections}
        assert qos['/r1/pose'] == 'BEST_EFFORT' and qos['/mocap/poses'] == 'RELIABLE'
    # the mcap reader decodes with the embedded ros2msg schemas alone (as Foxglove does)
    with open(bag / 'run_0.mcap', 'rb') as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        counts = {}
        for schema, channel, _, msg in reader.iter_decoded_messages():
            assert schema.encoding == 'ros2msg' and channel.message_encoding == 'cdr'
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
        assert counts == {n: c for n, (_, c) in expected.items()}
    meta = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert meta['version'] == 9 and meta['storage_identifier'] == 'mcap'
    assert meta['message_count'] == 750
    assert meta['custom_data']['pbc_formation.state'] == 'complete'
    recorded = {t['topic_metadata']['name']: t['message_count']
                for t in meta['topics_with_message_count']}
    assert recorded == {n: c for n, (_, c) in expected.items()}


def test_provisional_metadata_and_idempotent_close(tmp_path):
    w = BagWriter(tmp_path / 'b', run_info={'scheme': 'pbvc'}).open()
    meta = yaml.safe_load((tmp_path / 'b' / 'metadata.yaml').read_text())
    assert meta['rosbag2_bagfile_information']['custom_data']['pbc_formation.state'] == \
        'recording'
    w.add_topic('/x', 'std_msgs/msg/Float64MultiArray')
    w.write('/x', serialize_message(Float64MultiArray(data=[1.0])), T0)
    w.close()
    w.close()
    with pytest.raises(BagError):
        w.write('/x', b'', T0)
    assert BagReader(tmp_path / 'b').topics['/x'].count == 1
    with pytest.raises(BagError, match='not an empty directory'):
        BagWriter(tmp_path / 'b').open()


def test_data_reaches_the_file_every_flush_period(tmp_path):
    now = [0.0]
    w = BagWriter(tmp_path / 'b', chunk_size=10**9, flush_period=1.0, clock=lambda: now[0])
    w.open()
    w.add_topic('/p', 'geometry_msgs/msg/PoseStamped')
    mcap = tmp_path / 'b' / 'b_0.mcap'
    for i in range(50):                  # 0.98 s of messages: still in memory
        now[0] = i * 0.02
        w.write('/p', serialize_message(_pose(i)), T0 + i)
    assert len(scan_mcap(mcap).messages) == 0
    now[0] = 1.0
    assert w.flush_if_due()              # the recorder's timer calls this
    assert len(scan_mcap(mcap).messages) == 50
    now[0] = 1.5
    w.write('/p', serialize_message(_pose(50)), T0 + 50)
    assert len(scan_mcap(mcap).messages) == 50
    now[0] = 2.0
    w.write('/p', serialize_message(_pose(51)), T0 + 51)   # writing past the period flushes
    assert len(scan_mcap(mcap).messages) == 52
    w.close()


def test_recover_keeps_every_complete_message_before_the_cut(tmp_path):
    bag = _write(tmp_path / 'full', n=400, chunk_size=4096)
    data = (bag / 'full_0.mcap').read_bytes()
    with BagReader(bag) as reader:
        all_msgs = [(m.topic, m.log_time, m.data) for m in reader.messages()]
    ends = _message_record_ends(data)
    assert len(ends) == len(all_msgs)
    previous = -1
    for frac in (0.05, 0.3, 0.5, 0.77, 0.95, 0.999):
        cut = int(len(data) * frac)
        target = tmp_path / f'cut{frac}'
        target.mkdir()
        (target / 'metadata.yaml').write_text((bag / 'metadata.yaml').read_text())
        (target / 'full_0.mcap').write_bytes(data[:cut])
        with pytest.raises(BagError, match='bag recover'):
            BagReader(target)
        report = recover_bag(target)
        assert report.damage == []          # a cut, not damage
        assert (target / 'full_0.mcap.damaged').stat().st_size == cut
        with BagReader(target) as reader:
            got = [(m.topic, m.log_time, m.data) for m in reader.messages()]
            assert reader.run_info == {'scheme': 'apbvc', 'seed': '3'}
        # a prefix of the original (in log-time order, per topic) ...
        for topic in {t for t, _, _ in all_msgs}:
            orig = [m for m in all_msgs if m[0] == topic]
            kept = [m for m in got if m[0] == topic]
            assert kept == orig[:len(kept)]
        # ... holding exactly the messages whose records end before the cut (chunks are
        # uncompressed, so a cut chunk still gives its complete records)
        assert len(got) == sum(1 for end in ends if end <= cut)
        assert len(got) >= previous
        previous = len(got)
        assert sum(report.counts.values()) == len(got)
    assert previous == len(all_msgs)


def _message_record_ends(data):
    """File offsets where each message record ends (the oracle for a cut file)."""
    ends, pos = [], 8
    while pos + 9 <= len(data):
        op, length = struct.unpack_from('<BQ', data, pos)
        body = pos + 9
        if op == 0x06:   # chunk: 8+8+8+4 bytes, compression string, u64 records length
            (clen,) = struct.unpack_from('<I', data, body + 28)
            rec = body + 32 + clen + 8
            rend = rec + struct.unpack_from('<Q', data, body + 32 + clen)[0]
            while rec < rend:
                iop, ilen = struct.unpack_from('<BQ', data, rec)
                if iop == 0x05:
                    ends.append(rec + 9 + ilen)
                rec += 9 + ilen
        elif op == 0x0F:   # data end
            break
        pos = body + length
    return ends


def test_recover_garbage_is_one_line_error(tmp_path):
    (tmp_path / 'b').mkdir()
    (tmp_path / 'b' / 'x.mcap').write_bytes(b'not an mcap at all')
    with pytest.raises(BagError, match='not an MCAP file'):
        recover_bag(tmp_path / 'b')


def test_deserialize_written_bytes_roundtrip(tmp_path):
    bag = _write(tmp_path / 'b', n=3)
    with BagReader(bag) as reader:
        raw = next(reader.messages(['/mocap/poses']))
    msg = deserialize_message(raw.data, PoseArray)
    assert len(msg.poses) == 3


# -- the writer process (the recorder's) ------------------------------------------------------
def test_writer_process_writes_what_it_is_sent_in_order(tmp_path):
    """Messages of the hot path (``sink``) and of ``put``, requests between them, counts,
    on the disk before the close (the child flushes on its own), the bag read back: every
    message once, in order, the bytes unchanged."""
    from pbc_formation.bag.writer import WriterProcess
    proc = WriterProcess(tmp_path / 'b', run_info={'scheme': 'apbvc'}, flush_period=0.2)
    assert proc.path == tmp_path / 'b'
    pose = proc.add_topic('/p', 'geometry_msgs/msg/PoseStamped', [qos_dict()])
    frames, header = proc.sink
    sent = [serialize_message(_pose(i)) for i in range(3000)]
    for i, raw in enumerate(sent[:1000]):
        frames.extend((header.pack(pose, T0 + i, len(raw)), raw))
    clock = proc.add_topic('/clock', 'rosgraph_msgs/msg/Clock')   # after the buffered ones
    assert proc.add_topic('/p', 'geometry_msgs/msg/PoseStamped') == pose
    with pytest.raises(BagError, match='differs'):
        proc.add_topic('/p', 'std_msgs/msg/Bool')
    proc.send()
    for i, raw in enumerate(sent[1000:], 1000):
        proc.put((pose, T0 + i, raw))
    proc.put((clock, T0, serialize_message(Clock())))
    assert proc.counts == {'/p': 3000, '/clock': 1} and proc.pending == 0
    deadline = time.monotonic() + 10                # flushed, fsync-ed: crash-safe
    while len(scan_mcap(tmp_path / 'b' / 'b_0.mcap').messages) < 3001 and \
            time.monotonic() < deadline:
        time.sleep(0.01)
    assert len(scan_mcap(tmp_path / 'b' / 'b_0.mcap').messages) == 3001
    proc.close()
    proc.close()
    assert proc.counts == {'/p': 3000, '/clock': 1}
    with BagReader(tmp_path / 'b') as reader:
        got = [(m.log_time, m.data) for m in reader.messages(['/p'])]
        assert reader.run_info['scheme'] == 'apbvc'
    assert got == [(T0 + i, raw) for i, raw in enumerate(sent)]
    meta = yaml.safe_load((tmp_path / 'b' / 'metadata.yaml').read_text())
    assert meta['rosbag2_bagfile_information']['custom_data']['pbc_formation.state'] == \
        'complete'


def test_writer_process_refuses_a_used_directory_in_one_line(tmp_path):
    from pbc_formation.bag.writer import WriterProcess
    (tmp_path / 'b').mkdir()
    (tmp_path / 'b' / 'x').write_text('x')
    with pytest.raises(BagError, match='exists and is not an empty directory'):
        WriterProcess(tmp_path / 'b')


def test_writer_process_failure_is_kept_and_raised_at_close(tmp_path):
    """A full disk (here the file-size limit the child inherits) stops the writing: the error
    reaches :attr:`error` (``check``) and ``close`` raises it; a dead child too."""
    import resource
    import signal
    from pbc_formation.bag.writer import WriterProcess
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    old = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)     # EFBIG instead of the signal
    resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, hard))
    try:
        proc = WriterProcess(tmp_path / 'full', flush_period=0.05)
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        signal.signal(signal.SIGXFSZ, old)
    cid = proc.add_topic('/p', 'geometry_msgs/msg/PoseStamped')
    raw = serialize_message(_pose(1))
    deadline = time.monotonic() + 20
    while proc.error is None and time.monotonic() < deadline:
        for i in range(1000):
            proc.put((cid, T0 + i, raw))
        proc.send()
        time.sleep(0.02)
        proc.check()
    assert 'File too large' in proc.error
    with pytest.raises(BagError, match='writing the bag failed: .*File too large'):
        proc.close()
    dead = WriterProcess(tmp_path / 'dead')
    cid = dead.add_topic('/p', 'geometry_msgs/msg/PoseStamped')
    dead._proc.kill()
    dead._proc.wait()
    dead.put((cid, T0, raw))
    dead.send()
    assert 'exited' in dead.error
    with pytest.raises(BagError, match='writing the bag failed: the bag writer process exited'):
        dead.close()


def test_writer_process_finishes_the_bag_when_its_parent_is_killed(tmp_path):
    """SIGKILL of the recording process: the child reads the end of its input and finishes
    the bag with everything that was sent (readable without ``bag recover``)."""
    import subprocess
    import sys
    code = ('import os, signal, sys\n'
            'from pbc_formation.bag.writer import WriterProcess\n'
            'w = WriterProcess(sys.argv[1])\n'
            'cid = w.add_topic("/c", "rosgraph_msgs/msg/Clock")\n'
            'for i in range(5000):\n'
            '    w.put((cid, 1000 + i, b"\\0\\1\\0\\0" + i.to_bytes(8, "little")))\n'
            'w.send()\n'
            'os.kill(os.getpid(), signal.SIGKILL)\n')
    run = subprocess.run([sys.executable, '-c', code, str(tmp_path / 'k')],
                         capture_output=True, timeout=60)
    assert run.returncode == -9, run.stderr
    meta = tmp_path / 'k' / 'metadata.yaml'      # rewritten (atomically) when finished
    deadline = time.monotonic() + 20
    while 'complete' not in meta.read_text() and time.monotonic() < deadline:
        time.sleep(0.05)
    with BagReader(tmp_path / 'k') as reader:
        assert reader.topics['/c'].count == 5000
        assert [m.log_time for m in reader.messages(['/c'])] == [1000 + i for i in range(5000)]
