"""The one walker of MCAP records, shared by the reader (scan, validation) and recover.

:func:`walk` reads the data section of an MCAP file (a buffer: bytes, mmap or memoryview)
record by record from the magic to the Data End record, and descends into chunks. Every
chunk is checked before its records are used (the decompression limit, over which is a
:class:`~pbc_formation.bag.errors.BagError`, the declared size, the CRC: docs/bags.md, Limits),
and the Data End record's data-section CRC when set.

What fails a check is *damage*: a record whose length runs past the end of its buffer or
past the next record, an unknown opcode, a record body that does not parse, a chunk that
does not decompress or whose CRC or size does not match. Each damage is given to
``on_damage`` (offset, reason); a strict caller (scan, validation) raises from it, recover
notes it and the walk resynchronises on the next valid record: the next position from which
records check out by content one after another (a message or message index of a known
channel, a schema, channel, metadata or attachment record that parses, a chunk that
decompresses and checks out in full, a Data End record or footer only where it closes the
file). A record cut by the end of a file that does not end with the closing magic (for a
chunk: whose header agrees with its length) is the cut of a truncated file, not damage
(:attr:`Walk.cut_at`); an uncompressed chunk cut in the middle still gives its complete
records.

Messages go to ``on_message(channel_id, sequence, log_time, publish_time, data)`` with
``data`` a memoryview into the buffer (or into the decompressed chunk).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from io import BytesIO
import re
import struct
from typing import Callable
import zlib

import lz4.frame
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Metadata, Schema
import zstandard

from pbc_formation.bag.errors import BagError

__all__ = ['walk', 'Walk', 'Damage', 'DamagedData', 'decompress', 'decompress_file', 'MAGIC',
           'DEFAULT_MAX_DECOMPRESSED', 'limit_text']

MAGIC = b'\x89MCAP0\r\n'
#: Default bound [bytes] of any one decompressed unit (chunk, message or file).
DEFAULT_MAX_DECOMPRESSED = 256 * 2**20
_HEAD = struct.Struct('<BQ')
_MSG = struct.Struct('<HIQQ')          # channel id, sequence, log time, publish time
_CHUNK = struct.Struct('<QQQII')       # start, end, uncompressed size, crc, compression length
_TOP = frozenset(int(op) for op in Opcode) - {int(Opcode.HEADER)}
_INNER = frozenset((int(Opcode.SCHEMA), int(Opcode.CHANNEL), int(Opcode.MESSAGE)))
# a record head: an opcode byte, then a length below 4 GiB (little-endian: 4 zero bytes last);
# a lookahead, so that candidates may overlap (a false one must not hide the true one after it)
_CANDIDATE = re.compile(rb'(?=[\x01-\x10][\x00-\xff]{4}\x00\x00\x00\x00)', re.DOTALL)
_CHAIN = 3          # records that must parse in a row for a resynchronisation point
_FOOTER_BODY = 20   # summary start, summary offset start, summary CRC


@dataclass
class Damage:
    """A damaged region: the offset [bytes] of the first bad byte (in the file, or of the
    chunk holding it), why, and how many bytes were skipped."""

    offset: int
    reason: str
    skipped: int = 0

    def __str__(self) -> str:
        return f'offset {self.offset}: {self.reason}'


@dataclass
class Walk:
    """What :func:`walk` found (schemas and channels by id, metadata records in order)."""

    schemas: dict = field(default_factory=dict)
    channels: dict = field(default_factory=dict)
    metadata: list = field(default_factory=list)
    counts: dict = field(default_factory=dict)       # messages per channel id
    damage: list = field(default_factory=list)
    complete: bool = False      # the Data End record was reached
    cut_at: int | None = None   # offset of the record cut by the end of the file
    good_bytes: int = 0         # end offset of the last record read whole


class DamagedData(Exception):
    """A record that fails a check (becomes a :class:`Damage`)."""


def limit_text(limit: int) -> str:
    return (f'the decompression limit of {limit / 2**20:g} MiB (raise it with '
            '--max-decompressed MIB)')


def _inflate(src, fmt: str, cap: int, write) -> int:
    """Decompress the file object ``src`` (``fmt`` zstd or lz4) into ``write`` in parts, at
    most ``cap + 1`` bytes; the bytes written. The decompressors' own exceptions on corrupt
    data, BagError on an unknown format."""
    if fmt == 'zstd':
        reader = zstandard.ZstdDecompressor().stream_reader(src, read_across_frames=True)
    elif fmt == 'lz4':
        reader = lz4.frame.LZ4FrameFile(src, 'rb')
    else:
        raise BagError(f'compression {fmt!r} is not supported (zstd, lz4)')
    total = 0
    with reader:
        while total <= cap:
            part = reader.read(min(1 << 20, cap + 1 - total))
            if not part:
                break
            write(part)
            total += len(part)
    return total


def decompress(data, fmt: str, limit: int, size: int | None = None) -> bytes:
    """``data`` decompressed (``fmt`` zstd or lz4), at most ``limit`` bytes, else BagError.

    With ``size`` (declared), a result of another size is damage (:class:`DamagedData`). Corrupt
    data is damage too; an unknown format is a BagError.
    """
    parts = []
    try:
        n = _inflate(BytesIO(data), fmt, limit if size is None else size, parts.append)
    except BagError:
        raise
    except Exception as exc:  # noqa: BLE001 - zstandard and lz4 raise their own types
        raise DamagedData(f'corrupt {fmt} data ({type(exc).__name__})') from None
    if size is None:
        if n > limit:
            raise BagError(f'a {fmt} message decompresses to more than {limit_text(limit)}')
    elif n != size:
        more = 'more than ' if n > size else ''
        raise DamagedData(f'{fmt} data decompresses to {more}{n} bytes, not the '
                          f'declared {size}')
    return b''.join(parts)


def decompress_file(src, dst, fmt: str, limit: int) -> None:
    """Decompress the file object ``src`` (rosbag2 file compression) into ``dst``, at most
    ``limit`` bytes; BagError on corrupt data, an unknown format or over the limit."""
    try:
        total = _inflate(src, fmt, limit, dst.write)
    except BagError:
        raise
    except Exception as exc:  # noqa: BLE001
        raise BagError(f'the {fmt}-compressed file does not decompress ({type(exc).__name__}: '
                       f'{exc})') from None
    if total > limit:
        raise BagError(f'the {fmt}-compressed file decompresses to more than '
                       f'{limit_text(limit)}')


def _parse(cls, body):
    try:
        return cls.read(ReadDataStream(BytesIO(bytes(body))))
    except Exception as exc:  # noqa: BLE001 - a body that does not parse
        raise DamagedData(f'{cls.__name__} record does not parse ({type(exc).__name__})') from None


def _closed(buf, end) -> bool:
    """True if buf[:end] ends with the closing magic."""
    return end >= len(MAGIC) and bytes(buf[end - len(MAGIC):end]) == MAGIC


def _is_cut(buf, opcode, length, body, end) -> bool:
    """True if a top-level record whose ``length`` runs past the end of the file is the cut
    of a truncated file rather than a bad length: the file does not end with the closing
    magic, and a chunk's own header agrees with its length (as far as the file holds it)."""
    if _closed(buf, end):
        return False
    if opcode != Opcode.CHUNK or end - body < _CHUNK.size:
        return True
    clen = _CHUNK.unpack_from(buf, body)[4]
    pos = body + _CHUNK.size + clen
    if pos + 8 > end:
        return clen < length
    (rlen,) = struct.unpack_from('<Q', buf, pos)
    return pos + 8 + rlen == body + length


