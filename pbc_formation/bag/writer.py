"""rosbag2 bag writer: ``DIR/metadata.yaml`` plus one MCAP file ``DIR/<name>_0.mcap``.

The MCAP file follows rosbag2's MCAP storage plugin: profile ``ros2``, schemas in ``ros2msg``
encoding (flattened definitions, :mod:`pbc_formation.bag.schema`), messages in ``cdr``, channel
metadata ``offered_qos_profiles`` and ``topic_type_hash``, a ``rosbag2`` metadata record with the
serialized bag metadata at close, and uncompressed chunks with message indexes; schema and
channel records precede the first chunk that uses them (outside chunks), and the summary
repeats them with the statistics and the chunk and metadata indexes.

Messages are encoded in batches (:meth:`BagWriter.write_many`: one ``struct.pack`` per message
into the open chunk, ~1 us, the mcap library's ``add_message`` takes ~10 us), and
:class:`WriterProcess` runs the writer in a child process of its own (the recorder's, both
stand-alone and in ``run --record``): the recorder appends a 14-byte frame header and the CDR
bytes to a list, sent through a pipe in batches; the encoding, writing and fsyncing run on
another core, off the recording process's GIL.

Crash safety: the open chunk is finished, written, flushed and fsync-ed at least every
``flush_period`` seconds (default 1 s) by :meth:`BagWriter.flush_if_due` (the writer process
calls it every ``flush_period / 10``; :meth:`BagWriter.write` calls it too), and whenever it
exceeds ``chunk_size``. A killed writer therefore loses at most the last ``flush_period`` of
data, and :func:`pbc_formation.bag.recover.recover_bag` rebuilds the index. Chunks are not
compressed, so even a chunk cut in the middle gives back its complete messages.

``metadata.yaml`` is written at open (provisional: no messages, ``custom_data`` key
``pbc_formation.state: recording``) and rewritten at close (``complete``).
"""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path
import queue
import resource
import select
import signal
import struct
import subprocess
import sys
import threading
import time
from typing import Iterable, Mapping
import zlib

from mcap.data_stream import RecordBuilder
from mcap.records import (Channel, Chunk, ChunkIndex, DataEnd, Footer, Header, Metadata,
                          MetadataIndex, Schema, Statistics, SummaryOffset)
from mcap.opcode import Opcode
import yaml

from pbc_formation.bag.errors import BagError
from pbc_formation.bag.schema import message_definition, type_hash

__all__ = ['BagWriter', 'WriterProcess', 'serve_process', 'qos_dict',
           'METADATA_NAME', 'write_metadata_yaml']

#: Name of the MCAP metadata record holding the run information.
METADATA_NAME = 'pbc_formation'
_INFINITE = {'sec': 9223372036, 'nsec': 854775807}
_ZERO = {'sec': 0, 'nsec': 0}
_MAGIC = b'\x89MCAP0\r\n'
#: a message record's opcode, length, channel id, sequence, log and publish time (31 bytes)
_MESSAGE = struct.Struct('<BQHIQQ')
_MESSAGE_FIXED = _MESSAGE.size - 9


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


def _record(record) -> bytes:
    """One MCAP record (an :mod:`mcap.records` object) as bytes."""
    builder = RecordBuilder()
    record.write(builder)
    return builder.end()


