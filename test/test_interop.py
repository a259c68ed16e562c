"""The ecosystem's readers read every message the suite writes (issue 19, item 4).

Conformance of the CDR fast path (``nodes/msgs/``): for every codec and a table of fleet
sizes (1, 3, 4, 8, 40 robots), names and frame ids of different lengths (every alignment
case of the strings before the numbers), the codec's bytes are rclpy's ``serialize_message``
of the same message built field by field, cut to the CDR length: equal at every data byte,
zero at alignment padding (rclpy leaves padding uninitialised), and not one byte longer. The
CDR length is rosbags' (its deserializer's end position, not rosbags' 3-byte tolerance), and
the data bytes are located by a walker over rosbags' message definitions, both independent of
the codecs' own layout walk (nodes/msgs/cdr.py).

Bags: a lock-step ``pbc-formation run --record`` of each topic configuration (per-robot
torques and odometry; the fleet's ``formation/wheel_torques`` and ``formation/wheel_states``;
drivers in velocity mode, ``cmd_vel``, with the file's ``auto`` topics: the fleet torques in a
lock-step run) is read whole, every message deserialized, by

1. rosbags' ``AnyReader`` (its strict size check), every message also exactly its CDR length;
   on the fast-path topics, byte for byte what rosbags serializes from the decoded message
   (so the recorder stores what the codecs send, no byte more);
2. ``mcap`` (``make_reader(..., validate_crcs=True)``, chunk CRCs; a sequential
   ``StreamReader`` pass with the data-section CRC) with ``mcap_ros2``'s ``DecoderFactory``,
   every decoded message serialized again by ``mcap_ros2`` to its stored length (bytes too on
   the fast-path topics);
3. Foxglove's TypeScript stack from npm (``@mcap/core``, ``@mcap/support``,
   ``@foxglove/rosmsg``, ``@foxglove/rosmsg2-serialization``; ``interop_js/read_bag.js``):
   no decode error, the decoder's consumed length equal to every message's length.

The readers agree on the count of every topic, and each flags a control bag whose one
JointState carries the 8 extra bytes the templates had (so none of these checks is blind).
The npm packages are installed by this test with ``npm ci`` from the committed lock file
(``benchmarks.foxglove_client.npm_modules``) into
``${XDG_CACHE_HOME:-~/.cache}/pbc_formation/npm-<hash of package.json and the lock>``
(reused when present); the test fails if node, npm or the registry is unavailable.
"""

import array
import copy
import json
import math
import os
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point, Pose, PoseArray, PoseStamped, Quaternion
from nav_msgs.msg import Odometry
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.typesys import Stores, get_typestore
from rosbags.interfaces import Nodetype
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, Header, MultiArrayDimension
from visualization_msgs.msg import MarkerArray

from benchmarks.foxglove_client import ClientUnavailable, npm_modules
from pbc_formation.bag.writer import BagWriter
from pbc_formation.nodes.msgs.arrays import CTRL_ENERGY_FIELDS, SIM_ENERGY_FIELDS, ArrayCodec
from pbc_formation.nodes.msgs.display import MarkersCodec, diagnostics_cdr, formation_markers
from pbc_formation.nodes.msgs.fields import ClockCodec
from pbc_formation.nodes.msgs.limits import InputLimits, MessageError
from pbc_formation.nodes.msgs.odometry import OdometryCodec
from pbc_formation.nodes.msgs.poses import PoseArrayCodec, PoseStampedCodec
from pbc_formation.nodes.msgs.wheels import (WHEEL_NAMES, FleetWheelCodec, FleetWheelStateCodec,
                                             WheelCodec, fleet_wheel_names, joint_values)

ROOT = Path(__file__).resolve().parents[1]
JS_DIR = Path(__file__).resolve().parent / 'interop_js'
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)

# -- an independent CDR walker (XCDR1, little endian) over rosbags' message definitions -----
_SIZES = {'bool': 1, 'byte': 1, 'char': 1, 'int8': 1, 'uint8': 1, 'int16': 2, 'uint16': 2,
          'int32': 4, 'uint32': 4, 'float32': 4, 'int64': 8, 'uint64': 8, 'float64': 8}


