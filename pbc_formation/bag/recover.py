"""Rebuild a readable bag from a truncated or damaged MCAP file (``pbc-formation bag recover``;
what it keeps and how it checks the result: docs/bags.md, Recovering a bag).

The damaged file is walked leniently by :func:`pbc_formation.bag.walker.walk`, the reader's
walker. rosbag2 ``compression_mode`` file is decompressed first; with ``message``, each
message is decompressed (one that does not decompress is damage) and written plain.
"""

from __future__ import annotations

from contextlib import nullcontext
from dataclasses import dataclass, field
import mmap
import os
from pathlib import Path
import shutil
import tempfile
import zlib

from mcap.reader import make_reader
from mcap.records import Message
from mcap.writer import CompressionType, Writer
import yaml

from pbc_formation.bag.errors import BagError
from pbc_formation.bag.reader import BagReader, compression_of, find_mcap, offered_qos
from pbc_formation.bag.walker import (DEFAULT_MAX_DECOMPRESSED, Damage, DamagedData,
                                      decompress, decompress_file, walk, Walk)
from pbc_formation.bag.writer import METADATA_NAME, _metadata, write_metadata_yaml

__all__ = ['recover_bag', 'RecoveryReport', 'scan_mcap']


@dataclass
class RecoveryReport:
    """What :func:`recover_bag` kept: counts per topic, time range [ns], the bytes of the file
    read (decompressed, for rosbag2 file compression) and the end of its last record read
    whole before the cut (the data section's end when ``complete``), the damaged regions
    skipped, and the message count of the damaged file's summary (None when it has none)."""

    output: Path
    counts: dict = field(default_factory=dict)
    start_ns: int | None = None
    end_ns: int | None = None
    bytes_scanned: int = 0
    bytes_total: int = 0
    complete: bool = False
    damage: list = field(default_factory=list)
    expected: int | None = None


@dataclass
class _Scan(Walk):
    """The walk of a damaged file with its messages, the message count of its summary
    (None without one) and the bytes walked (decompressed, for rosbag2 file compression)."""

    messages: list = field(default_factory=list)
    expected: int | None = None
    size: int = 0


def scan_mcap(path, max_decompressed: int = DEFAULT_MAX_DECOMPRESSED,
              message_compression: str = '', fh=None) -> _Scan:
    """Every valid record of a possibly truncated or damaged MCAP file (``fh``: an open
    file object to read instead of ``path``)."""
    try:
        opened = open(path, 'rb') if fh is None else nullcontext(fh)
    except OSError as exc:
        raise BagError(f'{path}: cannot open: {exc.strerror}') from None
    messages, damage = [], []

    def on_message(cid, seq, log, pub, data):
        if message_compression:
            try:
                data = decompress(data, message_compression, max_decompressed)
            except DamagedData as exc:
                damage.append(Damage(-1, f'a message on channel {cid} at log time {log}: '
                                     f'{exc}'))
                return
        messages.append(Message(channel_id=cid, sequence=seq, log_time=log,
                                publish_time=pub, data=bytes(data)))
    with opened as fh:
        fh.seek(0, 2)
        if fh.tell() == 0:
            raise BagError(f'{path}: not an MCAP file (empty); nothing to recover')
        fh.seek(0)
        try:
            summary = make_reader(fh).get_summary()
        except Exception:  # noqa: BLE001 - a damaged file's summary is optional
            summary = None
        known = {} if summary is None else {'schemas': summary.schemas,
                                            'channels': summary.channels}
        with mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as buf, \
                memoryview(buf) as view:
            try:
                found = walk(view, on_message, max_decompressed=max_decompressed, **known)
            except BagError as exc:
                raise BagError(f'{path}: {exc}; nothing to recover') from None
            size = len(buf)
    stats = None if summary is None else summary.statistics
    return _Scan(**{**vars(found), 'damage': found.damage + damage}, messages=messages,
                 expected=None if stats is None else stats.message_count, size=size)


def _old_custom(directory: Path) -> dict:
    try:
        meta = yaml.safe_load((directory / 'metadata.yaml').read_text())
        return dict(meta['rosbag2_bagfile_information'].get('custom_data') or {})
    except Exception:  # noqa: BLE001 - the old metadata is optional
        return {}


