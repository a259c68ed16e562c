"""The one conversion layer between ROS 2 messages and numpy arrays.

Every node converts through these functions; nothing else in :mod:`pbc_formation.nodes`
builds or reads message fields by hand. Conventions (REP 103 / REP 105):

* poses are planar: position (x, y) [m] with z = 0, orientation a yaw-only quaternion
  (x = y = 0, z = sin(th/2), w = cos(th/2)); reading takes the yaw of any quaternion;
* time stamps are integer nanoseconds (``builtin_interfaces/Time`` <-> ``int``);
* wheel commands are ``sensor_msgs/JointState`` with ``name = ['left_wheel', 'right_wheel']``
  and ``effort = [tau_L, tau_R]`` [N m]; reading looks the wheels up by name;
* labelled vectors are ``std_msgs/Float64MultiArray`` with one layout dimension whose label
  is the comma-joined field names (``'V,kappa_s,phi,dissipated'``).

Readers raise :class:`MessageError` (a :class:`~pbc_formation.PbcError`) for a message that
cannot be used (wrong length, unknown wheel names, non-finite values); the nodes count those
as rejected inputs.
"""

from __future__ import annotations

import array
import math
from collections.abc import Sequence

import numpy as np

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point, Pose, PoseArray, PoseStamped, Quaternion
from nav_msgs.msg import Odometry
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import ColorRGBA, Float64MultiArray, MultiArrayDimension
from visualization_msgs.msg import Marker, MarkerArray

from pbc_formation import PbcError

__all__ = [
    'MessageError', 'WHEEL_NAMES', 'WORLD_FRAME', 'SIM_ENERGY_FIELDS', 'CTRL_ENERGY_FIELDS',
    'ns_to_time', 'time_to_ns', 'yaw_to_quaternion', 'quaternion_to_yaw',
    'pose_array_msg', 'pose_array_to_arrays', 'pose_stamped_msg', 'pose_stamped_to_pose',
    'odometry_msg', 'odometry_to_twist', 'wheel_msg', 'wheel_efforts', 'labelled_array_msg',
    'labelled_array_values', 'clock_msg', 'diagnostics_msg', 'formation_markers',
    'CdrLayout', 'PoseArrayCodec', 'PoseStampedCodec', 'OdometryCodec', 'WheelCodec',
    'ArrayCodec', 'ClockCodec', 'InputLimits', 'INPUT_PARAMETERS', 'REJECT_REASONS',
    'fleet_wheel_names', 'fleet_wheel_msg', 'FleetWheelCodec',
]

WHEEL_NAMES = ('left_wheel', 'right_wheel')
WORLD_FRAME = 'world'
SIM_ENERGY_FIELDS = ('V', 'kappa_s', 'phi', 'dissipated', 'residual')
CTRL_ENERGY_FIELDS = ('V', 'kappa_s', 'phi', 'dissipated')


# Why an input message was rejected (the per-reason counters of the nodes' diagnostics).
REJECT_REASONS = ('malformed', 'non_finite', 'out_of_range', 'quaternion', 'frame_id',
                  'out_of_order', 'future')
INPUT_PARAMETERS = ('input.frame_id', 'input.max_position', 'input.max_speed',
                    'input.max_yaw_rate', 'input.quaternion_tolerance', 'input.max_future')


class MessageError(PbcError, ValueError):
    """A message that cannot be converted (the text says why; ``reason`` is one of
    :data:`REJECT_REASONS`)."""

    def __init__(self, text: str, reason: str = 'malformed'):
        super().__init__(text)
        self.reason = reason


class InputLimits:
    """What a pose / odometry input must satisfy (the ``input.*`` parameters).

    * ``frame_id``: the only accepted ``header.frame_id`` of poses (an empty one too is
      rejected);
    * position: x, y, z and the quaternion finite, |x|, |y| <= ``max_position`` [m];
    * orientation: | |q| - 1 | <= ``quaternion_tolerance``: q is normalised before the yaw is
      taken; otherwise (a zero quaternion included) rejected;
    * twist: |v| <= ``max_speed`` [m/s], |w| <= ``max_yaw_rate`` [rad/s], finite;
    * stamp: ``sec >= 0`` and ``nanosec < 1e9`` (checked here); ordering and the future bound
      ``max_future`` [s] are checked by the controller, which knows the last frame and its
      clock.
    """

    def __init__(self, frame_id: str = 'world', max_position: float = 1000.0,
                 max_speed: float = 50.0, max_yaw_rate: float = 100.0,
                 quaternion_tolerance: float = 0.01, max_future: float = 1.0):
        self.frame_id = frame_id
        self.max_position = float(max_position)
        self.max_speed = float(max_speed)
        self.max_yaw_rate = float(max_yaw_rate)
        self.quaternion_tolerance = float(quaternion_tolerance)
        self.max_future_ns = int(round(float(max_future) * 1e9))

    @classmethod
    def from_values(cls, values: dict) -> 'InputLimits':
        """From a node's typed parameter values (``input.*``, defaults where absent)."""
        kw = {name.split('.', 1)[1]: values[name] for name in INPUT_PARAMETERS
              if name in values}
        return cls(**kw)


_DEFAULT_LIMITS = InputLimits()
_UNIT = 1e-12       # |q| this close to 1 is used as it is (bit for bit as before)


def _stamp_ns(sec: int, nanosec: int, what: str) -> int:
    if sec < 0 or not 0 <= nanosec < 1_000_000_000:
        raise MessageError(f'{what}: invalid stamp sec={sec}, nanosec={nanosec}')
    return sec * 1_000_000_000 + nanosec