def _checks_out(buf, opcode, body, length, known) -> bool:
    """True if the data-section record buf[body:body + length] (not a chunk, Data End or
    footer) checks out for a resynchronisation: a message or message index of a channel in
    ``known`` (a channel record's id is added to it), a schema, channel, metadata or attachment
    record that parses. Summary records do not belong in the data section."""
    if opcode == Opcode.MESSAGE:
        return length >= _MSG.size and struct.unpack_from('<H', buf, body)[0] in known
    if opcode == Opcode.MESSAGE_INDEX:
        if length < 6:
            return False
        cid, size = struct.unpack_from('<HI', buf, body)
        return cid in known and size == length - 6 and size % 16 == 0
    cls = {Opcode.CHANNEL: Channel, Opcode.SCHEMA: Schema, Opcode.METADATA: Metadata,
           Opcode.ATTACHMENT: Attachment}.get(opcode)
    if cls is None:
        return False
    try:
        rec = _parse(cls, buf[body:body + length])
    except DamagedData:
        return False
    if opcode == Opcode.CHANNEL:
        known.add(rec.id)
    return True


def _closes(buf, opcode, body, length, end) -> bool:
    """True if the Data End record or footer with body buf[body:body + length] closes the
    file: a footer of 20 bytes followed by the closing magic at the end of the file; a Data
    End record of 4 bytes that ends a truncated file, or is followed by the summary the
    footer points to (or, without a summary, by the footer)."""
    nxt = body + length
    closed = _closed(buf, end)
    if opcode == Opcode.FOOTER:
        return length == _FOOTER_BODY and closed and nxt + len(MAGIC) == end
    if length != 4:
        return False
    if not closed:
        return nxt == end
    foot = end - len(MAGIC) - _HEAD.size - _FOOTER_BODY
    if foot < nxt or buf[foot] != Opcode.FOOTER or \
            struct.unpack_from('<Q', buf, foot + 1)[0] != _FOOTER_BODY:
        return False
    (summary,) = struct.unpack_from('<Q', buf, foot + _HEAD.size)
    return summary == nxt if summary else foot == nxt


