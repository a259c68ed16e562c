"""The fixed CDR layout of a message, the fast path of the codecs.

At 240 Hz the suite moves ~35 messages per frame; converting a Python message to and from
its C representation costs 20-80 us each (Odometry carries two 36-double covariances).
The suite's own per-frame messages have a fixed layout once their strings and sequence
lengths are fixed, so they are published and read as CDR bytes: a template serialized by
rclpy itself (rclpy.serialization) and cut to its CDR length, its numbers located by a walk
of the message's layout (:func:`_cdr_walk`), is rebuilt with one ``struct.pack`` per
message (its constant bytes passed beside the numbers). A
received message that does not match the template exactly (other strings or lengths, e.g.
from a foreign mocap driver) falls back to rclpy's deserializer, so every valid message is
still read.
"""

from __future__ import annotations

import struct

import numpy as np
from rclpy.serialization import deserialize_message, serialize_message
from rosidl_parser.definition import (AbstractGenericString, AbstractNestedType, Array,
                                      BasicType, NamespacedType)

__all__ = ['CdrLayout', 'STAMP', 'pose_slots']

_CONST_LOOP_MAX = 32    # constant spans compared in a Python loop; more: one numpy gather


class CdrLayout:
    """Fixed CDR layout of ``prototype`` with numeric ``slots`` [(struct code, path)].

    ``path`` is a tuple of attribute names and sequence indices from the message root.
    ``encode`` returns the serialized message with the slot values in (one ``struct.pack``);
    :meth:`decode` returns the slot values of a serialized message of this layout, or None.
    """

    def __init__(self, prototype, slots):
        self.msg_type = type(prototype)
        raw = serialize_message(prototype)
        # the data bytes (strings, sequence lengths, numbers) and where each number is, from
        # the layout walk: alignment padding and the buffer's tail past the data are
        # uninitialised and may hold stale bytes. The message is the CDR data, up to ``end``
        # (the walked length): rclpy's buffer can be longer (92 bytes for an 84-byte wheel
        # JointState, the size estimate counts alignment for empty sequences), and a reader
        # that checks the length (rosbags) rejects those extra bytes; a normal publish sends
        # ``end`` bytes
        data, where = set(), {}
        end = _cdr_walk(prototype, 4, (), data, where)
        if end > len(raw):
            raise RuntimeError('CdrLayout: layout walk longer than the serialized message')
        raw = raw[:end]
        codes = [code for code, _ in slots]
        for code, path in slots:
            if where.get(path, (0, 0))[1] != struct.calcsize('<' + code):
                raise RuntimeError(f'CdrLayout: no {code!r} number at {path}')
        offsets = [where[path][0] for _, path in slots]
        if offsets != sorted(offsets):
            raise RuntimeError('CdrLayout: slots must be listed in serialization order')
        self.size = end                 # the CDR length: encapsulation header + data
        self.offsets = offsets          # byte offset of each slot in the serialized message
        fmt, pos = '<', 0
        slot_bytes = set()
        for code, at in zip(codes, offsets):
            if at > pos:
                fmt += f'{at - pos}x'
            fmt += code
            pos = at + struct.calcsize('<' + code)
            slot_bytes.update(range(at, pos))
        self._struct = struct.Struct(fmt)
        # the constant part: every data byte (strings, sequence lengths, fixed numbers)
        # that is not a slot; alignment padding is excluded, its content is unspecified.
        # The padding is uninitialised, different in every template: zero it (as rosbags'
        # serializer does), so that two codecs of one layout encode the same bytes (a
        # driver's FleetWheelCodec compares the controller's head, middle and tail)
        self.template = raw = bytes(raw[b] if b < 4 or b in data else 0 for b in range(end))
        const = sorted(data - slot_bytes)
        runs = []
        for b in const:
            if runs and runs[-1][1] == b:
                runs[-1][1] = b + 1
            else:
                runs.append([b, b + 1])
        runs.insert(0, [0, 4])          # the encapsulation header
        self._const = [(a, b, raw[a:b]) for a, b in runs]
        #: ``encode(*values)``: the serialized message with ``values`` in the slots (in slot
        #: order)
        self.encode = self._encoder(codes, offsets)
        # many constant spans (arrays of poses): compared as one numpy gather
        self._const_at = self._const_bytes = None
        if len(self._const) > _CONST_LOOP_MAX:
            self._const_at = np.concatenate([np.arange(a, b) for a, b, _ in self._const])
            self._const_bytes = np.frombuffer(b''.join(c for _, _, c in self._const), np.uint8)

    def _encoder(self, codes, offsets):
        """The whole message as one ``struct.pack``: the slots, zero bytes between them as
        pad bytes, and every gap holding a non-zero byte (strings, sequence lengths) as one
        constant ``s`` field, its bytes passed beside the values (7x faster than patching a
        copy of the template: the patching loop was most of it)."""
        raw = self.template
        fmt, groups, pos, start = '<', [], 0, 0    # groups: (constant before, first slot)
        for k, (code, at) in enumerate(zip(codes, offsets)):
            gap = raw[pos:at]
            if any(gap) or k == 0:
                fmt += f'{len(gap)}s'
                groups.append((gap, k))
            elif gap:
                fmt += f'{len(gap)}x'
            fmt += code
            pos = at + struct.calcsize('<' + code)
            start = k + 1
        tail = raw[pos:]
        if any(tail):
            fmt += f'{len(tail)}s'
        elif tail:
            fmt += f'{len(tail)}x'
            tail = None
        else:
            tail = None
        pack = struct.Struct(fmt).pack
        bounds = [k for _, k in groups] + [start]
        consts = [c for c, _ in groups]
        if len(groups) == 1 and tail is None:
            c0, = consts
            return lambda *v: pack(c0, *v)
        if len(groups) == 2 and tail is None:
            (c0, c1), k1 = consts, bounds[1]
            return lambda *v: pack(c0, *v[:k1], c1, *v[k1:])
        if len(groups) == 3 and tail is None:
            (c0, c1, c2), k1, k2 = consts, bounds[1], bounds[2]
            return lambda *v: pack(c0, *v[:k1], c1, *v[k1:k2], c2, *v[k2:])
        spans = list(zip(consts, bounds[:-1], bounds[1:]))

        def encode(*values) -> bytes:
            args = []
            for const, a, b in spans:
                args.append(const)
                args += values[a:b]
            if tail is not None:
                args.append(tail)
            return pack(*args)
        return encode

    def matches(self, raw: bytes) -> bool:
        """True if ``raw`` has this layout (size and every constant data byte)."""
        if len(raw) != self.size:
            return False
        if self._const_at is not None:
            return bool(np.array_equal(np.frombuffer(raw, np.uint8)[self._const_at],
                                       self._const_bytes))
        for a, b, const in self._const:
            if raw[a:b] != const:
                return False
        return True

    def decode(self, raw: bytes):
        """Slot values of ``raw``, or None if ``raw`` is not of this exact layout."""
        if not self.matches(raw):
            return None
        return self._struct.unpack_from(raw, 0)

    def deserialize(self, raw: bytes):
        """``raw`` as a message of the prototype's type (rclpy; any layout): the fallback."""
        return deserialize_message(raw, self.msg_type)


