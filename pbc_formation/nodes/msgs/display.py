"""Messages for people and their tools, published at a low rate:
``diagnostic_msgs/DiagnosticArray`` as CDR bytes (:func:`diagnostics_cdr`, every node's
diagnostics and the drivers' heartbeat) and the formation's RViz ``MarkerArray`` (its builder
and :class:`MarkersCodec`, the bytes the controller publishes): ~10x cheaper than building and
serializing the messages."""

from __future__ import annotations

import struct

import numpy as np
from geometry_msgs.msg import Point
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

from pbc_formation.nodes.msgs.cdr import CdrLayout
from pbc_formation.nodes.msgs.fields import set_stamp, split_ns
from pbc_formation.nodes.msgs.limits import WORLD_FRAME

__all__ = ['diagnostics_cdr', 'formation_markers', 'MarkersCodec']


_U32 = struct.Struct('<I')
_STAMP = struct.Struct('<iI')


def _cdr_string(parts: list, pos: int, text: str) -> int:
    """Append a CDR string (4-aligned length with the NUL, bytes, NUL) at data offset
    ``pos`` to ``parts``; the offset after it."""
    data = text.encode()
    pad = -pos % 4
    parts.append(b'\0' * pad + _U32.pack(len(data) + 1) + data + b'\0')
    return pos + pad + 5 + len(data)


def diagnostics_cdr(name: str, values: dict, stamp_ns: int, level: int = 0,
                    message: str = '', hardware_id: str = '') -> bytes:
    """``diagnostic_msgs/DiagnosticArray`` with one status carrying ``values`` as strings, as
    CDR bytes (little endian, zero padding, the CDR length): what rclpy serializes, without
    building the message."""
    parts = [b'\0\1\0\0', _STAMP.pack(*split_ns(int(stamp_ns)))]
    pos = _cdr_string(parts, 8, '')                 # header.frame_id
    pad = -pos % 4
    parts.append(b'\0' * pad + _U32.pack(1) + bytes([level]))   # one status; its level
    pos += pad + 5
    for text in (name, message, hardware_id):
        pos = _cdr_string(parts, pos, text)
    pad = -pos % 4
    parts.append(b'\0' * pad + _U32.pack(len(values)))
    pos += pad + 4
    for key, value in values.items():
        pos = _cdr_string(parts, pos, str(key))
        pos = _cdr_string(parts, pos, _text(value))
    return b''.join(parts)


def _text(value) -> str:
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if value is None:
        return ''
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, (list, tuple)):
        return ','.join(_text(v) for v in value)
    return str(value)


def _marker(kind: int, marker_id: int, stamp_ns: int, frame_id: str, points, scale: tuple,
            color: tuple) -> Marker:
    m = Marker(type=kind, action=Marker.ADD, ns='formation', id=marker_id, points=points)
    set_stamp(m.header, stamp_ns)
    m.header.frame_id = frame_id
    m.scale.x, m.scale.y, m.scale.z = scale
    m.color = ColorRGBA(r=color[0], g=color[1], b=color[2], a=color[3])
    m.pose.orientation.w = 1.0
    return m


def formation_markers(tx, ty, edges, x, y, stamp_ns: int,
                      frame_id: str = WORLD_FRAME) -> MarkerArray:
    """Targets (spheres at the desired offsets placed on the fleet's centroid) and the graph
    edges between the current positions (a line list), namespace ``formation``."""
    targets = [Point(x=float(a), y=float(b), z=0.0) for a, b in zip(tx, ty)]
    lines = [Point(x=float(x[k]), y=float(y[k]), z=0.0) for i, j in edges for k in (i, j)]
    return MarkerArray(markers=[
        _marker(Marker.SPHERE_LIST, 0, stamp_ns, frame_id, targets, (0.08, 0.08, 0.08),
                (0.1, 0.8, 0.2, 0.8)),
        _marker(Marker.LINE_LIST, 1, stamp_ns, frame_id, lines, (0.02, 0.0, 0.0),
                (0.2, 0.4, 1.0, 0.9))])


class MarkersCodec:
    """:func:`formation_markers` of ``n`` robots and the graph ``edges`` as CDR bytes (one
    fixed layout: the stamps and the points' x and y are the slots)."""

    def __init__(self, n: int, edges, frame_id: str = WORLD_FRAME):
        self.edges = [(int(i), int(j)) for i, j in edges]
        zeros = np.zeros(n)
        proto = formation_markers(zeros, zeros, self.edges, zeros, zeros, 0, frame_id)
        slots = []
        for m, count in ((0, n), (1, 2 * len(self.edges))):
            slots += [('i', ('markers', m, 'header', 'stamp', 'sec')),
                      ('I', ('markers', m, 'header', 'stamp', 'nanosec'))]
            for k in range(count):
                slots += [('d', ('markers', m, 'points', k, 'x')),
                          ('d', ('markers', m, 'points', k, 'y'))]
        self.layout = CdrLayout(proto, slots)
        self._ends = [k for i, j in self.edges for k in (i, j)]

    def encode(self, tx, ty, x, y, stamp_ns: int) -> bytes:
        """Targets (tx, ty) and the edges between the positions (x, y), (N,) each."""
        sec, nsec = split_ns(int(stamp_ns))
        vals = [sec, nsec]
        for a, b in zip(np.asarray(tx, float).tolist(), np.asarray(ty, float).tolist()):
            vals += (a, b)
        vals += (sec, nsec)
        xs, ys = np.asarray(x, float).tolist(), np.asarray(y, float).tolist()
        for k in self._ends:
            vals += (xs[k], ys[k])
        return self.layout.encode(*vals)
