"""Builders of bags for the tests: the synthetic run written with BagWriter, copies of a bag
made by other writers (the mcap library's, rosbags'), and damaged or hostile MCAP files; and the
synthetic publisher of the suite's topic contract (:class:`SyntheticSuite`) with the spin and
match helpers the DDS tests share.

Nothing here is part of the package; the builders write only below the paths they are given.

The synthetic suite: state the frame index k; it publishes every topic of the suite (relative
names) for a formation that converges exponentially, s(t) = o_d + c + (s(0) - o_d - c)
exp(-t / tau), headings th_i(t) = omega t, so phi(t) = phi(0) exp(-2 t / tau) and t_conv is known
in closed form. Time stamps are sim time t = k / rate_hz (and ``/clock`` carries it).
Parameters: ``robots`` (names), ``rate_hz`` [Hz] frame rate in sim time, ``k_s`` [N/m],
``phi_stop`` [J], ``tau`` [s].
"""

import io
import math
import struct
import threading
import time
import zlib

from mcap.reader import make_reader
from mcap.records import Message
from mcap.stream_reader import breakup_chunk
from mcap.writer import CompressionType, Writer
import numpy as np
import rclpy
from rclpy.node import Node
from rclpy.qos import QoSProfile, qos_profile_sensor_data, ReliabilityPolicy
from rclpy.serialization import serialize_message

from pbc_formation.bag.reader import BagReader
from pbc_formation.bag.schema import message_definition
from pbc_formation.bag.writer import BagWriter, METADATA_NAME, qos_dict

MAGIC = b'\x89MCAP0\r\n'


def formation_phi(x, y, ox, oy, edges, k_s) -> float:
    """phi(s) = 1/2 k_s sum over edges of |(s_i - o_i) - (s_j - o_j)|^2 [J] (5.3)."""
    ex = np.asarray(x) - ox
    ey = np.asarray(y) - oy
    return 0.5 * k_s * float(sum((ex[i] - ex[j]) ** 2 + (ey[i] - ey[j]) ** 2
                                 for i, j in edges))


