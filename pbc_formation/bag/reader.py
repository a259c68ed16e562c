"""Reading rosbag2 MCAP bags (a bag directory or a bare ``.mcap`` file) with the mcap reader;
what is read (compression, bags from other tools), the limits and the damage checks:
docs/bags.md, Limits, damage and compression. Every problem with the input is a one-line
:class:`~pbc_formation.bag.errors.BagError`. :meth:`BagReader.scan` and
:meth:`BagReader.validate` walk the whole data section with
:func:`pbc_formation.bag.walker.walk` and compare what they find with the summary's counts.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
import math
import mmap
from pathlib import Path
import tempfile
from typing import Iterable, Iterator, NamedTuple

from mcap.reader import make_reader
import numpy as np
import yaml

from pbc_formation.bag.errors import BagError
from pbc_formation.bag.schema import message_class
from pbc_formation.bag.walker import (DEFAULT_MAX_DECOMPRESSED, DamagedData, decompress,
                                      decompress_file, walk)
from pbc_formation.bag.writer import METADATA_NAME

__all__ = ['BagReader', 'TopicInfo', 'RawMessage', 'find_mcap']


@dataclass(frozen=True)
class TopicInfo:
    """One recorded topic: type ('pkg/msg/Type'), message count, offered QoS profiles, and
    the channel's message encoding (``cdr`` for ROS 2) and schema encoding (``ros2msg``)."""

    name: str
    type: str
    count: int
    qos: tuple
    encoding: str = 'cdr'
    schema_encoding: str = 'ros2msg'


class RawMessage(NamedTuple):
    """One recorded message: serialized CDR ``data``; times in ns (recorder clock)."""

    topic: str
    type: str
    log_time: int
    publish_time: int
    data: bytes


def _recover_hint(path: Path) -> str:
    return f'run `pbc-formation bag recover {path}`'


def find_mcap(path) -> tuple[Path, Path, dict | None]:
    """Resolve ``path`` (bag directory or .mcap file) to (directory, mcap file, metadata)."""
    path = Path(path)
    if not path.exists():
        raise BagError(f'{path}: no such file or directory')
    if path.is_file():
        if path.suffix != '.mcap':
            raise BagError(f'{path}: not a bag (expected a bag directory or a .mcap file)')
        return path.parent, path, None
    meta_path = path / 'metadata.yaml'
    metadata = None
    if meta_path.is_file():
        try:
            metadata = yaml.safe_load(meta_path.read_text())
            info = metadata['rosbag2_bagfile_information']
            files = [path / Path(f).name for f in info['relative_file_paths']]
            storage = info.get('storage_identifier')
        except (yaml.YAMLError, TypeError, KeyError, OSError) as exc:
            raise BagError(f'{meta_path}: not a valid rosbag2 metadata file '
                           f'({type(exc).__name__}); {_recover_hint(path)}') from None
        if storage != 'mcap':
            raise BagError(f'{path}: storage {storage!r} is not supported (only mcap)')
        if len(files) != 1:
            raise BagError(f'{path}: {len(files)} storage files; only single-file bags are '
                           'supported')
        if not files[0].is_file():
            raise BagError(f'{path}: storage file {files[0].name} is missing')
        return path, files[0], metadata
    mcaps = sorted(path.glob('*.mcap'))
    if not mcaps:
        if not any(path.iterdir()):
            raise BagError(f'{path}: empty directory, not a bag')
        raise BagError(f'{path}: not a bag (no metadata.yaml and no .mcap file)')
    if len(mcaps) > 1:
        raise BagError(f'{path}: {len(mcaps)} .mcap files and no metadata.yaml; give one file')
    return path, mcaps[0], None


def offered_qos(channel) -> list:
    """The QoS profiles a channel's publishers offered (rosbag2's ``offered_qos_profiles``
    channel metadata), [] when absent or not a YAML list."""
    try:
        qos = yaml.safe_load(channel.metadata.get('offered_qos_profiles', ''))
    except yaml.YAMLError:
        return []
    return qos if isinstance(qos, list) else []


def compression_of(metadata: dict | None, path) -> tuple[str, str]:
    """(compression_mode, compression_format) of a rosbag2 metadata dict: ('', '') for none;
    BagError for a mode or format this reader does not handle."""
    if not metadata:
        return '', ''
    info = metadata['rosbag2_bagfile_information']
    mode = str(info.get('compression_mode') or '').lower()
    fmt = str(info.get('compression_format') or '').lower()
    if mode in ('', 'none'):
        return '', ''
    if mode not in ('file', 'message'):
        raise BagError(f'{path}: compression_mode {mode!r} is not supported (file, message)')
    if fmt not in ('zstd', 'lz4'):
        raise BagError(f'{path}: compression_mode {mode} with compression_format {fmt!r} is '
                       'not supported (zstd, lz4)')
    return mode, fmt