class BagWriter:
    """Writes a rosbag2 (MCAP storage) bag directory; not thread-safe (see
    :class:`WriterProcess`).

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
        self._schemas: dict[str, Schema] = {}
        self._topics: dict[str, dict] = {}
        self._channels: list[Channel] = []
        self._seq = [0]                 # messages per channel id (ids from 1)
        self._out: list[bytes] = []     # records not yet written to the file
        self._pos = 0                   # file offset after self._out
        self._crc = 0                   # CRC of the data section so far
        self._chunk: list[bytes] = []   # records of the open chunk
        self._chunk_len = 0
        self._chunk_index: dict[int, list] = {}     # channel id -> [log, offset, ...]
        self._chunk_times = [0, 0]
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._start: int | None = None
        self._end: int | None = None
        self._last_flush = 0.0
        self._dirty = False
        self._open = False
        self._closed = False

    # -- lifecycle ---------------------------------------------------------------------------

    def open(self) -> 'BagWriter':
        """Create the directory, start the MCAP file and write a provisional metadata.yaml."""
        if self._open or self._closed:
            return self
        if self.path.exists() and (not self.path.is_dir() or any(self.path.iterdir())):
            raise BagError(f'{self.path}: exists and is not an empty directory; choose a new '
                           'bag directory')
        try:
            self.path.mkdir(parents=True, exist_ok=True)
            self._fh = open(self.path / self.file_name, 'wb')
        except OSError as exc:
            raise BagError(f'{self.path}: cannot create the bag: {exc.strerror}') from None
        self._open = True
        self._emit(_MAGIC + _record(Header(profile='ros2', library='pbc_formation')))
        if self.run_info:
            self._add_metadata(METADATA_NAME, self.run_info)
        self.flush()
        write_metadata_yaml(self.path, self._yaml_metadata('recording'))
        return self

    def __enter__(self) -> 'BagWriter':
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Finish the MCAP file (summary, index, footer) and write the final metadata.yaml."""
        if self._closed or not self._open:
            self._closed = True
            return
        self._closed = True
        self._finish_chunk()
        info = self._yaml_metadata('complete')
        self._add_metadata('rosbag2', {'serialized_metadata': yaml.safe_dump(
            info['rosbag2_bagfile_information'], sort_keys=False)})
        self._emit(_record(DataEnd(data_section_crc=self._crc)))
        self._emit(self._summary())
        self._write_out()
        os.fsync(self._fh.fileno())
        self._fh.close()
        self._open = False
        write_metadata_yaml(self.path, info)

    # -- writing -----------------------------------------------------------------------------

    def add_topic(self, topic: str, msgtype: str, qos: Iterable[dict] = ()) -> int:
        """Register ``topic`` of ``msgtype`` ('pkg/msg/Type') with its offered QoS profiles;
        returns its channel id (for :meth:`write_many`)."""
        self._check_open()
        if topic in self._topics:
            entry = self._topics[topic]
            if entry['type'] != msgtype:
                raise BagError(f'topic {topic}: type {msgtype} differs from the recorded '
                               f"{entry['type']}")
            entry['qos'].extend(q for q in qos if q not in entry['qos'])
            return entry['channel']
        schema = self._schemas.get(msgtype)
        if schema is None:
            schema = self._schemas[msgtype] = Schema(
                id=len(self._schemas) + 1, name=msgtype, encoding='ros2msg',
                data=message_definition(msgtype).encode())
            self._emit(_record(schema))
        qos = list(qos)
        digest = type_hash(msgtype)
        channel = Channel(id=len(self._channels) + 1, topic=topic, message_encoding='cdr',
                          schema_id=schema.id,
                          metadata={'offered_qos_profiles': yaml.safe_dump(qos, sort_keys=False),
                                    'topic_type_hash': digest})
        self._channels.append(channel)
        self._seq.append(0)
        self._emit(_record(channel))
        self._topics[topic] = {'name': topic, 'type': msgtype, 'qos': qos, 'hash': digest,
                               'channel': channel.id}
        return channel.id

    def write(self, topic: str, data: bytes, log_time_ns: int) -> None:
        """Append one serialized (CDR) message of a registered topic (publish time = log
        time), then :meth:`flush_if_due`."""
        self._check_open()
        entry = self._topics.get(topic)
        if entry is None:
            raise BagError(f'topic {topic} is not registered in {self.path}')
        self.write_many(((entry['channel'], int(log_time_ns), data),))
        self.flush_if_due()

    def write_many(self, items: Iterable[tuple]) -> None:
        """Append ``(channel id, log time [ns], CDR bytes)`` messages to the open chunk,
        finishing a chunk whenever it exceeds ``chunk_size`` (no flush: see
        :meth:`flush_if_due`)."""
        self._check_open()
        chunk, index, seq = self._chunk, self._chunk_index, self._seq
        pos = self._chunk_len
        lo, hi = self._chunk_times
        pack, fixed, limit = _MESSAGE.pack, _MESSAGE_FIXED, self.chunk_size
        empty = pos == 0
        for cid, log, data in items:
            n = seq[cid]
            seq[cid] = n + 1
            size = len(data)
            chunk.append(pack(5, fixed + size, cid, n, log, log))
            chunk.append(data)
            entry = index.get(cid)
            if entry is None:
                entry = index[cid] = []
            entry += (log, pos)
            pos += 9 + fixed + size
            if empty:
                lo = hi = log
                empty = False
            elif log < lo:
                lo = log
            elif log > hi:
                hi = log
            if pos >= limit:
                self._chunk_len, self._chunk_times = pos, [lo, hi]
                self._finish_chunk()
                chunk, index, pos, empty = self._chunk, self._chunk_index, 0, True
        self._chunk_len, self._chunk_times = pos, [lo, hi]
        if not empty:
            self._dirty = True

    def flush_if_due(self, slack: float = 0.0) -> bool:
        """Flush if the last flush is ``flush_period - slack`` [s] old; True if it flushed.

        A caller polling every ``p`` seconds passes ``slack >= p`` so that the gap between
        two flushes stays below ``flush_period`` (the writer process polls every period / 10
        with slack = 3 period / 10: a flush at least every 0.8 period, and the parent's sends,
        every period / 10, keep the data's wait below 0.9 period).
        """
        if not self._open or not (self._dirty or self._out):
            return False
        if self._clock() - self._last_flush < self.flush_period - slack:
            return False
        self.flush()
        return True

    def flush(self) -> None:
        """Finish the open chunk and push everything to the disk (write and fsync)."""
        if not self._open:
            return
        self._finish_chunk()
        self._write_out()
        os.fsync(self._fh.fileno())
        self._last_flush = self._clock()
        self._dirty = False

    # -- records -----------------------------------------------------------------------------

    def _emit(self, data: bytes) -> None:
        """Queue top-level record bytes for the file (after the records queued before)."""
        self._out.append(data)
        self._pos += len(data)
        self._crc = zlib.crc32(data, self._crc)

    def _write_out(self) -> None:
        data = b''.join(self._out)
        self._out = []
        self._fh.write(data)
        self._fh.flush()

    def _finish_chunk(self) -> None:
        """Close the open chunk: the chunk record, its message indexes, its chunk index."""
        if not self._chunk_len:
            return
        records = b''.join(self._chunk)
        lo, hi = self._chunk_times
        start = self._pos
        self._emit(_record(Chunk(compression='', data=records, message_start_time=lo,
                                 message_end_time=hi, uncompressed_crc=zlib.crc32(records),
                                 uncompressed_size=len(records))))
        length = self._pos - start
        offsets = {}
        index_start = self._pos
        for cid, flat in self._chunk_index.items():
            offsets[cid] = self._pos
            self._emit(struct.pack(f'<BQHI{len(flat)}Q', Opcode.MESSAGE_INDEX,
                                   6 + 8 * len(flat), cid, 8 * len(flat), *flat))
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=lo, message_end_time=hi, chunk_start_offset=start,
            chunk_length=length, message_index_offsets=offsets,
            message_index_length=self._pos - index_start, compression='',
            compressed_size=len(records), uncompressed_size=len(records)))
        self._start = lo if self._start is None else min(self._start, lo)
        self._end = hi if self._end is None else max(self._end, hi)
        self._chunk, self._chunk_len, self._chunk_index = [], 0, {}
        self._chunk_times = [0, 0]

    def _add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        record = _record(Metadata(name=name, metadata=dict(data)))
        self._metadata_indexes.append(MetadataIndex(offset=self._pos, length=len(record),
                                                    name=name))
        self._emit(record)

    def _summary(self) -> bytes:
        """Summary section, summary offsets and footer (+ magic) for the file's end."""
        start = self._pos
        groups = [(Opcode.SCHEMA, list(self._schemas.values())),
                  (Opcode.CHANNEL, self._channels),
                  (Opcode.STATISTICS, [self._statistics()]),
                  (Opcode.CHUNK_INDEX, self._chunk_indexes),
                  (Opcode.METADATA_INDEX, self._metadata_indexes)]
        parts, offsets, pos = [], [], start
        for opcode, records in groups:
            data = b''.join(_record(r) for r in records)
            if data:
                offsets.append(SummaryOffset(group_opcode=opcode, group_start=pos,
                                             group_length=len(data)))
                parts.append(data)
                pos += len(data)
        offset_start = pos
        parts.extend(_record(o) for o in offsets)
        summary = b''.join(parts)
        crc = zlib.crc32(struct.pack('<BQQQ', Opcode.FOOTER, 20, start, offset_start),
                         zlib.crc32(summary))
        return summary + _record(Footer(summary_start=start, summary_offset_start=offset_start,
                                        summary_crc=crc)) + _MAGIC

    def _statistics(self) -> Statistics:
        # channels with messages only, as mcap's own writer counts them (readers compare)
        counts = {c.id: self._seq[c.id] for c in self._channels if self._seq[c.id]}
        return Statistics(
            message_count=sum(counts.values()), schema_count=len(self._schemas),
            channel_count=len(self._channels), attachment_count=0,
            metadata_count=len(self._metadata_indexes), chunk_count=len(self._chunk_indexes),
            message_start_time=self._start or 0, message_end_time=self._end or 0,
            channel_message_counts=counts)

    # -- introspection -----------------------------------------------------------------------

    @property
    def counts(self) -> dict[str, int]:
        """Messages written per topic."""
        return {name: self._seq[t['channel']] for name, t in self._topics.items()}

    def _check_open(self):
        if not self._open:
            raise BagError(f'{self.path}: the bag is not open for writing')

    def _yaml_metadata(self, state: str) -> dict:
        custom = dict(self.run_info)
        custom['pbc_formation.state'] = state
        topics = [dict(t, count=self._seq[t['channel']]) for t in self._topics.values()]
        return _metadata(self.file_name, topics, self._start, self._end, custom)


