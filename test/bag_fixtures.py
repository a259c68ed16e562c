"""Builders of bags for the tests: the synthetic run written with BagWriter, copies of a bag
made by other writers (the mcap library's, rosbags'), and damaged or hostile MCAP files.

Nothing here is part of the package; the builders write only below the paths they are given.
"""

import io
import struct
import zlib

from mcap.reader import make_reader
from mcap.records import Message
from mcap.stream_reader import breakup_chunk
from mcap.writer import CompressionType, Writer
import rclpy
from rclpy.serialization import serialize_message

from pbc_formation.bag.reader import BagReader
from pbc_formation.bag.schema import message_definition
from pbc_formation.bag.synthetic import SyntheticSuite
from pbc_formation.bag.writer import BagWriter, METADATA_NAME, qos_dict

MAGIC = b'\x89MCAP0\r\n'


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