def _data_bytes(typename: str, msg) -> tuple[int, set]:
    """(CDR length, positions of data bytes) of rosbags message ``msg``: every byte that is not
    the encapsulation header or alignment padding."""
    data = set()

    def align(pos, size):
        return pos + (-(pos - 4)) % size          # aligned from the end of the header

    def value(node, v, pos):
        kind, desc = node
        if kind == Nodetype.BASE:
            name = desc[0]
            if name == 'string':
                pos = align(pos, 4)
                n = 4 + len(v.encode()) + 1
            else:
                n = _SIZES[name]
                pos = align(pos, n)
            data.update(range(pos, pos + n))
            return pos + n
        if kind == Nodetype.NAME:
            return struct(desc, v, pos)
        if kind == Nodetype.SEQUENCE:
            pos = align(pos, 4)
            data.update(range(pos, pos + 4))
            pos += 4
        elif kind != Nodetype.ARRAY:
            raise TypeError(node)
        for item in v:
            pos = value(desc[0], item, pos)
        return pos

    def struct(name, v, pos):
        for field, node in TYPESTORE.fielddefs[name][1]:
            pos = value(node, getattr(v, field), pos)
        return pos

    return struct(typename, msg, 4), data


def _cdr_length(raw: bytes, typename: str) -> int:
    """Where rosbags' deserializer stops: header + data, no tolerance for trailing bytes."""
    msgdef = TYPESTORE.get_msgdef(typename)
    _, pos = msgdef.deserialize_cdr_le(raw[4:], 0, msgdef.cls, TYPESTORE)
    return 4 + pos


def _rosname(msg) -> str:
    module = type(msg).__module__.split('.')          # e.g. sensor_msgs.msg._joint_state
    return f'{module[0]}/msg/{type(msg).__name__}'


def _assert_conforms(raw: bytes, msg, what: str) -> None:
    """``raw`` is ``serialize_message(msg)`` cut to the CDR length, zero padding."""
    typename = _rosname(msg)
    theirs = serialize_message(msg)
    length = _cdr_length(theirs, typename)
    assert len(raw) == length, f'{what}: {len(raw)} bytes, the CDR length is {length}'
    end, data = _data_bytes(typename, TYPESTORE.deserialize_cdr(theirs[:length], typename))
    assert end == length, what
    assert raw[:4] == theirs[:4], what
    differ = [i for i in range(4, length) if raw[i] != (theirs[i] if i in data else 0)]
    assert not differ, f'{what}: bytes {differ} differ ({len(data)} data bytes)'
    assert deserialize_message(raw, type(msg)) == msg, what
    assert TYPESTORE.serialize_cdr(TYPESTORE.deserialize_cdr(raw, typename), typename) == raw


# -- messages built field by field (the documented conventions, not the package's builders) -----
def _header(stamp_ns: int, frame_id: str) -> Header:
    return Header(stamp=Time(sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9), frame_id=frame_id)


def _pose(x, y, th) -> Pose:
    return Pose(position=Point(x=x, y=y, z=0.0),
                orientation=Quaternion(x=0.0, y=0.0, z=math.sin(0.5 * th), w=math.cos(0.5 * th)))


def _joints(stamp_ns, names, **values) -> JointState:
    msg = JointState(header=_header(stamp_ns, ''), name=list(names))
    for field, vals in values.items():
        setattr(msg, field, array.array('d', vals))
    return msg


def _multiarray(values, label) -> Float64MultiArray:
    msg = Float64MultiArray(data=array.array('d', values))
    msg.layout.dim = [MultiArrayDimension(label=label, size=len(values), stride=len(values))]
    return msg


# robots' names of 1..12 characters and frame ids of 0..11: string ends at every offset mod 8
CASES = [(n, [('r' * ((3 * i + n) % 7) + f'{i}')[:12] for i in range(n)], frame)
         for n, frame in ((1, 'world'), (3, 'w'), (4, 'map'), (8, 'mocap_world'), (40, ''))]
MAX_STAMP = (2**31 - 1) * 10**9 + 999_999_999       # builtin_interfaces/Time's int32 sec
STAMPS = (0, 1, 1_700_000_000_123_456_789, MAX_STAMP)


