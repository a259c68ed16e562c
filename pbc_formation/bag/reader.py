"""Reading rosbag2 MCAP bags (a bag directory or a bare ``.mcap`` file) with the mcap reader.

Every problem with the input (missing path, not a bag, truncated or corrupt MCAP, unknown
message type) raises :class:`~pbc_formation.bag.errors.BagError` with a one-line message; a
truncated file's message suggests ``pbc-formation bag recover``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator, NamedTuple

from mcap.reader import make_reader
import yaml

from pbc_formation.bag.errors import BagError
from pbc_formation.bag.schema import message_class
from pbc_formation.bag.writer import METADATA_NAME

__all__ = ['BagReader', 'TopicInfo', 'RawMessage', 'find_mcap']


class _FallBack(Exception):
    """The fast scan met a chunk it does not decode; use the general reader instead."""


@dataclass(frozen=True)
class TopicInfo:
    """One recorded topic: type ('pkg/msg/Type'), message count and offered QoS profiles."""

    name: str
    type: str
    count: int
    qos: tuple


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


class BagReader:
    """Random-access reader of one bag. Use as a context manager or call :meth:`close`."""

    def __init__(self, path):
        self.directory, self.mcap_path, self.metadata = find_mcap(path)
        self.path = Path(path)
        try:
            self._fh = open(self.mcap_path, 'rb')
        except OSError as exc:
            raise BagError(f'{self.mcap_path}: cannot open: {exc.strerror}') from None
        try:
            self._reader = make_reader(self._fh)
            header = self._reader.get_header()
            summary = self._reader.get_summary()
        except Exception as exc:  # noqa: BLE001 - mcap raises many types for a broken file
            self._fh.close()
            raise BagError(f'{self.mcap_path}: truncated or corrupt MCAP (no valid summary '
                           f'or footer: {type(exc).__name__}); {_recover_hint(self.directory)}'
                           ) from None
        if summary is None or summary.statistics is None:
            self._fh.close()
            raise BagError(f'{self.mcap_path}: MCAP without summary (recording not finished?); '
                           f'{_recover_hint(self.directory)}')
        self.profile = header.profile
        self._summary = summary
        stats = summary.statistics
        self.message_count = stats.message_count
        self.start_ns = stats.message_start_time if stats.message_count else None
        self.end_ns = stats.message_end_time if stats.message_count else None
        topics = {}
        for cid, channel in summary.channels.items():
            schema = summary.schemas.get(channel.schema_id)
            msgtype = schema.name if schema is not None else ''
            qos = ()
            text = channel.metadata.get('offered_qos_profiles', '')
            if text:
                try:
                    qos = tuple(yaml.safe_load(text) or ())
                except yaml.YAMLError:
                    qos = ()
            count = stats.channel_message_counts.get(cid, 0)
            if channel.topic in topics:   # the same topic on several channels
                old = topics[channel.topic]
                topics[channel.topic] = TopicInfo(old.name, old.type, old.count + count, old.qos)
            else:
                topics[channel.topic] = TopicInfo(channel.topic, msgtype, count, qos)
        self.topics: dict[str, TopicInfo] = topics
        self._run_info = None

    def __enter__(self) -> 'BagReader':
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._fh.close()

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
        """Serialized messages in log-time order; ``end_ns`` exclusive."""
        topics = None if topics is None else list(topics)
        try:
            for schema, channel, message in self._reader.iter_messages(
                    topics=topics, starting_at=start_ns, ending_before=end_ns,
                    log_time_order=True):
                yield RawMessage(channel.topic, schema.name if schema else '',
                                 message.log_time, message.publish_time, message.data)
        except BagError:
            raise
        except Exception as exc:  # noqa: BLE001
            raise BagError(f'{self.mcap_path}: corrupt MCAP data ({type(exc).__name__}: '
                           f'{exc}); {_recover_hint(self.directory)}') from None

    def scan(self, topics: Iterable[str] | None = None, with_data: Iterable[str] | None = None
             ) -> dict[str, tuple]:
        """Fast bulk read: {topic: (log times [ns] int64 array, [data bytes] or None)}.

        Each topic's messages in log-time order (stable); data only for ``with_data`` topics.
        Walks the data section with struct (uncompressed or lz4 chunks), about 10x faster
        than :meth:`messages` for whole-bag statistics; other compressions fall back to it.
        """
        import struct

        import numpy as np
        wanted = set(self.topics if topics is None else topics)
        keep = set(with_data or ())
        by_id = {cid: ch.topic for cid, ch in self._summary.channels.items()
                 if ch.topic in wanted}
        times: dict[str, list] = {t: [] for t in wanted}
        datas: dict[str, list] = {t: [] for t in keep & wanted}
        head = struct.Struct('<BQ')
        msg_head = struct.Struct('<HIQ')

        def walk(buf, pos, end):
            while pos + 9 <= end:
                opcode, length = head.unpack_from(buf, pos)
                body = pos + 9
                if body + length > end:
                    raise BagError(f'{self.mcap_path}: corrupt MCAP data (record past the '
                                   f'end); {_recover_hint(self.directory)}')
                if opcode == 0x05:
                    cid, _, log = msg_head.unpack_from(buf, body)
                    topic = by_id.get(cid)
                    if topic is not None:
                        times[topic].append(log)
                        if topic in datas:
                            datas[topic].append(bytes(buf[body + 22:body + length]))
                elif opcode == 0x06:
                    (clen,) = struct.unpack_from('<I', buf, body + 28)
                    compression = bytes(buf[body + 32:body + 32 + clen])
                    rpos = body + 32 + clen
                    (rlen,) = struct.unpack_from('<Q', buf, rpos)
                    records = buf[rpos + 8:rpos + 8 + rlen]
                    if compression == b'lz4':
                        import lz4.frame
                        records = memoryview(lz4.frame.decompress(bytes(records)))
                    elif compression:
                        raise _FallBack(compression)
                    walk(records, 0, len(records))
                elif opcode == 0x0F:   # data end
                    return True
                pos = body + length
            return False

        try:
            data = memoryview(self.mcap_path.read_bytes())
            walk(data, 8, len(data))
        except _FallBack:   # compression the fast scan does not handle: general reader
            times = {t: [] for t in wanted}
            datas = {t: [] for t in keep & wanted}
            for raw in self.messages(wanted):
                times[raw.topic].append(raw.log_time)
                if raw.topic in datas:
                    datas[raw.topic].append(raw.data)
            # already in log-time order
        except struct.error:
            raise BagError(f'{self.mcap_path}: corrupt MCAP data; '
                           f'{_recover_hint(self.directory)}') from None
        out = {}
        for topic in wanted:
            t = np.asarray(times[topic], dtype=np.int64)
            order = np.argsort(t, kind='stable')
            d = datas.get(topic)
            out[topic] = (t[order], None if d is None else [d[i] for i in order])
        return out

    def decoded(self, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, object]]:
        """(topic, log_time_ns, rclpy message) in log-time order."""
        from rclpy.serialization import deserialize_message
        for raw in self.messages(topics):
            cls = message_class(raw.type)
            try:
                msg = deserialize_message(raw.data, cls)
            except Exception as exc:  # noqa: BLE001
                raise BagError(f'{self.mcap_path}: a {raw.type} message on {raw.topic} does '
                               f'not deserialize ({exc})') from None
            yield raw.topic, raw.log_time, msg