class SyntheticSuite(Node):
    """Publishes one frame of every suite topic per :meth:`step`; counts what it published."""

    def __init__(self, *, robots=('r1', 'r2', 'r3', 'r4'), rate_hz: float = 240.0,
                 k_s: float = 200.0, phi_stop: float = 2e-5, tau: float = 2.0,
                 reliable_poses: bool = False, node_name: str = 'synthetic_suite', **kwargs):
        super().__init__(node_name, **kwargs)
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseArray, PoseStamped
        from nav_msgs.msg import Odometry
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray
        from visualization_msgs.msg import MarkerArray
        self.robots = list(robots)
        n = len(self.robots)
        self.rate_hz = float(rate_hz)
        self.k_s = float(k_s)
        self.phi_stop = float(phi_stop)
        self.tau = float(tau)
        ang = 2 * math.pi * np.arange(n) / n
        self.ox, self.oy = np.cos(ang), np.sin(ang)
        self.edges = [(i, (i + 1) % n) for i in range(n)] if n > 2 else [(0, 1)]
        rng = np.random.default_rng(1)
        self.x0 = self.ox + rng.uniform(-1, 1, n)
        self.y0 = self.oy + rng.uniform(-1, 1, n)
        self.theta_true = 0.1 * (1 + np.arange(n))
        self.k = 0
        sensor = qos_profile_sensor_data if not reliable_poses else QoSProfile(depth=1000)
        reliable = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        self._pubs = {}

        def pub(name, cls, qos=reliable):
            self._pubs[name] = self.create_publisher(cls, name, qos)

        pub('/clock', Clock)
        pub('mocap/poses', PoseArray)
        for r in self.robots:
            pub(f'{r}/pose', PoseStamped, sensor)
            pub(f'{r}/odom', Odometry)
            pub(f'{r}/wheel_torques', JointState)
            pub(f'{r}/wheel_cmd', JointState)
        pub('sim/energy', Float64MultiArray)
        pub('formation/energy', Float64MultiArray)
        pub('formation/theta_hat', Float64MultiArray)
        pub('formation/diagnostics', DiagnosticArray)
        pub('formation/markers', MarkerArray)
        self.counts = {self._pubs[name].topic_name: 0 for name in self._pubs}
        self._types = dict(Clock=Clock, PoseArray=PoseArray, PoseStamped=PoseStamped,
                           Odometry=Odometry, JointState=JointState,
                           Float64MultiArray=Float64MultiArray,
                           DiagnosticArray=DiagnosticArray, MarkerArray=MarkerArray)

    @property
    def publishers_by_topic(self):
        return {p.topic_name: p for p in self._pubs.values()}

    def run_info(self) -> dict:
        """The run information a bring-up would pass to the recorder."""
        return {'scheme': 'synthetic', 'uncertainty': '0.0', 'seed': '1',
                'config_file': '', 'robots': ','.join(self.robots), 'k_s': repr(self.k_s),
                'phi_stop': repr(self.phi_stop),
                'offsets_x': ','.join(repr(float(v)) for v in self.ox),
                'offsets_y': ','.join(repr(float(v)) for v in self.oy),
                'edges': ','.join(f'{i}-{j}' for i, j in self.edges),
                'theta_true': ','.join(repr(float(v)) for v in self.theta_true)}

    def state(self, t: float):
        """(x, y, th) at sim time t [s]."""
        c = np.mean(self.x0 - self.ox), np.mean(self.y0 - self.oy)
        decay = math.exp(-t / self.tau)
        x = self.ox + c[0] + (self.x0 - self.ox - c[0]) * decay
        y = self.oy + c[1] + (self.y0 - self.oy - c[1]) * decay
        th = np.full(len(self.robots), 0.3 * t)
        return x, y, th

    def phi(self, t: float) -> float:
        x, y, _ = self.state(t)
        return formation_phi(x, y, self.ox, self.oy, self.edges, self.k_s)

    def t_conv(self) -> float:
        """First frame time with phi <= phi_stop [s]."""
        k = 0
        while self.phi(k / self.rate_hz) > self.phi_stop:
            k += 1
        return k / self.rate_hz

    def _publish(self, name, msg):
        pub = self._pubs[name]
        pub.publish(msg)
        self.counts[pub.topic_name] += 1

    def step(self, extras: bool = True) -> float:
        """Publish frame k and advance; returns its sim time [s]. ``extras``: also the
        per-robot odometry, torques, commands and the diagnostics/markers (every 24th)."""
        T = self._types
        t = self.k / self.rate_hz
        sec, nsec = int(t), int(round((t - int(t)) * 1e9))
        if nsec >= 1_000_000_000:
            sec, nsec = sec + 1, nsec - 1_000_000_000
        x, y, th = self.state(t)
        clock = T['Clock']()
        clock.clock.sec, clock.clock.nanosec = sec, nsec
        self._publish('/clock', clock)
        frame = T['PoseArray']()
        frame.header.stamp = clock.clock
        frame.header.frame_id = 'world'
        for i, r in enumerate(self.robots):
            ps = T['PoseStamped']()
            ps.header = frame.header
            ps.pose.position.x, ps.pose.position.y = float(x[i]), float(y[i])
            ps.pose.orientation.z = math.sin(th[i] / 2)
            ps.pose.orientation.w = math.cos(th[i] / 2)
            frame.poses.append(ps.pose)
            self._publish(f'{r}/pose', ps)
        self._publish('mocap/poses', frame)
        phi = self.phi(t)
        energy = T['Float64MultiArray']()
        energy.layout.dim = [self._dim('V,kappa_s,phi,dissipated,residual', 5)]
        v0 = self.phi(0.0)
        energy.data = [phi + 0.01 * phi, 0.01 * phi, phi, v0 - 1.01 * phi, 0.0]
        self._publish('sim/energy', energy)
        if extras:
            fe = T['Float64MultiArray']()
            fe.layout.dim = [self._dim('V,kappa_s,phi,dissipated', 4)]
            fe.data = list(energy.data[:4])
            self._publish('formation/energy', fe)
            est = T['Float64MultiArray']()
            est.layout.dim = [self._dim(','.join(self.robots), len(self.robots))]
            est.data = [float(v) for v in self.theta_true * (1 - 0.5 * math.exp(-t))]
            self._publish('formation/theta_hat', est)
            for i, r in enumerate(self.robots):
                odom = T['Odometry']()
                odom.header = frame.header
                odom.pose.pose = frame.poses[i]
                self._publish(f'{r}/odom', odom)
                for name in ('wheel_torques', 'wheel_cmd'):
                    js = T['JointState']()
                    js.header = frame.header
                    js.name = ['left_wheel', 'right_wheel']
                    js.effort = [0.01 * i, -0.01 * i]
                    self._publish(f'{r}/{name}', js)
            if self.k % 24 == 0:
                self._publish('formation/diagnostics', self._diagnostics(t, phi))
                self._publish('formation/markers', T['MarkerArray']())
        self.k += 1
        return t

    def _dim(self, label, size):
        from std_msgs.msg import MultiArrayDimension
        return MultiArrayDimension(label=label, size=size, stride=size)

    def _diagnostics(self, t, phi):
        from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
        arr = self._types['DiagnosticArray']()
        status = DiagnosticStatus(name='pbc_formation/controller', message='running')
        conv = phi <= self.phi_stop
        values = {'scheme': 'synthetic', 'uncertainty': '0.0', 'sigma': '0', 'switches': '0',
                  'converged': str(conv).lower(), 't_conv': '', 'stopped': str(conv).lower(),
                  'phi': repr(phi), 'robots': ','.join(self.robots)}
        status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        arr.status = [status]
        return arr


