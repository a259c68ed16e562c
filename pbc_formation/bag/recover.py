"""Rebuild a readable bag from a truncated MCAP file (``pbc-formation bag recover DIR``).

The damaged file is read record by record from its start; the scan stops at the first record
that does not fit in the file (the cut) or does not parse. Complete chunks give all their
records; an uncompressed chunk cut in the middle gives its complete records too (a compressed
one is dropped: its data cannot be decoded). Schemas, channels, messages and metadata records
found this way are written to a new MCAP file with summary, index and footer, and a fresh
``metadata.yaml`` (counts, time range, QoS from the channel metadata, run info) is written.

In place (default), the damaged file is kept beside the new one as ``<file>.damaged``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from io import BytesIO
import os
from pathlib import Path
import struct

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer
import yaml

from pbc_formation.bag.errors import BagError
from pbc_formation.bag.writer import METADATA_NAME, _metadata, write_metadata_yaml

__all__ = ['recover_bag', 'RecoveryReport', 'scan_mcap']

_MAGIC = b'\x89MCAP0\r\n'
_HEAD = struct.Struct('<BQ')


@dataclass
class RecoveryReport:
    """What :func:`recover_bag` kept: counts per topic, time range [ns], bytes lost."""

    output: Path
    counts: dict = field(default_factory=dict)
    start_ns: int | None = None
    end_ns: int | None = None
    bytes_scanned: int = 0
    bytes_total: int = 0
    complete: bool = False


@dataclass
class _Scan:
    schemas: dict = field(default_factory=dict)
    channels: dict = field(default_factory=dict)
    messages: list = field(default_factory=list)
    metadata: list = field(default_factory=list)
    good_bytes: int = 0
    complete: bool = False


def _records(buf: memoryview, pos: int, end: int):
    """Yield (opcode, body, end offset) of the complete records in buf[pos:end]."""
    while pos + _HEAD.size <= end:
        opcode, length = _HEAD.unpack_from(buf, pos)
        body_start = pos + _HEAD.size
        if length > end - body_start:
            return
        yield opcode, buf[body_start:body_start + length], body_start + length
        pos = body_start + length


def _parse(opcode: int, body: memoryview, scan: _Scan) -> None:
    stream = ReadDataStream(BytesIO(bytes(body)))
    if opcode == Opcode.SCHEMA:
        rec = Schema.read(stream)
        scan.schemas[rec.id] = rec
    elif opcode == Opcode.CHANNEL:
        rec = Channel.read(stream)
        scan.channels[rec.id] = rec
    elif opcode == Opcode.MESSAGE:
        scan.messages.append(Message.read(stream, len(body)))
    elif opcode == Opcode.METADATA:
        scan.metadata.append(Metadata.read(stream))


def _chunk_records(body: memoryview, scan: _Scan, cut: bool) -> None:
    # message_start u64, message_end u64, uncompressed_size u64, crc u32, compression str,
    # records u64 length + bytes
    (clen,) = struct.unpack_from('<I', body, 28)
    compression = bytes(body[32:32 + clen]).decode()
    pos = 32 + clen
    if pos + 8 > len(body):
        return
    (rlen,) = struct.unpack_from('<Q', body, pos)
    data = body[pos + 8:pos + 8 + rlen]
    if compression == 'lz4' and not cut:
        import lz4.frame
        data = memoryview(lz4.frame.decompress(bytes(data)))
    elif compression == 'zstd' and not cut:
        try:
            import zstandard
        except ImportError:
            raise BagError('the bag has zstd chunks and the zstandard module is not '
                           'installed') from None
        data = memoryview(zstandard.decompress(bytes(data)))
    elif compression:
        return   # a cut compressed chunk cannot be decoded
    for opcode, rec, _ in _records(data, 0, len(data)):
        _parse(opcode, rec, scan)


def scan_mcap(path) -> _Scan:
    """Read every complete record of a possibly truncated MCAP file."""
    data = Path(path).read_bytes()
    if len(data) < len(_MAGIC) or data[:len(_MAGIC)] != _MAGIC:
        raise BagError(f'{path}: not an MCAP file (bad magic); nothing to recover')
    buf = memoryview(data)
    scan = _Scan(good_bytes=len(_MAGIC))
    pos = len(_MAGIC)
    while pos + _HEAD.size <= len(buf):
        opcode, length = _HEAD.unpack_from(buf, pos)
        body_start = pos + _HEAD.size
        cut = length > len(buf) - body_start
        body = buf[body_start:min(len(buf), body_start + length)]
        try:
            if opcode == Opcode.CHUNK:
                _chunk_records(body, scan, cut)
            elif opcode in (Opcode.DATA_END, Opcode.FOOTER):
                scan.complete = True
                break
            elif not cut:
                _parse(opcode, body, scan)
        except BagError:
            raise
        except Exception:  # noqa: BLE001 - a garbled record ends the scan
            break
        if cut:
            break
        pos = body_start + length
        scan.good_bytes = pos
    return scan


def _old_custom(directory: Path) -> dict:
    try:
        meta = yaml.safe_load((directory / 'metadata.yaml').read_text())
        return dict(meta['rosbag2_bagfile_information'].get('custom_data') or {})
    except Exception:  # noqa: BLE001 - the old metadata is optional
        return {}


def recover_bag(path, output=None) -> RecoveryReport:
    """Recover the bag at ``path`` (directory or .mcap) into ``output`` (default: in place)."""
    from pbc_formation.bag.reader import find_mcap
    src_dir, src, _ = _find_source(path, find_mcap)
    scan = scan_mcap(src)
    if not scan.channels:
        raise BagError(f'{src}: no complete channel record before the cut; nothing to recover')
    out_dir = Path(output) if output is not None else src_dir
    if output is not None:
        if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())):
            raise BagError(f'{out_dir}: exists and is not an empty directory')
        out_dir.mkdir(parents=True, exist_ok=True)
        file_name = f'{out_dir.name}_0.mcap'
    else:
        file_name = src.name
    target = out_dir / file_name
    tmp = out_dir / (file_name + '.recovering')
    custom = _old_custom(src_dir)
    run_info = {}
    for rec in scan.metadata:
        if rec.name == METADATA_NAME:
            run_info = dict(rec.metadata)
    counts: dict[int, int] = {}
    start = end = None
    with open(tmp, 'wb') as fh:
        writer = Writer(fh, compression=CompressionType.NONE)
        writer.start(profile='ros2', library='pbc_formation recover')
        if run_info:
            writer.add_metadata(METADATA_NAME, run_info)
        schema_ids = {}
        for sid, schema in scan.schemas.items():
            schema_ids[sid] = writer.register_schema(schema.name, schema.encoding,
                                                     bytes(schema.data))
        channel_ids = {}
        for cid, channel in scan.channels.items():
            if channel.schema_id and channel.schema_id not in schema_ids:
                continue
            channel_ids[cid] = writer.register_channel(
                channel.topic, channel.message_encoding,
                schema_ids.get(channel.schema_id, 0), dict(channel.metadata))
        for msg in sorted(scan.messages, key=lambda m: m.log_time):
            cid = channel_ids.get(msg.channel_id)
            if cid is None:
                continue
            writer.add_message(cid, msg.log_time, bytes(msg.data), msg.publish_time,
                               msg.sequence)
            counts[msg.channel_id] = counts.get(msg.channel_id, 0) + 1
            start = msg.log_time if start is None else min(start, msg.log_time)
            end = msg.log_time if end is None else max(end, msg.log_time)
        topics = []
        for cid, channel in scan.channels.items():
            if cid not in channel_ids:
                continue
            schema = scan.schemas.get(channel.schema_id)
            try:
                qos = yaml.safe_load(channel.metadata.get('offered_qos_profiles', '')) or []
            except yaml.YAMLError:
                qos = []
            topics.append({'name': channel.topic, 'type': schema.name if schema else '',
                           'qos': qos, 'hash': channel.metadata.get('topic_type_hash', ''),
                           'count': counts.get(cid, 0)})
        custom.update(run_info)
        custom['pbc_formation.state'] = 'recovered'
        info = _metadata(file_name, topics, start, end, custom)
        writer.add_metadata('rosbag2', {'serialized_metadata': yaml.safe_dump(
            info['rosbag2_bagfile_information'], sort_keys=False)})
        writer.finish()
        fh.flush()
        os.fsync(fh.fileno())
    if output is None:
        os.replace(src, src.with_name(src.name + '.damaged'))
    os.replace(tmp, target)
    write_metadata_yaml(out_dir, info)
    report = RecoveryReport(output=out_dir, start_ns=start, end_ns=end,
                            bytes_scanned=scan.good_bytes, bytes_total=src.stat().st_size
                            if output is not None else
                            src.with_name(src.name + '.damaged').stat().st_size,
                            complete=scan.complete)
    report.counts = {t['name']: t['count'] for t in topics}
    return report


def _find_source(path, find_mcap):
    path = Path(path)
    if path.is_dir() and not (path / 'metadata.yaml').is_file():
        mcaps = sorted(path.glob('*.mcap'))
        if len(mcaps) == 1:
            return path, mcaps[0], None
    try:
        return find_mcap(path)
    except BagError as exc:
        if path.is_dir():
            mcaps = sorted(path.glob('*.mcap'))
            if len(mcaps) == 1:
                return path, mcaps[0], None
        raise exc from None