@pytest.mark.parametrize('n, robots, frame', CASES, ids=[f'n{c[0]}' for c in CASES])
def test_every_codec_is_rclpy_serialization_cut_to_the_cdr_length(n, robots, frame):
    rng = np.random.default_rng(n)
    x, y, th = (rng.normal(scale=s, size=n).tolist() for s in (3.0, 3.0, 2.0))
    tl, tr = rng.normal(size=n).tolist(), rng.normal(size=n).tolist()
    for stamp in STAMPS:
        stamp = (stamp + 7 * n) % (MAX_STAMP + 1)    # other stamps per case
        what = f'n={n} stamp={stamp}'
        _assert_conforms(PoseArrayCodec(n, frame).encode(x, y, th, stamp), PoseArray(
            header=_header(stamp, frame), poses=[_pose(*p) for p in zip(x, y, th)]),
            f'PoseArrayCodec {what}')
        for i in (0, n - 1):
            robot = robots[i]
            _assert_conforms(PoseStampedCodec(frame).encode(x[i], y[i], th[i], stamp),
                             PoseStamped(header=_header(stamp, frame),
                                         pose=_pose(x[i], y[i], th[i])),
                             f'PoseStampedCodec {what}')
            odom = Odometry(header=_header(stamp, frame), child_frame_id=f'{robot}/base_link')
            odom.pose.pose = _pose(x[i], y[i], th[i])
            odom.twist.twist.linear.x, odom.twist.twist.angular.z = tl[i], tr[i]
            _assert_conforms(OdometryCodec(robot, frame).encode(
                x[i], y[i], th[i], tl[i], tr[i], stamp), odom, f'OdometryCodec {robot} {what}')
        _assert_conforms(WheelCodec().encode(tl[0], tr[0], stamp), _joints(
            stamp, WHEEL_NAMES, effort=[tl[0], tr[0]]), f'WheelCodec {what}')
        _assert_conforms(ClockCodec().encode(stamp), Clock(clock=_header(stamp, '').stamp),
                         f'ClockCodec {what}')
        names = [f'{r}/{side}' for r in robots for side in ('left', 'right')]
        pairs = [v for p in zip(tl, tr) for v in p]
        _assert_conforms(FleetWheelCodec(robots).encode(tl, tr, stamp),
                         _joints(stamp, names, effort=pairs), f'FleetWheelCodec {what}')
        radius, track = rng.uniform(0.02, 0.1, n).tolist(), rng.uniform(0.05, 0.3, n).tolist()
        omega = []
        for v, w, r, c in zip(tl, tr, radius, track):
            omega += [(v - c * w) / r, (v + c * w) / r]
        _assert_conforms(FleetWheelStateCodec(robots, radius, track).encode(tl, tr, stamp),
                         _joints(stamp, names, velocity=omega), f'FleetWheelStateCodec {what}')
        for labels, vals in ((','.join(robots), tl), (SIM_ENERGY_FIELDS, x[:1] * 5),
                             (CTRL_ENERGY_FIELDS, tr[:1] * 4)):
            label = labels if isinstance(labels, str) else ','.join(labels)
            _assert_conforms(ArrayCodec(labels, len(vals)).encode(vals),
                             _multiarray(vals, label), f'ArrayCodec {label!r} {what}')