def spin_until(executor, predicate, timeout: float, step: float = 0.02) -> bool:
    """Spin ``executor`` until ``predicate()`` is true or ``timeout`` [s]; its last value."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        executor.spin_once(timeout_sec=step)
    return bool(predicate())


class BackgroundSpinner:
    """Spins an executor in a thread (``with BackgroundSpinner(ex): ...``)."""

    def __init__(self, executor, step: float = 0.05):
        self.executor = executor
        self.step = step
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self._stop.is_set():
            try:
                self.executor.spin_once(timeout_sec=self.step)
            except Exception:  # noqa: BLE001 - context shut down under us
                if self._stop.is_set():
                    return
                raise

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(timeout=5.0)


def wait_matched(publishers, timeout: float = 10.0) -> bool:
    """Wait until every publisher has at least one matched subscription."""
    deadline = time.monotonic() + timeout
    pubs = list(publishers)
    while time.monotonic() < deadline:
        if all(p.get_subscription_count() > 0 for p in pubs):
            return True
        time.sleep(0.01)
    return False


def _canonical_cdr():
    """(data, msgtype) -> the same little-endian CDR message with zero alignment padding and
    no trailing bytes: rclpy leaves those bytes uninitialised, so that without this the
    synthetic bag's bytes (and its compressed copies) differ from one build to the next."""
    from rosbags.typesys import Stores, get_typestore
    store = get_typestore(Stores.ROS2_JAZZY)

    def canonical(data, msgtype):
        assert data[:4] == b'\x00\x01\x00\x00', data[:4]
        msgdef = store.get_msgdef(msgtype)
        msg, _ = msgdef.deserialize_cdr_le(data[4:], 0, msgdef.cls, store)
        return bytes(store.serialize_cdr(msg, msgtype))
    return canonical


