"""rosbag2 bag writer: ``DIR/metadata.yaml`` plus one MCAP file ``DIR/<name>_0.mcap``.

The MCAP file follows rosbag2's MCAP storage plugin: profile ``ros2``, schemas in ``ros2msg``
encoding (flattened definitions, :mod:`pbc_formation.bag.schema`), messages in ``cdr``, channel
metadata ``offered_qos_profiles`` and ``topic_type_hash``, a ``rosbag2`` metadata record with the
serialized bag metadata at close, and uncompressed chunks with message indexes.

Crash safety: the open chunk is finished, written, flushed and fsync-ed at least every
``flush_period`` seconds (default 1 s) by :meth:`BagWriter.flush_if_due` (the recorder calls it
from a timer; :meth:`BagWriter.write` calls it too), and whenever it exceeds ``chunk_size``. A
killed writer therefore loses at most the last ``flush_period`` of data, and
:func:`pbc_formation.bag.recover.recover_bag` rebuilds the index. Chunks are not compressed, so
even a chunk cut in the middle gives back its complete messages.

``metadata.yaml`` is written at open (provisional: no messages, ``custom_data`` key
``pbc_formation.state: recording``) and rewritten at close (``complete``).
"""

from __future__ import annotations

import os
from pathlib import Path
import time
from typing import Iterable, Mapping

from mcap.writer import CompressionType, Writer
import yaml

from pbc_formation.bag.errors import BagError
from pbc_formation.bag.schema import message_definition, type_hash

__all__ = ['BagWriter', 'qos_dict', 'METADATA_NAME', 'write_metadata_yaml']

#: Name of the MCAP metadata record holding the run information.
METADATA_NAME = 'pbc_formation'
_INFINITE = {'sec': 9223372036, 'nsec': 854775807}
_ZERO = {'sec': 0, 'nsec': 0}


def qos_dict(reliability: str = 'reliable', durability: str = 'volatile',
             history: str = 'keep_last', depth: int = 10) -> dict:
    """One offered QoS profile in the rosbag2 metadata version 9 form."""
    return {'history': history, 'depth': int(depth), 'reliability': reliability,
            'durability': durability, 'deadline': dict(_INFINITE),
            'lifespan': dict(_INFINITE), 'liveliness': 'automatic',
            'liveliness_lease_duration': dict(_INFINITE),
            'avoid_ros_namespace_conventions': False}


def _metadata(file_name: str, topics: Iterable[dict], start_ns: int | None,
              end_ns: int | None, custom: Mapping[str, str]) -> dict:
    topics = list(topics)
    count = sum(t['count'] for t in topics)
    start = start_ns if count and start_ns is not None else 0
    duration = (end_ns - start_ns) if count and start_ns is not None else 0
    return {'rosbag2_bagfile_information': {
        'version': 9,
        'storage_identifier': 'mcap',
        'duration': {'nanoseconds': int(duration)},
        'starting_time': {'nanoseconds_since_epoch': int(start)},
        'message_count': int(count),
        'topics_with_message_count': [
            {'topic_metadata': {'name': t['name'], 'type': t['type'],
                                'serialization_format': 'cdr',
                                'offered_qos_profiles': list(t['qos']),
                                'type_description_hash': t['hash']},
             'message_count': int(t['count'])} for t in topics],
        'compression_format': '',
        'compression_mode': '',
        'relative_file_paths': [file_name],
        'files': [{'path': file_name,
                   'starting_time': {'nanoseconds_since_epoch': int(start)},
                   'duration': {'nanoseconds': int(duration)},
                   'message_count': int(count)}],
        'custom_data': {str(k): str(v) for k, v in custom.items()},
        'ros_distro': 'jazzy',
    }}


def write_metadata_yaml(directory: Path, metadata: dict) -> None:
    """Write ``directory/metadata.yaml`` atomically (temporary file, fsync, rename)."""
    path = Path(directory) / 'metadata.yaml'
    tmp = path.with_suffix('.yaml.tmp')
    with open(tmp, 'w') as fh:
        yaml.safe_dump(metadata, fh, sort_keys=False, default_flow_style=False)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