def _checked_pose(x, y, z, qx, qy, qz, qw, limits: InputLimits, what: str) -> float:
    """Yaw [rad] of a validated pose (see :class:`InputLimits`); MessageError otherwise."""
    vals = (x, y, z, qx, qy, qz, qw)
    if not all(math.isfinite(q) for q in vals):
        raise MessageError(f'{what}: non-finite value in {list(vals)}', 'non_finite')
    lim = limits.max_position
    if abs(x) > lim or abs(y) > lim:
        raise MessageError(f'{what}: position ({x!r}, {y!r}) outside +-{lim:g} m '
                           '(input.max_position)', 'out_of_range')
    norm = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    if not abs(norm - 1.0) <= limits.quaternion_tolerance:
        raise MessageError(f'{what}: quaternion norm {norm!r}, expected 1 +- '
                           f'{limits.quaternion_tolerance:g} (input.quaternion_tolerance)',
                           'quaternion')
    if abs(norm - 1.0) > _UNIT:
        qx, qy, qz, qw = qx / norm, qy / norm, qz / norm, qw / norm
    return math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


def _check_frame(frame_id: str, limits: InputLimits, what: str) -> None:
    if frame_id != limits.frame_id:
        raise MessageError(f'{what}: frame_id {frame_id!r}, expected {limits.frame_id!r} '
                           '(input.frame_id)', 'frame_id')


# -- time -------------------------------------------------------------------------------------
def ns_to_time(ns: int) -> Time:
    """``builtin_interfaces/Time`` of ``ns`` nanoseconds (>= 0)."""
    ns = int(ns)
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def time_to_ns(stamp: Time) -> int:
    """Integer nanoseconds of a ``builtin_interfaces/Time``."""
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def clock_msg(ns: int, out: Clock | None = None) -> Clock:
    """``rosgraph_msgs/Clock`` at ``ns``."""
    msg = Clock() if out is None else out
    ns = int(ns)
    msg.clock.sec = ns // 1_000_000_000
    msg.clock.nanosec = ns % 1_000_000_000
    return msg


# -- orientation ------------------------------------------------------------------------------
def yaw_to_quaternion(th: float) -> Quaternion:
    """Yaw-only quaternion of ``th`` [rad]."""
    half = 0.5 * float(th)
    return Quaternion(x=0.0, y=0.0, z=math.sin(half), w=math.cos(half))