class BagReader:
    """Random-access reader of one bag. Use as a context manager or call :meth:`close`.

    ``max_decompressed`` [bytes] bounds every decompressed unit (chunk, message, file).
    """

    def __init__(self, path, max_decompressed: int = DEFAULT_MAX_DECOMPRESSED):
        self.directory, self.mcap_path, self.metadata = find_mcap(path)
        self.path = Path(path)
        self.max_decompressed = int(max_decompressed)
        self.compression_mode, self.compression_format = compression_of(
            self.metadata, self.directory)
        #: the format every message is compressed with ('' unless compression_mode message)
        self._message_fmt = self.compression_format if self.compression_mode == 'message' else ''
        self._map = None
        self._validated = False
        try:
            self._fh = open(self.mcap_path, 'rb')
        except OSError as exc:
            raise BagError(f'{self.mcap_path}: cannot open: {exc.strerror}') from None
        try:
            self._open()
        except BaseException:
            self.close()
            raise

    def _open(self) -> None:
        if self.compression_mode == 'file':
            plain = tempfile.TemporaryFile()
            try:
                decompress_file(self._fh, plain, self.compression_format,
                                self.max_decompressed)
            except BagError as exc:
                plain.close()
                raise BagError(f'{self.mcap_path}: {exc}') from None
            self._fh.close()
            self._fh = plain
            plain.seek(0)
        try:
            self._reader = make_reader(self._fh, validate_crcs=True)
            header = self._reader.get_header()
            summary = self._reader.get_summary()
        except Exception as exc:  # noqa: BLE001 - mcap raises many types for a broken file
            raise BagError(f'{self.mcap_path}: truncated or corrupt MCAP (no valid summary '
                           f'or footer: {type(exc).__name__}); {_recover_hint(self.directory)}'
                           ) from None
        self.profile = header.profile
        self._summary = summary
        if summary is None or summary.statistics is None:
            # valid per the MCAP spec: counts, time range (and channels) from the data
            span = [math.inf, -math.inf]

            def times(cid, seq, log, pub, data):
                span[:] = min(span[0], log), max(span[1], log)
            found = self._walk(times)
            schemas, channels = found.schemas, found.channels
            if summary is not None and summary.channels:
                schemas, channels = summary.schemas, summary.channels
            counts = found.counts
            self.message_count = sum(counts.values())
        else:
            schemas, channels = summary.schemas, summary.channels
            stats = summary.statistics
            counts = stats.channel_message_counts
            self.message_count = stats.message_count
            span = stats.message_start_time, stats.message_end_time
        self.start_ns, self.end_ns = span if self.message_count else (None, None)
        self._channels = channels
        topics = {}
        for cid, channel in channels.items():
            schema = schemas.get(channel.schema_id)
            count = counts.get(cid, 0)
            old = topics.get(channel.topic)    # the same topic on several channels
            topics[channel.topic] = replace(old, count=old.count + count) if old else TopicInfo(
                channel.topic, schema.name if schema else '', count,
                tuple(offered_qos(channel)), channel.message_encoding,
                schema.encoding if schema else '')
        self.topics: dict[str, TopicInfo] = topics
        self._run_info = None

    def __enter__(self) -> 'BagReader':
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._map is not None:
            try:
                self._map.close()
            except BufferError:     # a caller still holds a view: released with it
                pass
            self._map = None
        self._fh.close()

    def _damaged(self, what: str) -> BagError:
        return BagError(f'{self.mcap_path}: damaged MCAP ({what}); '
                        f'{_recover_hint(self.directory)}')

    def _walk(self, on_message=lambda *a: None, wanted=None):
        """The strict walk of the data section: the first damage is a BagError."""
        if self._map is None:
            self._fh.seek(0, 2)
            if self._fh.tell() == 0:
                raise BagError(f'{self.mcap_path}: empty file')
            self._map = mmap.mmap(self._fh.fileno(), 0, access=mmap.ACCESS_READ)

        def damage(item):
            raise self._damaged(str(item))
        try:
            found = walk(memoryview(self._map), on_message, damage, self.max_decompressed,
                         wanted=wanted)
        except DamagedData as exc:
            raise self._damaged(str(exc)) from None
        except BagError as exc:
            if str(exc).startswith(str(self.mcap_path)):
                raise
            raise BagError(f'{self.mcap_path}: {exc}') from None
        if found.cut_at is not None or not found.complete:
            raise self._damaged(f'the data section ends at offset {found.cut_at} without '
                                'a Data End record')
        stats = None if self._summary is None else self._summary.statistics
        if stats is not None:
            total = sum(found.counts.values())
            if total != stats.message_count or any(
                    found.counts.get(cid, 0) != n
                    for cid, n in stats.channel_message_counts.items()):
                raise self._damaged(f'the summary counts {stats.message_count} messages, the '
                                    f'data holds {total}')
        return found

    def validate(self) -> None:
        """Walk the whole bag once (CRCs, sizes, framing, counts; with message compression,
        every message decompressed): a BagError names the first damage."""
        if not self._validated:
            self.scan(())

    def _plain(self, data, cid, log) -> bytes:
        """The message ``data`` decompressed (rosbag2 message compression)."""
        try:
            return decompress(data, self._message_fmt, self.max_decompressed)
        except DamagedData as exc:
            topic = self._channels[cid].topic if cid in self._channels else cid
            raise self._damaged(f'a message on {topic} at log time {log}: {exc}') from None
        except BagError as exc:
            raise BagError(f'{self.mcap_path}: {exc}') from None

    def require_cdr(self, topics: Iterable[str]) -> None:
        """BagError unless every topic of ``topics`` is ROS 2 CDR with a ros2msg schema."""
        for name in topics:
            info = self.topics[name]
            if info.encoding != 'cdr' or not info.type or info.schema_encoding not in (
                    'ros2msg', 'ros2idl'):
                schema = (f'schema {info.type!r} ({info.schema_encoding})' if info.type
                          else 'no schema')
                raise BagError(f'{self.path}: topic {name} has message encoding '
                               f'{info.encoding!r} and {schema}, not ROS 2 CDR; '
                               'leave it out (--topics)')

    @property
    def run_info(self) -> dict[str, str]:
        """The ``pbc_formation`` metadata record, else metadata.yaml ``custom_data``, else {}."""
        if self._run_info is None:
            info = {}
            try:
                for record in self._reader.iter_metadata():
                    if record.name == METADATA_NAME:
                        info = dict(record.metadata)
            except Exception as exc:  # noqa: BLE001
                raise BagError(f'{self.mcap_path}: corrupt metadata ({exc}); '
                               f'{_recover_hint(self.directory)}') from None
            if not info and self.metadata:
                custom = self.metadata['rosbag2_bagfile_information'].get('custom_data') or {}
                info = {k: v for k, v in custom.items() if not k.startswith('pbc_formation.')}
            self._run_info = info
        return dict(self._run_info)

    def messages(self, topics: Iterable[str] | None = None, start_ns: int | None = None,
                 end_ns: int | None = None) -> Iterator[RawMessage]:
        """Serialized messages in log-time order; ``end_ns`` exclusive. Call :meth:`validate`
        first where damage must not go unnoticed (the mcap reader reads only the chunks it
        needs and checks their CRCs)."""
        topics = None if topics is None else list(topics)
        try:
            for schema, channel, message in self._reader.iter_messages(
                    topics=topics, starting_at=start_ns, ending_before=end_ns,
                    log_time_order=True):
                data = message.data
                if self._message_fmt:
                    data = self._plain(data, channel.id, message.log_time)
                yield RawMessage(channel.topic, schema.name if schema else '',
                                 message.log_time, message.publish_time, data)
        except BagError:
            raise
        except Exception as exc:  # noqa: BLE001
            raise BagError(f'{self.mcap_path}: corrupt MCAP data ({type(exc).__name__}: '
                           f'{exc}); {_recover_hint(self.directory)}') from None

    def scan(self, topics: Iterable[str] | None = None, with_data: Iterable[str] | None = None
             ) -> dict[str, tuple]:
        """Fast bulk read: {topic: (log times [ns] int64 array, [data bytes] or None)}.

        Each topic's messages in log-time order (stable); data only for ``with_data`` topics.
        One strict walk of the whole data section (it validates the bag, as
        :meth:`validate`), about 10x faster than :meth:`messages` for whole-bag statistics.
        """
        wanted = set(self.topics if topics is None else topics)
        keep = set(with_data or ()) & wanted
        by_id = {cid: ch.topic for cid, ch in self._channels.items() if ch.topic in wanted}
        times: dict[str, list] = {t: [] for t in wanted}
        datas: dict[str, list] = {t: [] for t in keep}
        fmt = self._message_fmt

        def on_message(cid, seq, log, pub, data):
            if fmt:
                data = self._plain(data, cid, log)
            topic = by_id.get(cid)
            if topic is not None:
                times[topic].append(log)
                if topic in datas:
                    datas[topic].append(bytes(data))
        # with message compression every message is decompressed (checked); else only the
        # wanted channels' messages come back
        self._walk(on_message, None if fmt else by_id)
        self._validated = True
        out = {}
        for topic in wanted:
            t = np.asarray(times[topic], dtype=np.int64)
            order = np.argsort(t, kind='stable')
            d = datas.get(topic)
            out[topic] = (t[order], None if d is None else [d[i] for i in order])
        return out

    def decoded(self, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, object]]:
        """(topic, log_time_ns, rclpy message) in log-time order."""
        for raw in self.messages(topics):
            yield raw.topic, raw.log_time, self.deserialize(raw.data, raw.topic)

    def deserialize(self, data, topic: str):
        """The rclpy message of the serialized ``data`` of ``topic``; BagError if it does not
        deserialize."""
        from rclpy.serialization import deserialize_message
        msgtype = self.topics[topic].type
        try:
            return deserialize_message(data, message_class(msgtype))
        except Exception as exc:  # noqa: BLE001
            raise BagError(f'{self.mcap_path}: a {msgtype} message on {topic} does not '
                           f'deserialize ({exc})') from None
