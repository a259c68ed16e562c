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
]

WHEEL_NAMES = ('left_wheel', 'right_wheel')
WORLD_FRAME = 'world'
SIM_ENERGY_FIELDS = ('V', 'kappa_s', 'phi', 'dissipated', 'residual')
CTRL_ENERGY_FIELDS = ('V', 'kappa_s', 'phi', 'dissipated')


class MessageError(PbcError, ValueError):
    """A message that cannot be converted (the reason says why)."""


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


def pose_array_to_arrays(msg: PoseArray, n: int):
    """(stamp_ns, x, y, th), arrays (n,); raises MessageError for a wrong length or NaN."""
    if len(msg.poses) != n:
        raise MessageError(f'mocap/poses: {len(msg.poses)} poses, expected {n} (one per robot)')
    xyz = np.empty((3, n))
    for i, p in enumerate(msg.poses):
        xyz[0, i] = p.position.x
        xyz[1, i] = p.position.y
        xyz[2, i] = quaternion_to_yaw(p.orientation)
    _finite(xyz, 'mocap/poses')
    return time_to_ns(msg.header.stamp), xyz[0], xyz[1], xyz[2]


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


def pose_stamped_to_pose(msg: PoseStamped):
    """(stamp_ns, x, y, th); raises MessageError for NaN or Inf."""
    p = msg.pose
    x, y, th = _finite([p.position.x, p.position.y, quaternion_to_yaw(p.orientation)], 'pose')
    return time_to_ns(msg.header.stamp), float(x), float(y), float(th)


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


def odometry_to_twist(msg: Odometry):
    """(stamp_ns, v [m/s], w [rad/s]); raises MessageError for NaN or Inf."""
    v, w = msg.twist.twist.linear.x, msg.twist.twist.angular.z
    if not (math.isfinite(v) and math.isfinite(w)):
        raise MessageError(f'odom: non-finite twist {[v, w]}')
    return time_to_ns(msg.header.stamp), v, w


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
    try:
        tau_l = effort[names.index(WHEEL_NAMES[0])]
        tau_r = effort[names.index(WHEEL_NAMES[1])]
    except ValueError:
        raise MessageError(f'wheel command: names {names}, expected {list(WHEEL_NAMES)}') \
            from None
    if not (math.isfinite(tau_l) and math.isfinite(tau_r)):
        raise MessageError(f'wheel command: non-finite effort {[tau_l, tau_r]}')
    return time_to_ns(msg.header.stamp), float(tau_l), float(tau_r)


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