def quaternion_to_yaw(q: Quaternion) -> float:
    """Yaw [rad] in [-pi, pi] of any quaternion (ZYX convention)."""
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def _finite(values, what: str):
    arr = np.asarray(values, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise MessageError(f'{what}: non-finite value in {arr.tolist()}')
    return arr


# -- poses ------------------------------------------------------------------------------------
# The builders take ``out=``: a message from an earlier call to fill in place (no new
# objects; publish() serialises at once, so reusing a message is safe). Per-frame publishing
# at 240 Hz spends most of its time constructing messages otherwise.
def _set_stamp(header, ns: int) -> None:
    ns = int(ns)
    header.stamp.sec = ns // 1_000_000_000
    header.stamp.nanosec = ns % 1_000_000_000


def _set_pose(pose: Pose, x: float, y: float, th: float) -> None:
    pose.position.x = x
    pose.position.y = y
    half = 0.5 * th
    pose.orientation.z = math.sin(half)
    pose.orientation.w = math.cos(half)


def pose_array_msg(x, y, th, stamp_ns: int, frame_id: str = WORLD_FRAME,
                   out: PoseArray | None = None) -> PoseArray:
    """``geometry_msgs/PoseArray`` of one mocap frame, robots in config order."""
    xs, ys, ths = np.asarray(x, float).tolist(), np.asarray(y, float).tolist(), \
        np.asarray(th, float).tolist()
    msg = out
    if msg is None or len(msg.poses) != len(xs):
        msg = PoseArray()
        msg.header.frame_id = frame_id
        msg.poses = [Pose() for _ in xs]
    _set_stamp(msg.header, stamp_ns)
    for pose, a, b, c in zip(msg.poses, xs, ys, ths):
        _set_pose(pose, a, b, c)
    return msg


def pose_array_to_arrays(msg: PoseArray, n: int, limits: InputLimits | None = None):
    """(stamp_ns, x, y, th), arrays (n,); raises MessageError for a wrong length, NaN or a
    pose that violates ``limits`` (:class:`InputLimits`; the frame id is checked by the
    codec)."""
    limits = limits or _DEFAULT_LIMITS
    if len(msg.poses) != n:
        raise MessageError(f'mocap/poses: {len(msg.poses)} poses, expected {n} (one per robot)')
    xyz = np.empty((3, n))
    for i, p in enumerate(msg.poses):
        q, o = p.position, p.orientation
        xyz[0, i] = q.x
        xyz[1, i] = q.y
        xyz[2, i] = _checked_pose(q.x, q.y, q.z, o.x, o.y, o.z, o.w, limits,
                                  f'mocap/poses[{i}]')
    st = msg.header.stamp
    return _stamp_ns(st.sec, st.nanosec, 'mocap/poses'), xyz[0], xyz[1], xyz[2]


def pose_stamped_msg(x: float, y: float, th: float, stamp_ns: int,
                     frame_id: str = WORLD_FRAME, out: PoseStamped | None = None) -> PoseStamped:
    """``geometry_msgs/PoseStamped`` of one rigid body."""
    msg = out
    if msg is None:
        msg = PoseStamped()
        msg.header.frame_id = frame_id
    _set_stamp(msg.header, stamp_ns)
    _set_pose(msg.pose, float(x), float(y), float(th))
    return msg


def pose_stamped_to_pose(msg: PoseStamped, limits: InputLimits | None = None):
    """(stamp_ns, x, y, th); raises MessageError for NaN or Inf or a pose that violates
    ``limits`` (:class:`InputLimits`; the frame id is checked by the codec)."""
    q, o = msg.pose.position, msg.pose.orientation
    th = _checked_pose(q.x, q.y, q.z, o.x, o.y, o.z, o.w, limits or _DEFAULT_LIMITS, 'pose')
    st = msg.header.stamp
    return _stamp_ns(st.sec, st.nanosec, 'pose'), float(q.x), float(q.y), th


# -- odometry ---------------------------------------------------------------------------------
def odometry_msg(robot: str, x: float, y: float, th: float, v: float, w: float,
                 stamp_ns: int, frame_id: str = WORLD_FRAME,
                 out: Odometry | None = None) -> Odometry:
    """``nav_msgs/Odometry``: pose in ``world``, twist in ``<robot>/base_link`` (v, w)."""
    msg = out
    if msg is None:
        msg = Odometry()
        msg.header.frame_id = frame_id
        msg.child_frame_id = f'{robot}/base_link'
    _set_stamp(msg.header, stamp_ns)
    _set_pose(msg.pose.pose, float(x), float(y), float(th))
    msg.twist.twist.linear.x = float(v)
    msg.twist.twist.angular.z = float(w)
    return msg


def odometry_to_twist(msg: Odometry, limits: InputLimits | None = None):
    """(stamp_ns, v [m/s], w [rad/s]); raises MessageError for NaN or Inf or a twist beyond
    ``limits`` (:class:`InputLimits`)."""
    v, w = msg.twist.twist.linear.x, msg.twist.twist.angular.z
    st = msg.header.stamp
    return _stamp_ns(st.sec, st.nanosec, 'odom'), *_checked_twist(v, w, limits)


def _checked_twist(v: float, w: float, limits: InputLimits | None):
    limits = limits or _DEFAULT_LIMITS
    if not (math.isfinite(v) and math.isfinite(w)):
        raise MessageError(f'odom: non-finite twist {[v, w]}', 'non_finite')
    if abs(v) > limits.max_speed or abs(w) > limits.max_yaw_rate:
        raise MessageError(f'odom: twist (v, w) = ({v!r}, {w!r}) beyond '
                           f'({limits.max_speed:g} m/s, {limits.max_yaw_rate:g} rad/s) '
                           '(input.max_speed, input.max_yaw_rate)', 'out_of_range')
    return v, w


# -- wheels -----------------------------------------------------------------------------------
def wheel_msg(tau_l: float, tau_r: float, stamp_ns: int,
              out: JointState | None = None) -> JointState:
    """``sensor_msgs/JointState`` with effort [tau_L, tau_R] [N m]."""
    msg = out
    if msg is None:
        msg = JointState()
        msg.name = list(WHEEL_NAMES)
    _set_stamp(msg.header, stamp_ns)
    msg.effort = array.array('d', (float(tau_l), float(tau_r)))
    return msg


def wheel_efforts(msg: JointState):
    """(stamp_ns, tau_L, tau_R) looked up by wheel name; raises MessageError if unusable."""
    names = list(msg.name)
    effort = list(msg.effort)
    if len(effort) != len(names):
        raise MessageError(f'wheel command: {len(names)} names but {len(effort)} efforts')
    # other joints may be listed too; each wheel exactly once
    if any(names.count(w) != 1 for w in WHEEL_NAMES):
        raise MessageError(f'wheel command: names {names}, expected each of '
                           f'{list(WHEEL_NAMES)} once')
    tau_l = effort[names.index(WHEEL_NAMES[0])]
    tau_r = effort[names.index(WHEEL_NAMES[1])]
    if not (math.isfinite(tau_l) and math.isfinite(tau_r)):
        raise MessageError(f'wheel command: non-finite effort {[tau_l, tau_r]}', 'non_finite')
    st = msg.header.stamp
    return _stamp_ns(st.sec, st.nanosec, 'wheel command'), float(tau_l), float(tau_r)


# -- labelled vectors -------------------------------------------------------------------------
def labelled_array_msg(values, labels: Sequence[str] | str,
                       out: Float64MultiArray | None = None) -> Float64MultiArray:
    """``std_msgs/Float64MultiArray`` with one dimension labelled ``','.join(labels)``
    (a string label is used as it is)."""
    data = array.array('d', np.ravel(np.asarray(values, dtype=float)).tolist())
    msg = out
    if msg is None or len(msg.data) != len(data):
        label = labels if isinstance(labels, str) else ','.join(labels)
        msg = Float64MultiArray()
        msg.layout.dim = [MultiArrayDimension(label=label, size=len(data), stride=len(data))]
        msg.layout.data_offset = 0
    msg.data = data
    return msg


def labelled_array_values(msg: Float64MultiArray) -> dict:
    """{label: value} of a message built by :func:`labelled_array_msg`."""
    if len(msg.layout.dim) != 1:
        raise MessageError(f'labelled array: {len(msg.layout.dim)} layout dimensions, expected 1')
    labels = msg.layout.dim[0].label.split(',')
    data = list(msg.data)
    if len(labels) != len(data):
        raise MessageError(f'labelled array: {len(labels)} labels but {len(data)} values')
    return dict(zip(labels, data))


# -- diagnostics and markers ------------------------------------------------------------------
def diagnostics_msg(name: str, values: dict, stamp_ns: int, level: int = 0,
                    message: str = '', hardware_id: str = '') -> DiagnosticArray:
    """``diagnostic_msgs/DiagnosticArray`` with one status carrying ``values`` as strings."""
    status = DiagnosticStatus(level=bytes([level]), name=name, message=message,
                              hardware_id=hardware_id)
    status.values = [KeyValue(key=str(k), value=_text(v)) for k, v in values.items()]
    msg = DiagnosticArray()
    msg.header.stamp = ns_to_time(stamp_ns)
    msg.status = [status]
    return msg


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


def formation_markers(tx, ty, edges, x, y, stamp_ns: int,
                      frame_id: str = WORLD_FRAME) -> MarkerArray:
    """Targets (spheres at the desired offsets placed on the fleet's centroid) and the graph
    edges between the current positions (a line list), namespace ``formation``."""
    stamp = ns_to_time(stamp_ns)
    targets = Marker(type=Marker.SPHERE_LIST, action=Marker.ADD, ns='formation', id=0)
    targets.header.stamp = stamp
    targets.header.frame_id = frame_id
    targets.scale.x = targets.scale.y = targets.scale.z = 0.08
    targets.color = ColorRGBA(r=0.1, g=0.8, b=0.2, a=0.8)
    targets.pose.orientation.w = 1.0
    targets.points = [Point(x=float(a), y=float(b), z=0.0) for a, b in zip(tx, ty)]
    lines = Marker(type=Marker.LINE_LIST, action=Marker.ADD, ns='formation', id=1)
    lines.header.stamp = stamp
    lines.header.frame_id = frame_id
    lines.scale.x = 0.02
    lines.color = ColorRGBA(r=0.2, g=0.4, b=1.0, a=0.9)
    lines.pose.orientation.w = 1.0
    pts = []
    for i, j in edges:
        pts.append(Point(x=float(x[i]), y=float(y[i]), z=0.0))
        pts.append(Point(x=float(x[j]), y=float(y[j]), z=0.0))
    lines.points = pts
    msg = MarkerArray()
    msg.markers = [targets, lines]
    return msg


# -- serialized fast path ---------------------------------------------------------------------
# At 240 Hz the suite moves ~35 messages per frame; converting a Python message to and from
# its C representation costs 20-80 us each (Odometry carries two 36-double covariances).
# The suite's own per-frame messages have a fixed layout once their strings and sequence
# lengths are fixed, so they are published and read as CDR bytes: a template serialized by
# rclpy itself (rclpy.serialization, with sentinel values to find where each number sits),
# cut to its CDR length (the layout walk, :func:`_cdr_walk`), is patched with struct. A
# received message that does not match the template exactly (other strings or lengths, e.g.
# from a foreign mocap driver) falls back to rclpy's deserializer, so every valid message is
# still read.
_SENTINEL_BASE = 0x3FF0A5A5_00000000
_CONST_LOOP_MAX = 32    # constant spans compared in a Python loop; more: one numpy gather


class CdrLayout:
    """Fixed CDR layout of ``prototype`` with numeric ``slots`` [(struct code, path)].

    ``path`` is a tuple of attribute names and sequence indices from the message root.
    :meth:`encode` returns the serialized message with the slot values patched in;
    :meth:`decode` returns the slot values of a serialized message of this layout, or None.
    """

    def __init__(self, prototype, slots):
        import struct

        from rclpy.serialization import serialize_message
        self.msg_type = type(prototype)
        codes = [code for code, _ in slots]
        for i, (code, path) in enumerate(slots):
            _set_path(prototype, path, _sentinel(code, i))
        raw = serialize_message(prototype)
        # the data bytes (strings, sequence lengths, numbers): alignment padding and the
        # buffer's tail past the data are uninitialised and may hold stale bytes, even a
        # sentinel of an earlier template, so the slots are searched among data bytes only.
        # The message is the CDR data, up to ``end`` (the walked length): rclpy's buffer can
        # be longer (92 bytes for an 84-byte wheel JointState, the size estimate counts
        # alignment for empty sequences), and a reader that checks the length (rosbags)
        # rejects those extra bytes; a normal publish sends ``end`` bytes
        data = set()
        end = _cdr_walk(prototype, 4, data)
        if end > len(raw):
            raise RuntimeError('CdrLayout: layout walk longer than the serialized message')
        raw = raw[:end]
        offsets = []
        for i, code in enumerate(codes):
            pattern = struct.pack('<' + code, _sentinel(code, i))
            found = []
            at = raw.find(pattern, 0, end)
            while at >= 0:
                if all(b in data for b in range(at, at + len(pattern))):
                    found.append(at)
                at = raw.find(pattern, at + 1, end)
            if len(found) != 1:
                raise RuntimeError(f'CdrLayout: cannot locate slot {slots[i][1]}')
            offsets.append(found[0])
        order = sorted(range(len(codes)), key=offsets.__getitem__)
        if order != list(range(len(codes))):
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
        clean = bytearray(self.size)
        clean[:4] = raw[:4]
        for b in data:
            clean[b] = raw[b]
        raw = bytes(clean)
        self.template = raw
        const = sorted(data - slot_bytes)
        runs = []
        for b in const:
            if runs and runs[-1][1] == b:
                runs[-1][1] = b + 1
            else:
                runs.append([b, b + 1])
        runs.insert(0, [0, 4])          # the encapsulation header
        self._const = [(a, b, raw[a:b]) for a, b in runs]
        # pack_into writes zeros between the slots: only the constant spans that are not
        # all zero bytes (strings, lengths, the encapsulation; not 0.0 fields) need restoring
        self._restore = [(a, b, c) for a, b, c in self._const if any(c)]
        # many constant spans (arrays of poses): compared as one numpy gather
        self._const_at = self._const_bytes = None
        if len(self._const) > _CONST_LOOP_MAX:
            self._const_at = np.concatenate([np.arange(a, b) for a, b, _ in self._const])
            self._const_bytes = np.frombuffer(b''.join(c for _, _, c in self._const), np.uint8)

    def encode(self, *values) -> bytes:
        """Serialized message with ``values`` in the slots (in slot order)."""
        buf = bytearray(self.template)
        self._struct.pack_into(buf, 0, *values)
        for (a, b, const) in self._restore:
            buf[a:b] = const
        return bytes(buf)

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


_PRIMITIVE_SIZE = {'boolean': 1, 'octet': 1, 'char': 1, 'uint8': 1, 'int8': 1, 'uint16': 2,
                   'int16': 2, 'uint32': 4, 'int32': 4, 'float': 4, 'uint64': 8, 'int64': 8,
                   'double': 8}


def _align(pos: int, size: int) -> int:
    # XCDR1 aligns to the element size, counted from the end of the 4-byte encapsulation
    rem = (pos - 4) % size
    return pos if rem == 0 else pos + size - rem


def _cdr_walk(msg, pos: int, data: set) -> int:
    """Mark the data bytes of ``msg`` serialized from ``pos``; return the end position."""
    from rosidl_parser.definition import (AbstractGenericString, AbstractNestedType,
                                          Array, BasicType, NamespacedType)

    def value(t, v, pos):
        if isinstance(t, BasicType):
            size = _PRIMITIVE_SIZE[t.typename]
            pos = _align(pos, size)
            data.update(range(pos, pos + size))
            return pos + size
        if isinstance(t, AbstractGenericString):
            pos = _align(pos, 4)
            n = len(v.encode('utf-8')) + 1
            data.update(range(pos, pos + 4 + n))
            return pos + 4 + n
        if isinstance(t, NamespacedType):
            return _cdr_walk(v, pos, data)
        if isinstance(t, AbstractNestedType):
            if not isinstance(t, Array):
                pos = _align(pos, 4)
                data.update(range(pos, pos + 4))
                pos += 4
            for item in v:
                pos = value(t.value_type, item, pos)
            return pos
        raise TypeError(f'CdrLayout: unsupported field type {t!r}')

    for name, t in zip(msg.get_fields_and_field_types(), msg.SLOT_TYPES):
        pos = value(t, getattr(msg, name), pos)
    return pos


def _sentinel(code: str, i: int):
    import struct
    if code == 'd':
        return struct.unpack('<d', struct.pack('<Q', _SENTINEL_BASE + 0x10001 * (i + 1)))[0]
    if code == 'i':
        return 0x5A5A0000 + 17 * (i + 1)
    if code == 'I':
        return 0x3A5A0000 + 17 * (i + 1)
    raise ValueError(code)


def _set_path(msg, path, value):
    obj = msg
    for key in path[:-1]:
        obj = obj[key] if isinstance(key, int) else getattr(obj, key)
    last = path[-1]
    if isinstance(last, int):
        obj[last] = value
    else:
        setattr(obj, last, value)


_STAMP = [('i', ('header', 'stamp', 'sec')), ('I', ('header', 'stamp', 'nanosec'))]


def _pose_slots(prefix):
    return [('d', prefix + ('position', 'x')), ('d', prefix + ('position', 'y')),
            ('d', prefix + ('orientation', 'z')), ('d', prefix + ('orientation', 'w'))]


def _split(ns: int):
    return ns // 1_000_000_000, ns % 1_000_000_000


def _yaw(qz: float, qw: float) -> float:
    # quaternion_to_yaw with x = y = 0, bit for bit
    return math.atan2(2.0 * (qw * qz + 0.0), 1.0 - 2.0 * (0.0 + qz * qz))


_YAW_LOOP_MAX = 16     # robots up to which plain floats beat numpy (its per-call overhead)


class PoseArrayCodec:
    """``mocap/poses`` of ``n`` robots in ``frame_id`` as CDR bytes; :meth:`decode` validates
    with ``limits`` (:class:`InputLimits`, whose ``frame_id`` replaces ``frame_id``)."""

    def __init__(self, n: int, frame_id: str = WORLD_FRAME, limits: InputLimits | None = None):
        self.n = n
        self.limits = limits or InputLimits(frame_id=frame_id)
        frame_id = self.limits.frame_id
        proto = pose_array_msg(np.zeros(n), np.zeros(n), np.zeros(n), 0, frame_id)
        slots = list(_STAMP)
        for i in range(n):
            slots += _pose_slots(('poses', i))
        self.layout = CdrLayout(proto, slots)
        # the poses are one run of 7 doubles each (position x y z, orientation x y z w):
        # decoding reads them with one numpy view instead of unpacking 4 N numbers
        off = self.layout.offsets
        self._poses_at = off[2] if n else None
        if n and off[2:] != [off[2] + 56 * i + d for i in range(n) for d in (0, 8, 40, 48)]:
            self._poses_at = None
        import struct
        self._stamp = struct.Struct('<iI')

    def encode(self, x, y, th, stamp_ns: int) -> bytes:
        vals = list(_split(stamp_ns))
        for a, b, c in zip(np.asarray(x, float).tolist(), np.asarray(y, float).tolist(),
                           np.asarray(th, float).tolist()):
            half = 0.5 * c
            vals += (a, b, math.sin(half), math.cos(half))
        return self.layout.encode(*vals)

    def decode(self, raw: bytes):
        """(stamp_ns, x, y, th) like :func:`pose_array_to_arrays`; MessageError if unusable."""
        layout = self.layout
        if not layout.matches(raw):
            from rclpy.serialization import deserialize_message
            msg = deserialize_message(raw, PoseArray)
            _check_frame(msg.header.frame_id, self.limits, 'mocap/poses')
            return pose_array_to_arrays(msg, self.n, self.limits)
        lim = self.limits
        if self._poses_at is None or self.n <= _YAW_LOOP_MAX:
            # few robots: plain floats (numpy's per-call overhead dominates here); the
            # layout fixes z = qx = qy = 0
            vals = layout._struct.unpack_from(raw, 0)
            stamp = _stamp_ns(vals[0], vals[1], 'mocap/poses')
            xs, ys = vals[2::4], vals[3::4]
            th = [_checked_pose(x, y, 0.0, 0.0, 0.0, qz, qw, lim, f'mocap/poses[{i}]')
                  for i, (x, y, qz, qw) in enumerate(zip(xs, ys, vals[4::4], vals[5::4]))]
            return stamp, np.array(xs), np.array(ys), np.array(th)
        sec, nsec = self._stamp.unpack_from(raw, layout.offsets[0])
        stamp = _stamp_ns(sec, nsec, 'mocap/poses')
        v = np.frombuffer(raw, '<f8', 7 * self.n, self._poses_at).reshape(self.n, 7)
        x, y, qz, qw = v[:, 0].copy(), v[:, 1].copy(), v[:, 5], v[:, 6]
        norm = np.hypot(qz, qw)
        if not (np.all(np.abs(v[:, :2]) <= lim.max_position) and
                np.all(np.abs(norm - 1.0) <= lim.quaternion_tolerance)):
            # the exact reason (and the non-finite case) from the scalar check
            for i, (a, b, c, d) in enumerate(zip(x.tolist(), y.tolist(), qz.tolist(),
                                                 qw.tolist())):
                _checked_pose(a, b, 0.0, 0.0, 0.0, c, d, lim, f'mocap/poses[{i}]')
        if np.any(np.abs(norm - 1.0) > _UNIT):
            qz, qw = qz / norm, qw / norm
        # numpy's arctan2 is the same libm atan2 as math.atan2 (checked bit for bit)
        th = np.arctan2(2.0 * (qw * qz + 0.0), 1.0 - 2.0 * (0.0 + qz * qz))
        return stamp, x, y, th


class PoseStampedCodec:
    """``<robot>/pose`` as CDR bytes."""

    def __init__(self, frame_id: str = WORLD_FRAME, limits: InputLimits | None = None):
        self.limits = limits or InputLimits(frame_id=frame_id)
        self.layout = CdrLayout(pose_stamped_msg(0.0, 0.0, 0.0, 0, self.limits.frame_id),
                                _STAMP + _pose_slots(('pose',)))

    def encode(self, x: float, y: float, th: float, stamp_ns: int) -> bytes:
        half = 0.5 * th
        return self.layout.encode(*_split(stamp_ns), x, y, math.sin(half), math.cos(half))

    def decode(self, raw: bytes):
        """(stamp_ns, x, y, th) like :func:`pose_stamped_to_pose`."""
        vals = self.layout.decode(raw)
        if vals is None:
            from rclpy.serialization import deserialize_message
            msg = deserialize_message(raw, PoseStamped)
            _check_frame(msg.header.frame_id, self.limits, 'pose')
            return pose_stamped_to_pose(msg, self.limits)
        sec, nsec, x, y, qz, qw = vals
        th = _checked_pose(x, y, 0.0, 0.0, 0.0, qz, qw, self.limits, 'pose')
        return _stamp_ns(sec, nsec, 'pose'), x, y, th


class OdometryCodec:
    """``<robot>/odom`` (true pose and twist) as CDR bytes."""

    def __init__(self, robot: str, frame_id: str = WORLD_FRAME,
                 limits: InputLimits | None = None):
        self.limits = limits
        proto = odometry_msg(robot, 0.0, 0.0, 0.0, 0.0, 0.0, 0, frame_id)
        slots = _STAMP + _pose_slots(('pose', 'pose')) + [
            ('d', ('twist', 'twist', 'linear', 'x')), ('d', ('twist', 'twist', 'angular', 'z'))]
        self.layout = CdrLayout(proto, slots)

    def encode(self, x, y, th, v, w, stamp_ns: int) -> bytes:
        half = 0.5 * th
        return self.layout.encode(*_split(stamp_ns), x, y, math.sin(half), math.cos(half),
                                  v, w)

    def decode_twist(self, raw: bytes):
        """(stamp_ns, v, w) like :func:`odometry_to_twist`."""
        vals = self.layout.decode(raw)
        if vals is None:
            from rclpy.serialization import deserialize_message
            return odometry_to_twist(deserialize_message(raw, Odometry), self.limits)
        v, w = _checked_twist(vals[6], vals[7], self.limits)
        return _stamp_ns(vals[0], vals[1], 'odom'), v, w


class WheelCodec:
    """``wheel_torques`` / ``wheel_cmd`` (JointState, effort [tau_L, tau_R]) as CDR bytes."""

    def __init__(self):
        self.layout = CdrLayout(wheel_msg(0.0, 0.0, 0),
                                _STAMP + [('d', ('effort', 0)), ('d', ('effort', 1))])

    def encode(self, tau_l: float, tau_r: float, stamp_ns: int) -> bytes:
        return self.layout.encode(*_split(stamp_ns), tau_l, tau_r)

    def decode(self, raw: bytes):
        """(stamp_ns, tau_L, tau_R) like :func:`wheel_efforts`."""
        vals = self.layout.decode(raw)
        if vals is None:
            from rclpy.serialization import deserialize_message
            return wheel_efforts(deserialize_message(raw, JointState))
        sec, nsec, tau_l, tau_r = vals
        if not (math.isfinite(tau_l) and math.isfinite(tau_r)):
            raise MessageError(f'wheel command: non-finite effort {[tau_l, tau_r]}',
                               'non_finite')
        return _stamp_ns(sec, nsec, 'wheel command'), tau_l, tau_r


class ArrayCodec:
    """A labelled Float64MultiArray of ``n`` values as CDR bytes."""

    def __init__(self, labels, n: int):
        self.n = n
        self.layout = CdrLayout(labelled_array_msg(np.zeros(n), labels),
                                [('d', ('data', i)) for i in range(n)])

    def encode(self, values) -> bytes:
        return self.layout.encode(*np.asarray(values, float).tolist())

    def decode(self, raw: bytes) -> np.ndarray:
        """The values (n,); MessageError for another length or non-finite values."""
        vals = self.layout.decode(raw)
        if vals is None:
            from rclpy.serialization import deserialize_message
            vals = list(deserialize_message(raw, Float64MultiArray).data)
        arr = np.asarray(vals, float)
        if arr.shape != (self.n,) or not np.all(np.isfinite(arr)):
            raise MessageError(f'array: expected {self.n} finite values, got {arr.tolist()}')
        return arr


class ClockCodec:
    """``/clock`` as CDR bytes."""

    def __init__(self):
        self.layout = CdrLayout(clock_msg(0), [('i', ('clock', 'sec')),
                                               ('I', ('clock', 'nanosec'))])

    def encode(self, ns: int) -> bytes:
        return self.layout.encode(*_split(ns))


# -- velocity-commanded bases (issue 7): geometry_msgs/TwistStamped on <robot>/cmd_vel -----
def twist_stamped_msg(v: float, w: float, stamp_ns: int, frame_id: str = ''):
    """``geometry_msgs/TwistStamped`` for a differential drive: linear.x = v [m/s],
    angular.z = w [rad/s] (what ros2_control's diff_drive_controller reads)."""
    from geometry_msgs.msg import TwistStamped
    msg = TwistStamped()
    _set_stamp(msg.header, stamp_ns)
    msg.header.frame_id = frame_id
    msg.twist.linear.x = float(v)
    msg.twist.angular.z = float(w)
    return msg


def twist_stamped_to_vw(msg):
    """(stamp_ns, v, w) of a TwistStamped; :class:`MessageError` for a non-finite value or a
    component a differential drive cannot follow (linear.y/z, angular.x/y not zero)."""
    lin, ang = msg.twist.linear, msg.twist.angular
    vals = [lin.x, lin.y, lin.z, ang.x, ang.y, ang.z]
    if not all(math.isfinite(q) for q in vals):
        raise MessageError(f'cmd_vel: non-finite value in {vals}')
    if lin.y or lin.z or ang.x or ang.y:
        raise MessageError(f'cmd_vel: a differential drive takes linear.x and angular.z '
                           f'only, got {vals}')
    return time_to_ns(msg.header.stamp), float(lin.x), float(ang.z)


__all__ += ['twist_stamped_msg', 'twist_stamped_to_vw']


# -- fleet-level wheel torques ----------------------------------------------------------------
def fleet_wheel_names(robots: Sequence[str]) -> list:
    """Joint names of ``formation/wheel_torques``: ``['<robot>/left', '<robot>/right', ...]``
    in config order."""
    return [f'{r}/{side}' for r in robots for side in ('left', 'right')]


def fleet_wheel_msg(robots: Sequence[str], tau_l, tau_r, stamp_ns: int) -> JointState:
    """``sensor_msgs/JointState`` of the whole fleet: effort [tau_L1, tau_R1, tau_L2, ...]
    [N m], names from :func:`fleet_wheel_names`, stamp = the pose frame's."""
    return _fleet_joint_state(robots, tau_l, tau_r, stamp_ns, 'effort')


def _fleet_joint_state(robots, left, right, stamp_ns: int, field: str) -> JointState:
    """JointState named ``<robot>/left|right`` with ``field`` (effort or velocity) set to
    [left_1, right_1, left_2, ...]."""
    msg = JointState()
    msg.name = fleet_wheel_names(robots)
    _set_stamp(msg.header, stamp_ns)
    vals = np.empty(2 * len(robots))
    vals[0::2] = np.asarray(left, float)
    vals[1::2] = np.asarray(right, float)
    setattr(msg, field, array.array('d', vals.tolist()))
    return msg


class FleetWheelCodec:
    """``formation/wheel_torques`` (one JointState per frame for the whole fleet) as CDR bytes.

    The controller encodes (tau_L, tau_R) arrays (N,); a driver decodes its own pair with
    :meth:`decode_robot`. In this layout the joint names are constant bytes and the efforts
    are one contiguous run of 2N little-endian doubles, so encoding is a join of bytes and a
    driver reads two doubles at a fixed offset after comparing the constant bytes: first with
    this encoder's padding (one comparison, our own messages), else byte run by byte run
    without the padding (rclpy and rclcpp leave CDR padding uninitialised). Any other layout
    (another robot list or order, other names, lengths) is deserialized and looked up by
    name, the index cached per name list.
    """

    def __init__(self, robots: Sequence[str]):
        import struct
        self.robots = list(robots)
        n = len(self.robots)
        self.n = n
        layout = CdrLayout(fleet_wheel_msg(self.robots, np.zeros(n), np.zeros(n), 0),
                           _STAMP + [('d', ('effort', k)) for k in range(2 * n)])
        raw = layout.template
        self.size = layout.size
        self._stamp_at = layout.offsets[0]
        if layout.offsets[1] != self._stamp_at + 4:
            raise RuntimeError('FleetWheelCodec: unexpected stamp layout')
        self._eff_at = layout.offsets[2]
        if layout.offsets[2:] != [self._eff_at + 8 * k for k in range(2 * n)]:
            raise RuntimeError('FleetWheelCodec: efforts are not contiguous')
        self._eff_end = self._eff_at + 16 * n
        self._head = raw[:self._stamp_at]
        self._layout = layout           # data bytes without padding (other serializers)
        self._mid = raw[self._stamp_at + 8:self._eff_at]
        self._tail = raw[self._eff_end:]
        self._stamp = struct.Struct('<iI')
        self._pair = struct.Struct('<2d')
        self._own = {r: i for i, r in enumerate(self.robots)}
        self._names = None      # the last foreign name list seen, its index map, duplicates
        self._index = {}
        self._twice = set()

    # -- controller side ---------------------------------------------------------------------
    def encode(self, tau_l, tau_r, stamp_ns: int) -> bytes:
        """Serialized message of wheel torques (N,) [N m] for the frame at ``stamp_ns``."""
        eff = np.empty(2 * self.n, dtype='<f8')
        eff[0::2] = tau_l
        eff[1::2] = tau_r
        return b''.join((self._head, self._stamp.pack(*_split(int(stamp_ns))), self._mid,
                         eff.tobytes(), self._tail))

    # -- driver side -------------------------------------------------------------------------
    def decode_robot(self, raw: bytes, robot: str):
        """(stamp_ns, tau_L, tau_R) of ``robot``; MessageError if the message does not carry
        the robot, has names and efforts of different lengths, or its values are not finite."""
        index = self._own.get(robot)
        if index is not None and len(raw) == self.size and (
                (raw.startswith(self._head) and raw.endswith(self._tail) and
                 raw[self._stamp_at + 8:self._eff_at] == self._mid) or
                self._layout.matches(raw)):
            sec, nsec = self._stamp.unpack_from(raw, self._stamp_at)
            tau_l, tau_r = self._pair.unpack_from(raw, self._eff_at + 16 * index)
            stamp = _stamp_ns(sec, nsec, 'fleet wheel torques')
        else:
            from rclpy.serialization import deserialize_message
            msg = deserialize_message(raw, JointState)
            stamp, tau_l, tau_r = self._lookup(msg, robot)
        if not (math.isfinite(tau_l) and math.isfinite(tau_r)):
            raise MessageError(f'{robot}: non-finite fleet wheel torque {[tau_l, tau_r]}',
                               'non_finite')
        return stamp, tau_l, tau_r

    def _lookup(self, msg: JointState, robot: str):
        names = tuple(msg.name)
        effort = msg.effort
        if len(effort) != len(names):
            raise MessageError(f'fleet wheel torques: {len(names)} names but {len(effort)} '
                               'efforts')
        if names != self._names:
            self._index = {}
            self._twice = set()
            for k, name in enumerate(names):
                if name in self._index:
                    self._twice.add(name)
                self._index[name] = k
            self._names = names
        left, right = f'{robot}/left', f'{robot}/right'
        if left in self._twice or right in self._twice:
            raise MessageError(f'fleet wheel torques: {left} or {right} listed twice')
        try:
            k_l = self._index[left]
            k_r = self._index[right]
        except KeyError:
            raise MessageError(f'fleet wheel torques: no {left} and {right} among '
                               f'{len(names)} names') from None
        st = msg.header.stamp
        return (_stamp_ns(st.sec, st.nanosec, 'fleet wheel torques'), float(effort[k_l]),
                float(effort[k_r]))

    def decode_all(self, raw: bytes):
        """(stamp_ns, tau_L (N,), tau_R (N,)) in this codec's robot order (tests, tools)."""
        out_l, out_r = np.empty(self.n), np.empty(self.n)
        stamp = None
        for i, robot in enumerate(self.robots):
            stamp, out_l[i], out_r[i] = self.decode_robot(raw, robot)
        return stamp, out_l, out_r


# -- fleet-level wheel states (the velocity input in one message) ----------------------------
def fleet_wheel_state_msg(robots: Sequence[str], omega_l, omega_r,
                          stamp_ns: int) -> JointState:
    """``sensor_msgs/JointState`` of the whole fleet's wheel speeds, like a robot's
    ``joint_states``: names from :func:`fleet_wheel_names`, velocity [omega_L1, omega_R1,
    omega_L2, ...] [rad/s], position and effort empty, stamp = the pose frame's."""
    return _fleet_joint_state(robots, omega_l, omega_r, stamp_ns, 'velocity')


class FleetWheelStateCodec:
    """``formation/wheel_states`` (:func:`fleet_wheel_state_msg`) as CDR bytes, converted with
    the drive geometry (wheel radius r_w, half track c, (N,) each; docs/theory.md):

        omega_L = (v - c w) / r_w,  omega_R = (v + c w) / r_w     (:meth:`encode`)
        v = r_w (omega_R + omega_L) / 2,  w = r_w (omega_R - omega_L) / (2 c)   (:meth:`decode`)

    (the operations of :func:`pbc_formation.core.drive.wheel_speeds` / ``body_velocity``, on
    floats). :meth:`decode` validates like odometry (``input.max_speed``,
    ``input.max_yaw_rate``, finite) and needs every robot's two entries; a message of another
    layout (other names, order or robots, position or effort filled) is deserialized and
    read by name (``<robot>/left``, ``<robot>/right``).
    """

    def __init__(self, robots: Sequence[str], wheel_radius, half_track,
                 limits: InputLimits | None = None):
        self.robots = list(robots)
        n = self.n = len(self.robots)
        self.wheel_radius = [float(r) for r in np.broadcast_to(wheel_radius, (n,))]
        self.half_track = [float(c) for c in np.broadcast_to(half_track, (n,))]
        self.limits = limits
        self.layout = CdrLayout(fleet_wheel_state_msg(self.robots, np.zeros(n), np.zeros(n), 0),
                                _STAMP + [('d', ('velocity', k)) for k in range(2 * n)])
        self._geometry = list(zip(self.wheel_radius, self.half_track))

    def encode(self, v, w, stamp_ns: int) -> bytes:
        """Serialized wheel speeds of body velocities v [m/s], w [rad/s] (N,)."""
        vel = []
        for vi, wi, (r, c) in zip(v, w, self._geometry):
            vel.append((vi - c * wi) / r)
            vel.append((vi + c * wi) / r)
        return self.layout.encode(*_split(int(stamp_ns)), *vel)

    def decode(self, raw: bytes):
        """(stamp_ns, v list (N,) [m/s], w list (N,) [rad/s]) in this codec's robot order;
        MessageError (reason malformed, non_finite, out_of_range) otherwise."""
        vals = self.layout.decode(raw)
        if vals is None:
            from rclpy.serialization import deserialize_message
            stamp, vel = self._lookup(deserialize_message(raw, JointState))
        else:
            stamp, vel = _stamp_ns(vals[0], vals[1], 'wheel states'), vals[2:]
        v, w = [], []
        for i, (r, c) in enumerate(self._geometry):
            om_l, om_r = vel[2 * i], vel[2 * i + 1]
            vi, wi = _checked_twist(r * (om_r + om_l) / 2, r * (om_r - om_l) / (2 * c),
                                    self.limits)
            v.append(vi)
            w.append(wi)
        return stamp, v, w

    def _lookup(self, msg: JointState):
        names = list(msg.name)
        vel = msg.velocity
        if len(vel) != len(names):
            raise MessageError(f'wheel states: {len(names)} names but {len(vel)} velocities')
        index = {}
        for k, name in enumerate(names):
            if name in index:
                raise MessageError(f'wheel states: {name} listed twice')
            index[name] = k
        out = []
        for robot in self.robots:
            try:
                out += [float(vel[index[f'{robot}/left']]), float(vel[index[f'{robot}/right']])]
            except KeyError:
                raise MessageError(f'wheel states: no {robot}/left and {robot}/right among '
                                   f'{len(names)} names') from None
        st = msg.header.stamp
        return _stamp_ns(st.sec, st.nanosec, 'wheel states'), out


__all__ += ['fleet_wheel_state_msg', 'FleetWheelStateCodec']