#: a frame of the pipe to a :class:`WriterProcess`: channel id (0: a request), log time [ns]
#: (a request: its code), length of the bytes that follow
FRAME = struct.Struct('<HqI')
_ADD_TOPIC, _COUNTS, _CLOSE = 1, 2, 3
#: frames buffered before a publish sends them without waiting for :meth:`WriterProcess.send`
SEND_AT = 8192
_PIPE_SIZE = 1 << 20     # F_SETPIPE_SZ: room for ~0.2 s of a lock-step run's messages
_IOV = min(os.sysconf('SC_IOV_MAX'), 1024)    # buffers per writev
_CHILD = ('import sys\nfrom pbc_formation.bag.writer import serve_process\n'
          'sys.exit(serve_process(sys.argv[1]))')


class WriterProcess:
    """A :class:`BagWriter` in a child process, fed through a pipe (the recorder's writer:
    the stand-alone recorder's take thread and the taps of ``run --record`` feed it).

    :meth:`put` takes ``(channel id, log time [ns], CDR bytes)`` (any thread); the hot path
    (``frames, header = writer.sink``) appends ``header.pack(cid, log, len(data))`` and the
    bytes to the ``frames`` list in one ``extend`` (atomic under the GIL, so a frame's two
    parts stay together). :meth:`send` writes what is buffered to the pipe (the caller does it
    every ``flush_period / 10``; a publish finding :data:`SEND_AT` frames buffered sends too),
    under a lock, so frames of two threads never interleave. The child
    (:func:`serve_process`) encodes as it reads and flushes with the slack of one more
    period, so data reaches the disk within ``flush_period``. Requests (:meth:`add_topic`,
    :attr:`counts`, :meth:`close`) go in order with the messages, each answered by one JSON
    line. A failure of the child (disk full, or it died) is kept in :attr:`error` and raised
    by :meth:`close` as a :class:`BagError`; what is published after it is dropped.

    The child ignores SIGINT and SIGTERM (a Ctrl-C of the terminal's process group reaches it
    too): it ends when told to close or when its input ends (this process died: it finishes
    the bag with what it got).
    """

    def __init__(self, path, *, run_info: Mapping[str, object] | None = None,
                 flush_period: float = 1.0, chunk_size: int = 256 * 1024):
        self.path = Path(path)
        self.flush_period = float(flush_period)
        self.poll = self.flush_period / 10
        config = json.dumps({'path': str(path), 'run_info': {str(k): str(v) for k, v in
                                                             (run_info or {}).items()},
                             'flush_period': self.flush_period, 'chunk_size': int(chunk_size)})
        env = dict(os.environ)
        env['PYTHONPATH'] = os.pathsep.join([p for p in sys.path if p] +
                                            [p for p in [env.get('PYTHONPATH')] if p])
        try:
            self._proc = subprocess.Popen([sys.executable, '-c', _CHILD, config],
                                          stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                          env=env, bufsize=0, close_fds=True)
        except OSError as exc:
            raise BagError(f'{self.path}: cannot start the bag writer process: '
                           f'{exc.strerror}') from None
        self._out = self._proc.stdin.fileno()
        self._in = self._proc.stdout
        with contextlib.suppress(OSError):
            import fcntl
            fcntl.fcntl(self._out, getattr(fcntl, 'F_SETPIPE_SZ', 1031), _PIPE_SIZE)
        self.frames: list = []
        self.sink = (self.frames, FRAME)
        self._lock = threading.Lock()
        self._topics: dict[str, str] = {}
        self._counts: dict[str, int] = {}
        self.error: str | None = None
        self._broken = False                    # the child is gone
        self._closed = False
        reply = self._reply()                   # the bag is open (or why not)
        if 'path' not in reply:
            self._closed = True
            self._proc.wait()
            raise BagError(reply.get('raise') or f'{self.path}: cannot start the bag writer '
                           f'process: {self.error}')
        self.path = Path(reply['path'])

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def pending(self) -> int:
        """Messages buffered here, not yet sent."""
        return len(self.frames) // 2

    def put(self, item) -> None:
        """Queue ``(channel id, log time [ns], CDR bytes)``."""
        cid, log, data = item
        frames = self.frames
        frames.extend((FRAME.pack(cid, log, len(data)), data))
        if len(frames) >= SEND_AT:
            self.send()

    def send(self) -> None:
        """Write the buffered frames to the pipe (blocks while the child is behind: nothing
        is dropped)."""
        frames = self.frames
        if not frames:
            return
        with self._lock:
            batch = frames[:]
            del frames[:len(batch)]
            if self.error is None and not self._broken and not self._closed:
                self._write(batch)

    def _write(self, parts: list) -> None:
        """Write ``parts`` (bytes) to the pipe: ``writev`` of up to :data:`_IOV` at a time,
        straight from the publishers' bytes (a join first would copy them once more)."""
        try:
            for i in range(0, len(parts), _IOV):
                some = parts[i:i + _IOV]
                sent = os.writev(self._out, some)
                if sent < sum(map(len, some)):      # interrupted: the rest, plainly
                    view = memoryview(b''.join(some))[sent:]
                    while view:
                        view = view[os.write(self._out, view):]
        except OSError:
            self._failed()

    def _failed(self) -> None:
        """The child is gone (its input closed): its last word, or its exit status."""
        if self._broken:
            return
        self._broken = True
        line = b''
        with contextlib.suppress(OSError):
            if select.select([self._in], [], [], 1.0)[0]:
                line = self._in.read()
        for text in line.splitlines():
            with contextlib.suppress(ValueError, AttributeError):
                reply = json.loads(text)
                self.error = self.error or reply.get('async_error') or reply.get('error')
        if self.error is None:
            code = self._proc.wait()
            self.error = f'the bag writer process exited (status {code})'

    def _request(self, code: int, payload=None):
        """Send a request after what is buffered; its reply (a dict)."""
        data = json.dumps(payload).encode()
        with self._lock:
            batch = self.frames[:]
            del self.frames[:len(batch)]
            if self._broken or self._closed:
                return {'error': self.error or 'closed'}
            if self.error is not None:
                batch = []              # the child drops messages after its error
            batch += (FRAME.pack(0, code, len(data)), data)
            self._write(batch)
            if self._broken:
                return {'error': self.error}
            return self._reply()

    def _reply(self) -> dict:
        """The child's answer to the last request (a write error it reported meanwhile is
        kept in :attr:`error`)."""
        while True:
            line = self._in.readline()
            if not line:
                self._failed()
                return {'error': self.error}
            reply = json.loads(line)
            if 'async_error' not in reply:
                break
            self.error = self.error or reply['async_error']
        if reply.get('error') and self.error is None:
            self.error = reply['error']
        return reply

    def check(self) -> None:
        """Read a write error the child reported (without waiting) into :attr:`error`."""
        if self.error is not None or self._broken or self._closed or \
                not self._lock.acquire(blocking=False):
            return
        try:                # (no request is waiting for its reply: this line is not one)
            if select.select([self._in], [], [], 0)[0]:
                line = self._in.readline()
                if line:
                    self.error = json.loads(line).get('async_error')
                else:
                    self._failed()
        finally:
            self._lock.release()

    def add_topic(self, topic: str, msgtype: str, qos: Iterable[dict] = ()) -> int:
        """As :meth:`BagWriter.add_topic` (the child answers with the channel id)."""
        reply = self._request(_ADD_TOPIC, [topic, msgtype, list(qos)])
        if 'raise' in reply:
            raise BagError(reply['raise'])
        if 'cid' not in reply:
            raise BagError(f'{self.path}: writing the bag failed: {self.error}')
        self._topics[topic] = msgtype
        return reply['cid']

    def topic_type(self, topic: str) -> str:
        return self._topics[topic]

    @property
    def counts(self) -> dict[str, int]:
        """Messages written per topic (everything sent before the request; after
        :meth:`close`, the final counts)."""
        if not self._closed and not self._broken:
            self._counts = self._request(_COUNTS).get('counts', self._counts)
        return dict(self._counts)

    def close(self) -> None:
        """Send what is buffered, finish the bag and wait for the child (idempotent); a
        :class:`BagError` if writing failed."""
        if self._closed:
            return
        reply = self._request(_CLOSE)
        self._closed = True
        self._counts = reply.get('counts', self._counts)
        #: the child's CPU time [s] (user + system), once closed
        self.child_cpu_s = reply.get('cpu_s')
        with contextlib.suppress(OSError):
            self._proc.stdin.close()
        try:
            self._proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()
        self._in.close()
        error = self.error or reply.get('error')
        if error is not None:
            self.error = None
            raise BagError(f'{self.path}: writing the bag failed: {error}')