@pytest.mark.parametrize('n, robots, frame', CASES, ids=[f'n{c[0]}' for c in CASES])
def test_diagnostics_and_markers_bytes_are_rclpy_serialization_cut_to_the_cdr_length(
        n, robots, frame):
    """The controller's diagnostics (strings of every length mod 4, non-ASCII, no values)
    and markers (the formation's targets and edges) as CDR bytes."""
    rng = np.random.default_rng(200 + n)
    values = {f'k{"x" * (i % 5)}': 'v' * ((i * n) % 7) for i in range(n)}
    values.update({'robots': robots, 'phi': 1.25e-3, 'converged': True, 't_conv': None,
                   'unicode': 'Theta_hat \u0398'})
    for stamp in STAMPS:
        for name, level, message, hw in (('pbc_formation/controller', 0, 'running', ''),
                                         (robots[0], 2, 'driver missing: ' + frame, 'hw1'),
                                         ('', 1, '', '')):
            vals = values if level != 1 else {}
            status = DiagnosticStatus(level=bytes([level]), name=name, message=message,
                                      hardware_id=hw)
            status.values = [KeyValue(key=k, value=','.join(v) if isinstance(v, list) else
                                      {True: 'true', None: ''}.get(v, v) if not
                                      isinstance(v, float) else repr(v))
                             for k, v in vals.items()]
            _assert_conforms(diagnostics_cdr(name, vals, stamp, level, message, hw),
                             DiagnosticArray(header=_header(stamp, ''), status=[status]),
                             f'diagnostics_cdr {name!r} n={n} stamp={stamp}')
        x, y, tx, ty = (rng.normal(size=n) for _ in range(4))
        edges = [(i, (i + 1) % n) for i in range(n)] + [(0, n // 2)]
        ref = deserialize_message(serialize_message(formation_markers(tx, ty, edges, x, y,
                                                                      stamp, frame)),
                                  MarkerArray)      # (colors and scales are float32)
        _assert_conforms(MarkersCodec(n, edges, frame).encode(tx, ty, x, y, stamp), ref,
                         f'MarkersCodec n={n} stamp={stamp}')


def _reference(codec):
    """``codec`` with its fast path off: every message deserialized by rclpy and read by the
    reference reader (the codec's fallback for a foreign layout)."""
    slow = copy.copy(codec)
    slow.layout = copy.copy(codec.layout)
    slow.layout.matches = lambda raw: False
    return slow


def _same(a, b) -> bool:
    """Equal results, bit for bit (floats, numpy arrays and lists alike)."""
    return repr([np.asarray(v).tolist() for v in a]) == repr([np.asarray(v).tolist() for v in b])


@pytest.mark.parametrize('n, robots, frame', CASES, ids=[f'n{c[0]}' for c in CASES])
def test_every_decoder_equals_its_reference(n, robots, frame):
    """The fast path reads what the reference reads from the same bytes, bit for bit, and
    rejects what it rejects, for the same reason."""
    rng = np.random.default_rng(100 + n)
    x, y, th = (rng.uniform(-s, s, n).tolist() for s in (4.0, 4.0, 4.0))
    tl, tr = rng.uniform(-1, 1, n).tolist(), rng.uniform(-1, 1, n).tolist()
    limits = InputLimits(frame_id=frame, max_position=5.0, max_speed=2.0)   # all within
    stamp = 1_700_000_000_123_456_789 + n
    bad_x = list(x)
    bad_x[n // 2] = 6.0                                   # beyond input.max_position
    nan_x = list(x)
    nan_x[-1] = math.nan
    pa = PoseArrayCodec(n, limits=limits)
    ps = PoseStampedCodec(limits=limits)
    od = OdometryCodec(robots[0], frame, limits=limits)
    wh = WheelCodec()
    fs = FleetWheelStateCodec(robots, rng.uniform(0.02, 0.1, n), rng.uniform(0.05, 0.3, n),
                              limits=limits)
    cases = [(pa, 'decode', pa.encode(v, y, th, stamp)) for v in (x, bad_x, nan_x)]
    cases += [(ps, 'decode', ps.encode(v[0], y[0], th[0], stamp)) for v in (x, nan_x[::-1])]
    cases += [(od, 'decode_twist', od.encode(x[0], y[0], th[0], v, tr[0], stamp))
              for v in (0.5, 3.0, math.inf)]                        # v: 3 beyond
    cases += [(wh, 'decode', wh.encode(tl[0], v, stamp)) for v in (tr[0], math.nan)]
    cases += [(fs, 'decode', fs.encode(v, tr, stamp)) for v in (tl, [3.0] * n)]   # 3: beyond
    ar = ArrayCodec(','.join(robots), n)
    cases += [(ar, 'decode', ar.encode(v)) for v in (tl, nan_x)]
    read = 0
    for codec, method, raw in cases:
        what = f'{type(codec).__name__} n={n}'
        assert codec.layout.matches(raw), what
        results = []
        for reader in (codec, _reference(codec)):
            try:
                results.append(getattr(reader, method)(raw))
            except MessageError as exc:
                results.append(('rejected', exc.reason))
        assert _same(*results), (what, results)
        read += results[0][0] != 'rejected'
    assert read == 6, read             # each codec read its first message (not rejected)
    fleet = FleetWheelCodec(robots)
    raw = fleet.encode(tl, tr, stamp)
    names = fleet_wheel_names(robots)
    ref = joint_values(deserialize_message(raw, JointState), 'effort', names, 'fleet')
    got = [fleet.decode_robot(raw, robot) for robot in robots]
    assert {g[0] for g in got} == {ref[0]} and ref[1] == [v for g in got for v in g[1:]]


def test_layouts_decode_what_they_encode_and_rclpys_longer_buffer():
    """The fast path reads its own (CDR-length) messages, and still reads rclpy's buffer
    (here 8 bytes longer) through the fallback."""
    codec = WheelCodec()
    raw = codec.encode(1.5, -0.25, 42)
    assert codec.layout.decode(raw) is not None and codec.decode(raw) == (42, 1.5, -0.25)
    theirs = serialize_message(_joints(42, WHEEL_NAMES, effort=[1.5, -0.25]))
    assert codec.layout.decode(theirs) is None or len(theirs) == len(raw)
    assert codec.decode(theirs) == (42, 1.5, -0.25)
    fleet = FleetWheelCodec(['a', 'bb'])
    raw = fleet.encode([1.0, 2.0], [3.0, 4.0], 7)
    assert fleet.decode_robot(raw, 'bb') == (7, 2.0, 4.0)
    states = FleetWheelStateCodec(['a', 'bb'], 0.05, 0.2)
    stamp, v, w = states.decode(states.encode([0.5, -0.5], [0.1, 0.2], 9))
    assert stamp == 9 and np.allclose(v, [0.5, -0.5]) and np.allclose(w, [0.1, 0.2])


# -- recorded bags ----------------------------------------------------------------------------
SIM = ROOT / 'config' / 'thesis_sim.yaml'
VEL = ROOT / 'config' / 'thesis_experiment_velocity.yaml'
RUNS = {
    'per_robot': ([f'--config={SIM}', '--torques=per_robot', '--velocities=per_robot'],
                  [f'/wmr{i}/{t}' for i in range(1, 5)
                   for t in ('wheel_torques', 'wheel_cmd', 'odom', 'pose')]),
    'fleet': ([f'--config={SIM}', '--torques=fleet', '--velocities=fleet'],
              ['/formation/wheel_torques', '/formation/wheel_states'] +
              [f'/wmr{i}/wheel_cmd' for i in range(1, 5)]),
    # the file's `auto` topics: a lock-step run, recorded, uses the fleet torques
    'velocity': ([f'--config={VEL}', '--driver-output=velocity'],
                 ['/formation/wheel_torques'] +
                 [f'/{r}/{t}' for r in ('large', 'small1', 'small2')
                  for t in ('cmd_vel', 'odom')] +
                 [f'/vrpn_mocap/{r}/pose' for r in ('large', 'small1', 'small2')]),
}
EVERY_RUN = ['/clock', '/mocap/poses', '/sim/energy', '/formation/wheel_states',
             '/formation/energy', '/formation/theta_hat', '/formation/diagnostics',
             '/formation/markers']
# topics of the CDR fast path (the nodes/msgs codecs); the rest are rclpy-published messages,
# whose padding the middleware leaves uninitialised
FAST_SUFFIXES = ('/pose', '/mocap/poses', '/odom', '/clock', '/sim/energy', '/wheel_cmd',
                 '/wheel_torques', '/formation/wheel_states', '/formation/energy',
                 '/formation/theta_hat')
CONTROL = 'control'          # the bag of one over-long JointState (the templates' old bug)


def _is_fast(topic: str) -> bool:
    return topic.endswith(FAST_SUFFIXES)


@pytest.fixture(scope='module')
def bags(tmp_path_factory):
    """{name: bag directory}: the three recorded runs (0.3 s of sim time each, lock-step,
    one after the other: they share the ROS domain) and the control bag."""
    root = tmp_path_factory.mktemp('interop')
    out = {}
    for name, (args, _) in RUNS.items():
        bag = root / name
        proc = subprocess.run([sys.executable, '-m', 'pbc_formation.cli', 'run', *args,
                               '--duration=0.3', '--lockstep', f'--record={bag}'],
                              capture_output=True, text=True, timeout=120, cwd=ROOT)
        assert proc.returncode == 0, (name, proc.stderr[-2000:])
        out[name] = bag
    bag = root / CONTROL
    with BagWriter(bag) as writer:
        writer.add_topic('/wmr1/wheel_torques', 'sensor_msgs/msg/JointState', [])
        writer.write('/wmr1/wheel_torques', WheelCodec().encode(1.0, 2.0, 5) + bytes(8), 5)
    out[CONTROL] = bag
    return out


def _mcap_file(bag: Path) -> Path:
    (path,) = bag.glob('*.mcap')
    return path


def _expect_topics(name: str, counts: dict) -> None:
    """Every topic of the run's configuration is there, with messages."""
    for topic in EVERY_RUN + RUNS[name][1]:
        assert counts.get(topic, 0) > 0, (name, topic, counts)


def _metadata_counts(bag: Path) -> dict:
    import yaml
    info = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    return {t['topic_metadata']['name']: t['message_count']
            for t in info['topics_with_message_count'] if t['message_count']}


def _rosbags_read(bag: Path):
    """(counts per topic, errors) of rosbags' AnyReader, every message deserialized."""
    from rosbags.highlevel import AnyReader
    counts, errors = Counter(), []
    with AnyReader([bag]) as reader:
        store = reader.typestore
        for conn, _, raw in reader.messages():
            counts[conn.topic] += 1
            try:
                msg = reader.deserialize(raw, conn.msgtype)
                msgdef = store.get_msgdef(conn.msgtype)
                _, pos = msgdef.deserialize_cdr_le(raw[4:], 0, msgdef.cls, store)
                if pos + 4 != len(raw):
                    raise ValueError(f'{len(raw) - pos - 4} bytes after the CDR data')
                if _is_fast(conn.topic) and store.serialize_cdr(msg, conn.msgtype) != raw:
                    raise ValueError('not the bytes rosbags serializes')
            except Exception as exc:        # collected, asserted by the caller
                errors.append(f'{conn.topic}: {exc}')
    return dict(counts), errors


def _mcap_read(bag: Path):
    """(counts per topic, errors) of mcap + mcap_ros2 with CRC checks on."""
    from mcap.reader import make_reader
    from mcap.stream_reader import StreamReader
    from mcap.records import Message
    from mcap_ros2._dynamic import serialize_dynamic
    from mcap_ros2.decoder import DecoderFactory
    path = _mcap_file(bag)
    counts, errors, encoders = Counter(), [], {}
    with open(path, 'rb') as fh:
        reader = make_reader(fh, validate_crcs=True, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            counts[channel.topic] += 1
            if schema.id not in encoders:
                encoders[schema.id] = serialize_dynamic(schema.name,
                                                        schema.data.decode())[schema.name]
            again = encoders[schema.id](decoded)
            if len(again) != len(message.data):
                errors.append(f'{channel.topic}: {len(message.data)} bytes, '
                              f'{len(again)} serialized again')
            elif _is_fast(channel.topic) and again != message.data:
                errors.append(f'{channel.topic}: not the bytes mcap_ros2 serializes')
    streamed = sum(isinstance(rec, Message)
                   for rec in StreamReader(str(path), validate_crcs=True).records)
    if streamed != sum(counts.values()):
        errors.append(f'stream reader: {streamed} messages, indexed {sum(counts.values())}')
    return dict(counts), errors


def test_rosbags_reads_every_message(bags):
    for name, bag in bags.items():
        counts, errors = _rosbags_read(bag)
        if name == CONTROL:
            assert len(errors) == 1 and 'size mismatch' in errors[0], errors
            continue
        assert not errors, (name, len(errors), errors[:5])
        _expect_topics(name, counts)
        assert counts == _metadata_counts(bag), name


def test_mcap_ros2_reads_every_message_with_crcs(bags):
    for name, bag in bags.items():
        counts, errors = _mcap_read(bag)
        if name == CONTROL:
            assert errors == ['/wmr1/wheel_torques: 92 bytes, 84 serialized again'], errors
            continue
        assert not errors, (name, len(errors), errors[:5])
        _expect_topics(name, counts)
        assert counts == _metadata_counts(bag), name


# -- Foxglove's TypeScript readers ------------------------------------------------------------
def _node_modules() -> Path:
    """node_modules of ``npm ci`` of the committed lock, installed once per lock (fails the
    test, with the reason in one line, if node or npm or the registry is unavailable)."""
    try:
        return npm_modules(JS_DIR)
    except ClientUnavailable as exc:
        pytest.fail(str(exc))


def test_foxglove_typescript_readers_read_every_message(bags):
    modules = _node_modules()
    files = {name: _mcap_file(bag) for name, bag in bags.items()}
    proc = subprocess.run(['node', str(JS_DIR / 'read_bag.js'), *map(str, files.values())],
                          capture_output=True, text=True, timeout=120,
                          env=dict(os.environ, NODE_PATH=str(modules)))
    assert proc.returncode == 0, proc.stderr[-2000:]
    results = {r['file']: r for r in map(json.loads, proc.stdout.splitlines())}
    pins = json.loads((JS_DIR / 'package.json').read_text())['dependencies']
    for name, path in files.items():
        res = results[str(path)]
        assert {k: res['versions'][k] for k in pins} == pins
        if name == CONTROL:
            assert res['error_count'] == 1 and res['trailing'] == {'/wmr1/wheel_torques': 1}
            continue
        assert res['error_count'] == 0, (name, res['errors'])
        counts = {t: v['count'] for t, v in res['topics'].items() if v['count']}
        _expect_topics(name, counts)
        assert counts == _metadata_counts(bags[name]) == res['statistics'], name
        assert res['messages'] == res['stream_messages'] == sum(counts.values())