class _Walker:
    def __init__(self, on_message, on_damage, limit, wanted=None):
        self.on_message = on_message
        self.wanted = wanted
        self.on_damage = on_damage
        self.limit = limit
        self.out = Walk()

    def damage(self, offset, reason, skipped=0):
        item = Damage(offset, reason, skipped)
        self.out.damage.append(item)
        self.on_damage(item)

    # --- chunks
    def chunk_records(self, buf, body, end, cut=False):
        """The records buffer of the chunk whose body is buf[body:end] (None: cut and
        compressed, it cannot be decoded)."""
        if end - body < _CHUNK.size:
            raise DamagedData('chunk header cut short')
        _, _, size, crc, clen = _CHUNK.unpack_from(buf, body)
        pos = body + _CHUNK.size
        if pos + clen + 8 > end:
            raise DamagedData('chunk header does not fit the record')
        try:
            fmt = bytes(buf[pos:pos + clen]).decode()
        except UnicodeDecodeError:
            raise DamagedData('chunk compression name is not text') from None
        pos += clen
        (rlen,) = struct.unpack_from('<Q', buf, pos)
        pos += 8
        if fmt not in ('', 'zstd', 'lz4'):
            raise BagError(f'chunk compression {fmt!r} is not supported (zstd, lz4)')
        if size > self.limit:
            raise BagError(f'a chunk declares {size} bytes uncompressed, over '
                           f'{limit_text(self.limit)}')
        if cut:
            return None if fmt else buf[pos:min(end, pos + rlen)]
        if pos + rlen != end:
            raise DamagedData('chunk data length does not match the record')
        data = buf[pos:end]
        if fmt:
            data = memoryview(decompress(data, fmt, self.limit, size))
        elif rlen != size:
            raise DamagedData(f'uncompressed chunk of {rlen} bytes declares {size}')
        if crc and zlib.crc32(data) != crc:
            raise DamagedData('chunk CRC mismatch')
        return data

    def chunk(self, buf, body, end, offset, cut=False):
        data = self.chunk_records(buf, body, end, cut)
        if data is not None:
            self.records(data, 0, len(data), _INNER, offset, partial=cut)

    # --- records
    def check_chain(self, buf, pos, end, allowed, depth=_CHAIN, known=None):
        """True if records parse and check out from ``pos``: ``depth`` in a row, a chunk that
        checks out, the Data End record or footer that closes the file, or up to the end of
        the buffer (or of the data section)."""
        known = set(self.out.channels) if known is None else known
        for _ in range(depth):
            if pos == end:
                return True
            if pos + _HEAD.size > end:
                return False
            opcode, length = _HEAD.unpack_from(buf, pos)
            body = pos + _HEAD.size
            if opcode not in allowed or length > end - body:
                return False
            if opcode == Opcode.CHUNK:
                try:
                    data = self.chunk_records(buf, body, body + length)
                except (DamagedData, BagError):
                    return False
                return self.check_chain(data, 0, len(data), _INNER, len(data), known)
            if opcode in (Opcode.DATA_END, Opcode.FOOTER):
                return _closes(buf, opcode, body, length, end)
            if not _checks_out(buf, opcode, body, length, known):
                return False
            pos = body + length
        return True

    def resync(self, buf, pos, end, allowed):
        """The next position after ``pos`` where records parse again, or None."""
        for match in _CANDIDATE.finditer(buf, pos + 1, end):
            q = match.start()
            if buf[q] in allowed and self.check_chain(buf, q, end, allowed):
                return q
        return None

    def records(self, buf, pos, end, allowed, base=None, partial=False):
        """Walk buf[pos:end]; ``base`` the chunk's file offset (None: top level)."""
        top = base is None
        out = self.out
        channels, counts, on_message = out.channels, out.counts, self.on_message
        wanted = self.wanted
        head, msg, msg_size = _HEAD.unpack_from, _MSG.unpack_from, _MSG.size
        while pos < end:
            if pos + 9 <= end:          # the fast path: a message of a known channel
                opcode, length = head(buf, pos)
                nxt = pos + 9 + length
                if opcode == 5 and msg_size <= length and nxt <= end:
                    cid, seq, log, pub = msg(buf, pos + 9)
                    if cid in channels:
                        counts[cid] = counts.get(cid, 0) + 1
                        if wanted is None or cid in wanted:
                            on_message(cid, seq, log, pub, buf[pos + 9 + msg_size:nxt])
                        pos = nxt
                        if top:
                            out.good_bytes = pos
                        continue
            where = pos if top else base
            if pos + _HEAD.size > end:
                if top:
                    self.out.cut_at = pos
                elif not partial:
                    self.damage(where, 'a record head cut short in the chunk')
                return
            opcode, length = _HEAD.unpack_from(buf, pos)
            body = pos + _HEAD.size
            nxt = body + length
            again = False          # not searched yet
            try:
                if opcode not in allowed and not (top and opcode >= 0x80):
                    raise DamagedData(f'unknown record opcode 0x{opcode:02x}')
                if length > end - body:
                    cut = top and _is_cut(buf, opcode, length, body, end)
                    again = None if cut else self.resync(buf, pos, end, allowed)
                    if again is None:
                        if top:
                            self.out.cut_at = pos
                            if opcode == Opcode.CHUNK:
                                self.chunk(buf, body, end, pos, cut=True)
                        elif not partial:
                            self.damage(where, 'a record runs past the end of its chunk')
                        return
                    raise DamagedData(f'a record of {length} bytes runs past the next valid '
                                      'record')
                if opcode == Opcode.MESSAGE:
                    if length < _MSG.size:
                        raise DamagedData('message record shorter than its header')
                    cid = _MSG.unpack_from(buf, body)[0]
                    raise DamagedData(f'message on unknown channel {cid}')
                elif opcode == Opcode.CHUNK:
                    self.chunk(buf, body, nxt, pos)
                elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
                    schema = opcode == Opcode.SCHEMA
                    rec = _parse(Schema if schema else Channel, buf[body:nxt])
                    (self.out.schemas if schema else self.out.channels)[rec.id] = rec
                elif opcode == Opcode.METADATA:
                    self.out.metadata.append(_parse(Metadata, buf[body:nxt]))
                elif opcode == Opcode.DATA_END:
                    if length >= 4:
                        (crc,) = struct.unpack_from('<I', buf, body)
                        if crc and not self.out.damage and zlib.crc32(buf[:pos]) != crc:
                            self.damage(pos, 'data section CRC mismatch')
                    self.out.complete = True
                    self.out.good_bytes = nxt
                    return
                elif opcode == Opcode.FOOTER:
                    self.out.complete = True
                    return
            except DamagedData as exc:
                if again is False:
                    # a record that fits but fails a check is skipped whole (its content is
                    # not to be trusted) when records go on after it; else search
                    fits = length <= end - body and self.check_chain(buf, nxt, end, allowed)
                    again = nxt if fits else self.resync(buf, pos, end, allowed)
                self.damage(where, str(exc), (end if again is None else again) - pos)
                if again is None:
                    return
                pos = again
                continue
            pos = nxt
            if top:
                self.out.good_bytes = pos