def serve_process(config: str) -> int:
    """The child of :class:`WriterProcess`: open the bag, then read frames from stdin and
    write them, answering each request with one JSON line on stdout, until told to close or
    stdin ends (then the bag is finished with what came). A write error is reported once
    (``async_error``) and stops the writing; the requests are still answered."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)
    cfg = json.loads(config)
    out = sys.stdout.buffer

    def answer(**reply) -> None:
        out.write(json.dumps(reply).encode() + b'\n')
        out.flush()
    writer = BagWriter(cfg['path'], run_info=cfg['run_info'], chunk_size=cfg['chunk_size'],
                       flush_period=cfg['flush_period'])
    try:
        writer.open()
    except (BagError, OSError) as exc:
        answer(**{'raise': str(exc)})
        return 2
    answer(path=str(writer.path))
    server = _Server(writer, answer)
    chunks: queue.SimpleQueue = queue.SimpleQueue()
    threading.Thread(target=_read_pipe, args=(sys.stdin.buffer.fileno(), chunks),
                     name='bag-pipe', daemon=True).start()
    poll = writer.flush_period / 10
    while not server.done:
        try:
            data = chunks.get(timeout=poll)
        except queue.Empty:
            data = b''
        while data:
            server.feed(data)
            if server.done:
                break
            try:
                data = chunks.get_nowait()
            except queue.Empty:
                data = b''
        if data is None:
            break                   # the parent is gone: finish with what came
        server.flush(slack=3 * poll)    # the parent sends every poll
    if not server.done:
        server.finish()
    return 0


def _read_pipe(fd: int, chunks) -> None:
    """The child's reader thread: keeps the pipe drained while the writer is in a write or
    an fsync (a full pipe would block the publishers); None at the end of the input."""
    while True:
        try:
            data = os.read(fd, _PIPE_SIZE)
        except OSError:
            data = b''
        chunks.put(data or None)
        if not data:
            return


class _Server:
    """The frame parser and bag writer of :func:`serve_process`."""

    def __init__(self, writer: BagWriter, answer):
        self.writer, self.answer = writer, answer
        self.error: str | None = None
        self.done = False
        self._rest = b''

    def feed(self, data: bytes) -> None:
        buf = self._rest + data if self._rest else data
        unpack, hsize = FRAME.unpack_from, FRAME.size
        pos, end, items = 0, len(buf), []
        while pos + hsize <= end:
            cid, log, size = unpack(buf, pos)
            stop = pos + hsize + size
            if stop > end:
                break
            body = buf[pos + hsize:stop]
            pos = stop
            if cid:
                items.append((cid, log, body))
                continue
            self._write(items)
            items = []
            self._request(log, body)
            if self.done:
                return
        self._rest = buf[pos:]
        self._write(items)

    def _write(self, items) -> None:
        if not items or self.error is not None:
            return
        try:
            self.writer.write_many(items)
        except (OSError, BagError) as exc:
            self._fail(exc)

    def flush(self, slack: float) -> None:
        if self.error is None:
            try:
                self.writer.flush_if_due(slack=slack)
            except OSError as exc:
                self._fail(exc)

    def _fail(self, exc) -> None:
        self.error = str(exc)
        self.answer(async_error=self.error)

    def finish(self) -> None:
        try:
            self.writer.close()
        except OSError as exc:
            if self.error is None:
                self.error = str(exc)
        self.done = True

    def _request(self, code: int, body: bytes) -> None:
        w = self.writer
        if code == _ADD_TOPIC:
            topic, msgtype, qos = json.loads(body)
            try:
                self.answer(cid=w.add_topic(topic, msgtype, qos))
            except BagError as exc:
                self.answer(**{'raise': str(exc)})
        elif code == _COUNTS:
            self.answer(counts=w.counts, error=self.error)
        else:
            self.finish()
            use = resource.getrusage(resource.RUSAGE_SELF)
            self.answer(counts=w.counts, error=self.error, cpu_s=use.ru_utime + use.ru_stime)