class _Capture:
    """Stands in for a publisher: serializes into a BagWriter (canonical CDR)."""

    def __init__(self, writer, topic, msgtype, clock, canonical):
        self.writer, self.topic, self.clock = writer, topic, clock
        self.topic_name, self.msgtype, self.canonical = topic, msgtype, canonical
        writer.add_topic(topic, msgtype, [qos_dict()])

    def publish(self, msg):
        self.writer.write(self.topic, self.canonical(serialize_message(msg), self.msgtype),
                          self.clock[0])


def synthetic_bag(path, seconds=8.0, rate_hz=60.0, drop=(), scheme='apbvc', tau=0.5,
                  info=None, **writer_options):
    """The synthetic run as the suite would record it (BagWriter ``writer_options``, e.g.
    ``chunk_size``); ``info``: the run information to store instead of the suite's (e.g.
    ``{}``, as a recorder without a config writes it); (path, t_conv)."""
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    try:
        suite = SyntheticSuite(context=ctx, rate_hz=rate_hz, tau=tau, k_s=200.0,
                               phi_stop=2e-5)
        if info is None:
            info = suite.run_info()
            info['scheme'] = scheme
        clock = [0]
        canonical = _canonical_cdr()
        with BagWriter(path, run_info=info, **writer_options) as w:
            for name, pub in list(suite._pubs.items()):
                topic = pub.topic_name
                if any(topic.endswith(d) for d in drop):
                    suite._pubs[name] = _Null(topic)
                    continue
                typ = pub.msg_type.__module__.split('.')[0] + '/msg/' + pub.msg_type.__name__
                suite._pubs[name] = _Capture(w, topic, typ, clock, canonical)
            while suite.k <= seconds * rate_hz:
                clock[0] = 10**9 * 100 + int(suite.k / rate_hz * 1e9)
                suite.step()
        t_conv = suite.t_conv()
        x, y, _ = suite.state(suite.k / rate_hz - 1 / rate_hz)
        suite.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
    return path, t_conv


class _Null:
    def __init__(self, topic):
        self.topic_name = topic

    def publish(self, msg):
        pass


def mcap_copy(src, dst_dir, compression=CompressionType.NONE, chunk_size=16 * 1024,
              **writer_options):
    """Copy the bag ``src`` into ``dst_dir/<name>.mcap`` (no metadata.yaml) with the mcap
    library's own Writer (``compression``, e.g. ``use_statistics=False``); the file."""
    dst_dir.mkdir()
    out = dst_dir / f'{dst_dir.name}.mcap'
    with BagReader(src) as reader, open(out, 'wb') as fh:
        w = Writer(fh, compression=compression, chunk_size=chunk_size, **writer_options)
        w.start('ros2', 'test')
        info = reader.run_info
        if info:
            w.add_metadata(METADATA_NAME, info)
        schemas, channels = {}, {}
        for raw in reader.messages():
            if raw.topic not in channels:
                if raw.type not in schemas:
                    schemas[raw.type] = w.register_schema(
                        raw.type, 'ros2msg', message_definition(raw.type).encode())
                channels[raw.topic] = w.register_channel(raw.topic, 'cdr', schemas[raw.type])
            w.add_message(channels[raw.topic], raw.log_time, raw.data, raw.publish_time)
        w.finish()
    return out