def walk(buf, on_message: Callable = lambda *a: None, on_damage: Callable = lambda d: None,
         max_decompressed: int = DEFAULT_MAX_DECOMPRESSED, schemas=None, channels=None,
         wanted=None) -> Walk:
    """Walk the MCAP file in ``buf``; see the module docstring. BagError if it is no MCAP
    file, a chunk is over the decompression limit or uses an unknown compression.

    ``schemas`` and ``channels`` (by id) are known before the walk (recover: from the
    damaged file's summary, so a channel whose record was in a damaged chunk is not lost).
    ``wanted``: the channel ids whose messages go to ``on_message`` (None: all); every
    message is checked and counted all the same.
    """
    if len(buf) < len(MAGIC) or bytes(buf[:len(MAGIC)]) != MAGIC:
        raise BagError('not an MCAP file (bad magic)')
    walker = _Walker(on_message, on_damage, int(max_decompressed),
                     None if wanted is None else frozenset(wanted))
    walker.out.schemas.update(schemas or {})
    walker.out.channels.update(channels or {})
    pos = len(MAGIC)
    if len(buf) >= pos + _HEAD.size and buf[pos] == Opcode.HEADER:
        (length,) = struct.unpack_from('<Q', buf, pos + 1)
        if length <= len(buf) - pos - _HEAD.size:
            pos += _HEAD.size + length
    walker.out.good_bytes = pos
    walker.records(buf, pos, len(buf), _TOP)
    return walker.out