_PRIMITIVE_SIZE = {'boolean': 1, 'octet': 1, 'char': 1, 'uint8': 1, 'int8': 1, 'uint16': 2,
                   'int16': 2, 'uint32': 4, 'int32': 4, 'float': 4, 'uint64': 8, 'int64': 8,
                   'double': 8}


def _align(pos: int, size: int) -> int:
    # XCDR1 aligns to the element size, counted from the end of the 4-byte encapsulation
    rem = (pos - 4) % size
    return pos if rem == 0 else pos + size - rem


def _cdr_walk(msg, pos: int, path: tuple, data: set, where: dict) -> int:
    """Mark the data bytes of ``msg`` (at ``path`` from the root) serialized from ``pos`` in
    ``data``, and each number's (position, size) at its path in ``where``; return the end
    position."""
    def value(t, v, pos, at):
        if isinstance(t, BasicType):
            size = _PRIMITIVE_SIZE[t.typename]
            pos = _align(pos, size)
            data.update(range(pos, pos + size))
            where[at] = (pos, size)
            return pos + size
        if isinstance(t, AbstractGenericString):
            pos = _align(pos, 4)
            n = len(v.encode('utf-8')) + 1
            data.update(range(pos, pos + 4 + n))
            return pos + 4 + n
        if isinstance(t, NamespacedType):
            return _cdr_walk(v, pos, at, data, where)
        if isinstance(t, AbstractNestedType):
            if not isinstance(t, Array):
                pos = _align(pos, 4)
                data.update(range(pos, pos + 4))
                pos += 4
            for k, item in enumerate(v):
                pos = value(t.value_type, item, pos, at + (k,))
            return pos
        raise TypeError(f'CdrLayout: unsupported field type {t!r}')

    for name, t in zip(msg.get_fields_and_field_types(), msg.SLOT_TYPES):
        pos = value(t, getattr(msg, name), pos, path + (name,))
    return pos


#: the slots of ``header.stamp`` (sec, nanosec)
STAMP = [('i', ('header', 'stamp', 'sec')), ('I', ('header', 'stamp', 'nanosec'))]


def pose_slots(prefix: tuple) -> list:
    """The slots of a planar ``geometry_msgs/Pose`` at ``prefix``: x, y, qz, qw."""
    return [('d', prefix + ('position', 'x')), ('d', prefix + ('position', 'y')),
            ('d', prefix + ('orientation', 'z')), ('d', prefix + ('orientation', 'w'))]