def recover_bag(path, output=None, max_decompressed: int = DEFAULT_MAX_DECOMPRESSED
                ) -> RecoveryReport:
    """Recover the bag at ``path`` (directory or .mcap) into ``output`` (default: in place)."""
    src_dir, src, metadata = _find_source(path)
    mode, fmt = compression_of(metadata, src_dir)
    with tempfile.TemporaryFile() as plain:
        if mode == 'file':
            try:
                with open(src, 'rb') as fh:
                    decompress_file(fh, plain, fmt, max_decompressed)
            except OSError as exc:
                raise BagError(f'{src}: cannot open: {exc.strerror}') from None
            except BagError as exc:
                raise BagError(f'{src}: {exc}; nothing to recover') from None
            plain.flush()
            scan = scan_mcap(src, max_decompressed, fh=plain)
        else:
            scan = scan_mcap(src, max_decompressed, fmt if mode == 'message' else '')
    if not scan.channels:
        raise BagError(f'{src}: no complete channel record before the cut; nothing to recover')
    out_dir = Path(output) if output is not None else src_dir
    if output is not None:
        if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())):
            raise BagError(f'{out_dir}: exists and is not an empty directory')
        out_dir.mkdir(parents=True, exist_ok=True)
        file_name = f'{out_dir.name}_0.mcap'
    else:
        file_name = src.name if src.suffix == '.mcap' else src.name.rsplit('.mcap', 1)[0] + \
            '.mcap'
    work = Path(tempfile.mkdtemp(prefix='.recovering-', dir=out_dir))
    try:
        info, topics, start, end, digest = _write(scan, work / file_name, src_dir)
        write_metadata_yaml(work, info)
        _verify(work, topics, digest)
        target = out_dir / file_name
        damaged = src.with_name(src.name + '.damaged')
        if output is None:
            os.replace(src, damaged)
        os.replace(work / file_name, target)
        os.replace(work / 'metadata.yaml', out_dir / 'metadata.yaml')
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return RecoveryReport(output=out_dir, counts={t['name']: t['count'] for t in topics},
                          start_ns=start, end_ns=end, bytes_scanned=scan.good_bytes,
                          bytes_total=scan.size, complete=scan.complete,
                          damage=list(scan.damage), expected=scan.expected)


def _write(scan: _Scan, target: Path, src_dir: Path):
    """Write the scanned records to ``target``: (metadata, topics, start, end, digest)."""
    custom = _old_custom(src_dir)
    run_info = next((dict(rec.metadata) for rec in reversed(scan.metadata)
                     if rec.name == METADATA_NAME), {})
    counts: dict[int, int] = {}
    start = end = None
    digest = 0
    with open(target, 'wb') as fh:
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
            writer.add_message(cid, msg.log_time, msg.data, msg.publish_time, msg.sequence)
            digest = zlib.crc32(msg.data, digest)
            counts[msg.channel_id] = counts.get(msg.channel_id, 0) + 1
            start = msg.log_time if start is None else start     # in log-time order
            end = msg.log_time
        topics = []
        for cid, channel in scan.channels.items():
            if cid not in channel_ids:
                continue
            schema = scan.schemas.get(channel.schema_id)
            topics.append({'name': channel.topic, 'type': schema.name if schema else '',
                           'qos': offered_qos(channel),
                           'hash': channel.metadata.get('topic_type_hash', ''),
                           'count': counts.get(cid, 0)})
        custom.update(run_info)
        custom['pbc_formation.state'] = 'recovered'
        info = _metadata(target.name, topics, start, end, custom)
        writer.add_metadata('rosbag2', {'serialized_metadata': yaml.safe_dump(
            info['rosbag2_bagfile_information'], sort_keys=False)})
        writer.finish()
        fh.flush()
        os.fsync(fh.fileno())
    return info, topics, start, end, digest


def _verify(work: Path, topics: list, digest: int) -> None:
    """Read the new bag back: BagError (nothing moved into place) unless it validates and
    holds exactly the messages written."""
    try:
        with BagReader(work) as reader:
            reader.validate()
            got = {t.name: t.count for t in reader.topics.values()}
            back = 0
            for raw in reader.messages():
                back = zlib.crc32(raw.data, back)
    except BagError as exc:
        raise BagError(f'the recovered bag does not read back ({exc}); nothing written'
                       ) from None
    want = {}
    for t in topics:
        want[t['name']] = want.get(t['name'], 0) + t['count']
    if got != want or back != digest:
        raise BagError('the recovered bag does not read back the messages written; '
                       'nothing written')


def _find_source(path):
    """(directory, file, metadata or None): a damaged bag's metadata.yaml may be gone or
    garbage, then its one .mcap file."""
    path = Path(path)
    try:
        return find_mcap(path)
    except BagError:
        mcaps = sorted(path.glob('*.mcap')) if path.is_dir() else []
        if len(mcaps) != 1:
            raise
        return path, mcaps[0], None