class BagWriter:
    """Writes a rosbag2 (MCAP storage) bag directory.

    :param path: the bag directory; created, must not exist or be empty.
    :param run_info: string map stored as MCAP metadata ``pbc_formation`` and as
        ``custom_data`` in ``metadata.yaml``.
    :param chunk_size: bytes after which a chunk is finished.
    :param flush_period: seconds; the longest time data stays in memory.

    Use as a context manager or call :meth:`open` and :meth:`close` (idempotent).
    """

    def __init__(self, path, *, run_info: Mapping[str, object] | None = None,
                 chunk_size: int = 256 * 1024, flush_period: float = 1.0,
                 clock=time.monotonic):
        self.path = Path(path)
        self.file_name = f'{self.path.name or "bag"}_0.mcap'
        self.run_info = {str(k): str(v) for k, v in (run_info or {}).items()}
        self.chunk_size = int(chunk_size)
        self.flush_period = float(flush_period)
        self._clock = clock
        self._fh = None
        self._mcap: Writer | None = None
        self._schemas: dict[str, int] = {}
        self._topics: dict[str, dict] = {}
        self._start: int | None = None
        self._end: int | None = None
        self._last_flush = 0.0
        self._dirty = False
        self._closed = False

    # -- lifecycle ---------------------------------------------------------------------------

    def open(self) -> 'BagWriter':
        """Create the directory, start the MCAP file and write a provisional metadata.yaml."""
        if self._mcap is not None or self._closed:
            return self
        if self.path.exists() and (not self.path.is_dir() or any(self.path.iterdir())):
            raise BagError(f'{self.path}: exists and is not an empty directory; choose a new '
                           'bag directory')
        try:
            self.path.mkdir(parents=True, exist_ok=True)
            self._fh = open(self.path / self.file_name, 'wb')
        except OSError as exc:
            raise BagError(f'{self.path}: cannot create the bag: {exc.strerror}') from None
        self._mcap = Writer(self._fh, chunk_size=self.chunk_size,
                            compression=CompressionType.NONE)
        self._mcap.start(profile='ros2', library='pbc_formation')
        if self.run_info:
            self._mcap.add_metadata(METADATA_NAME, self.run_info)
        self._fh.flush()
        os.fsync(self._fh.fileno())
        write_metadata_yaml(self.path, self._yaml_metadata('recording'))
        self._last_flush = self._clock()
        return self

    def __enter__(self) -> 'BagWriter':
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Finish the MCAP file (summary, index, footer) and write the final metadata.yaml."""
        if self._closed or self._mcap is None:
            self._closed = True
            return
        self._closed = True
        info = self._yaml_metadata('complete')
        self._mcap.add_metadata('rosbag2', {'serialized_metadata': yaml.safe_dump(
            info['rosbag2_bagfile_information'], sort_keys=False)})
        self._mcap.finish()
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self._fh.close()
        self._mcap = None
        write_metadata_yaml(self.path, info)

    @property
    def closed(self) -> bool:
        return self._closed

    # -- writing -----------------------------------------------------------------------------

    def add_topic(self, topic: str, msgtype: str, qos: Iterable[dict] = ()) -> None:
        """Register ``topic`` of ``msgtype`` ('pkg/msg/Type') with its offered QoS profiles."""
        self._check_open()
        if topic in self._topics:
            entry = self._topics[topic]
            if entry['type'] != msgtype:
                raise BagError(f'topic {topic}: type {msgtype} differs from the recorded '
                               f"{entry['type']}")
            entry['qos'].extend(q for q in qos if q not in entry['qos'])
            return
        if msgtype not in self._schemas:
            self._schemas[msgtype] = self._mcap.register_schema(
                name=msgtype, encoding='ros2msg',
                data=message_definition(msgtype).encode())
        qos = list(qos)
        digest = type_hash(msgtype)
        channel = self._mcap.register_channel(
            topic=topic, message_encoding='cdr', schema_id=self._schemas[msgtype],
            metadata={'offered_qos_profiles': yaml.safe_dump(qos, sort_keys=False),
                      'topic_type_hash': digest})
        self._topics[topic] = {'name': topic, 'type': msgtype, 'qos': qos, 'hash': digest,
                               'count': 0, 'channel': channel}

    def topic_type(self, topic: str) -> str:
        """The message type of a registered topic."""
        return self._topics[topic]['type']

    def write(self, topic: str, data: bytes, log_time_ns: int,
              publish_time_ns: int | None = None) -> None:
        """Append one serialized (CDR) message of a registered topic."""
        self._check_open()
        entry = self._topics.get(topic)
        if entry is None:
            raise BagError(f'topic {topic} is not registered in {self.path}')
        log_time_ns = int(log_time_ns)
        self._mcap.add_message(channel_id=entry['channel'], log_time=log_time_ns,
                               data=bytes(data), sequence=entry['count'],
                               publish_time=log_time_ns if publish_time_ns is None
                               else int(publish_time_ns))
        entry['count'] += 1
        if self._start is None or log_time_ns < self._start:
            self._start = log_time_ns
        if self._end is None or log_time_ns > self._end:
            self._end = log_time_ns
        self._dirty = True
        self.flush_if_due()

    def flush_if_due(self, slack: float = 0.0) -> bool:
        """Flush if the last flush is ``flush_period - slack`` [s] old; True if it flushed.

        A caller polling every ``p`` seconds passes ``slack >= p`` so that the gap between
        two flushes stays below ``flush_period`` (the recorder polls every period / 10 with
        slack = period / 5: a flush at least every 0.9 period).
        """
        if self._mcap is None or not self._dirty:
            return False
        if self._clock() - self._last_flush < self.flush_period - slack:
            return False
        self.flush()
        return True

    def flush(self) -> None:
        """Finish the open chunk and push everything to the disk (flush and fsync)."""
        if self._mcap is None:
            return
        self._mcap.flush()
        os.fsync(self._fh.fileno())
        self._last_flush = self._clock()
        self._dirty = False

    # -- introspection -----------------------------------------------------------------------

    @property
    def counts(self) -> dict[str, int]:
        """Messages written per topic."""
        return {name: t['count'] for name, t in self._topics.items()}

    def _check_open(self):
        if self._mcap is None:
            raise BagError(f'{self.path}: the bag is not open for writing')

    def _yaml_metadata(self, state: str) -> dict:
        custom = dict(self.run_info)
        custom['pbc_formation.state'] = state
        return _metadata(self.file_name, self._topics.values(), self._start, self._end, custom)
