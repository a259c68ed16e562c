"""Stamps and planar poses in message fields, and ``rosgraph_msgs/Clock``.

Stamps are integer nanoseconds (>= 0) <-> ``builtin_interfaces/Time``; a planar pose is
(x, y) [m] with z = 0 and the yaw-only quaternion (0, 0, sin(th/2), cos(th/2)).
"""

from __future__ import annotations

from math import cos, sin

from rosgraph_msgs.msg import Clock

from pbc_formation.nodes.msgs.cdr import CdrLayout
from pbc_formation.nodes.msgs.limits import yaw

__all__ = ['split_ns', 'set_stamp', 'set_pose', 'quaternion_to_yaw', 'clock_msg', 'ClockCodec']


def split_ns(ns: int) -> tuple:
    """(sec, nanosec) of ``ns`` nanoseconds."""
    return ns // 1_000_000_000, ns % 1_000_000_000


def set_stamp(header, ns: int) -> None:
    """``header.stamp`` (or any object with a ``stamp``) := ``ns`` nanoseconds."""
    header.stamp.sec, header.stamp.nanosec = split_ns(int(ns))


def set_pose(pose, x: float, y: float, th: float) -> None:
    """``geometry_msgs/Pose`` := planar pose (x, y) [m], yaw ``th`` [rad]."""
    pose.position.x = x
    pose.position.y = y
    pose.orientation.z = sin(0.5 * th)
    pose.orientation.w = cos(0.5 * th)


def quaternion_to_yaw(q) -> float:
    """Yaw [rad] in [-pi, pi] of any ``geometry_msgs/Quaternion`` (ZYX convention)."""
    return yaw(q.x, q.y, q.z, q.w)


def clock_msg(ns: int) -> Clock:
    """``rosgraph_msgs/Clock`` at ``ns``."""
    msg = Clock()
    msg.clock.sec, msg.clock.nanosec = split_ns(int(ns))
    return msg


class ClockCodec:
    """``/clock`` (:func:`clock_msg`) as CDR bytes."""

    def __init__(self):
        self.layout = CdrLayout(clock_msg(0), [('i', ('clock', 'sec')),
                                               ('I', ('clock', 'nanosec'))])

    def encode(self, ns: int) -> bytes:
        return self.layout.encode(*split_ns(ns))