def rosbags_copy(src, dst, mode):
    """Copy the bag ``src`` to the rosbag2 bag ``dst`` with rosbags' writer (MCAP storage),
    ``mode`` 'file' or 'message' zstd compression; the run info in custom_data."""
    from rosbags.rosbag2 import Writer as RosbagsWriter
    from rosbags.rosbag2.enums import CompressionFormat, CompressionMode, StoragePlugin
    from rosbags.typesys import Stores, get_typestore
    store = get_typestore(Stores.ROS2_JAZZY)
    writer = RosbagsWriter(dst, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.set_compression(CompressionMode[mode.upper()], CompressionFormat.ZSTD)
    with BagReader(src) as reader:
        for key, value in reader.run_info.items():
            writer.set_custom_data(key, value)
        writer.open()
        conns = {}
        for raw in reader.messages():
            if raw.topic not in conns:
                conns[raw.topic] = writer.add_connection(raw.topic, raw.type, typestore=store)
            writer.write(conns[raw.topic], raw.log_time, raw.data)
        writer.close()
    return dst


def chunks(data):
    """[(offset, record length, messages)] of the top-level chunk records of an MCAP file."""
    out, pos = [], 8
    while pos + 9 <= len(data):
        op, length = struct.unpack_from('<BQ', data, pos)
        if op == 0x06:
            from mcap.data_stream import ReadDataStream
            from mcap.records import Chunk
            chunk = Chunk.read(ReadDataStream(io.BytesIO(data[pos + 9:pos + 9 + length])))
            n = sum(isinstance(r, Message) for r in breakup_chunk(chunk))
            out.append((pos, length, n))
        elif op == 0x0F:
            break
        pos += 9 + length
    return out


def message_count(path):
    with open(path, 'rb') as fh:
        return make_reader(fh).get_summary().statistics.message_count


def _record(opcode, body):
    return struct.pack('<BQ', opcode, len(body)) + body


def _string(text):
    raw = text.encode()
    return struct.pack('<I', len(raw)) + raw


def bomb(path, message_bytes=2**30, declared=None):
    """A small MCAP file whose one zstd chunk holds one message of ``message_bytes`` zero
    bytes (the chunk declares ``declared`` bytes uncompressed, default the truth)."""
    import zstandard
    schema = _record(0x03, struct.pack('<H', 1) + _string('std_msgs/msg/String')
                     + _string('ros2msg') + struct.pack('<I', 11) + b'string data')
    channel = _record(0x04, struct.pack('<HH', 1, 1) + _string('/chatter') + _string('cdr')
                      + struct.pack('<I', 0))
    head = struct.pack('<BQHIQQ', 0x05, 22 + message_bytes, 1, 0, 1, 1)
    comp = zstandard.ZstdCompressor(level=1).compressobj()
    parts = [comp.compress(head)]
    zeros = bytes(1 << 24)
    left = message_bytes
    while left:
        step = min(left, len(zeros))
        parts.append(comp.compress(zeros[:step]))
        left -= step
    parts.append(comp.flush())
    data = b''.join(parts)
    size = len(head) + message_bytes
    chunk = _record(0x06, struct.pack('<QQQI', 1, 1, size if declared is None else declared, 0)
                    + _string('zstd') + struct.pack('<Q', len(data)) + data)
    header = _record(0x01, _string('ros2') + _string('test'))
    body = MAGIC + header + schema + channel + chunk
    body += _record(0x0F, struct.pack('<I', 0))
    footer = _record(0x02, struct.pack('<QQI', 0, 0, 0))
    path.mkdir()
    out = path / f'{path.name}.mcap'
    out.write_bytes(body + footer + MAGIC)
    return out


def foreign_encoding_bag(path, topic, encoding='json', schema_encoding='jsonschema'):
    """A bag with one channel named ``topic`` in ``encoding`` (schema ``schema_encoding``,
    None: no schema) holding 10 messages, written with the mcap library."""
    path.mkdir()
    out = path / f'{path.name}.mcap'
    with open(out, 'wb') as fh:
        w = Writer(fh, compression=CompressionType.NONE)
        w.start('', 'test')
        sid = 0
        if schema_encoding is not None:
            sid = w.register_schema('geometry_msgs/msg/PoseArray', schema_encoding,
                                    b'{"type": "object"}')
        cid = w.register_channel(topic, encoding, sid)
        for i in range(10):
            w.add_message(cid, 10**9 + i * 10**7, b'{"poses": []}', 10**9 + i * 10**7)
        w.finish()
    return out


def flip(path, offset, count=1):
    """Invert ``count`` bytes of the file at ``offset``."""
    data = bytearray(path.read_bytes())
    for i in range(offset, offset + count):
        data[i] ^= 0xFF
    path.write_bytes(bytes(data))


def crc_of(data):
    return zlib.crc32(data)
